<?xml version="1.0"?>
<package format="2">
  <name>ltr2_gtsam</name>
  <version>0.1.0</version>
  <description>LTR2 factor graphs: teach graph, node selection, repeat graph and smoothing, route database (teach graph, recorded repeat runs, fine-tuning library, checkpoint history).</description>
  <maintainer email="ltr2@example.com">LTR2 maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>ltr2_core</exec_depend>
  <test_depend>rostest</test_depend>
</package>
