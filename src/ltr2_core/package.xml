<?xml version="1.0"?>
<package format="2">
  <name>ltr2_core</name>
  <version>0.1.0</version>
  <description>LTR2 ground floor: pure-Python helpers every other package builds on (atomic outputs, input validation). No ROS, no simulator.</description>
  <maintainer email="ltr2@example.com">LTR2 maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
</package>
