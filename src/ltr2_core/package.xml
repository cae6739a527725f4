<?xml version="1.0"?>
<package format="2">
  <name>ltr2_core</name>
  <version>0.1.0</version>
  <description>LTR2 ground floor every other package builds on: atomic outputs, input validation, config I/O, the sensor description (LiDAR, radar, base and extrinsics), SE(3) helpers, the drivers' byte layouts and the accuracy metrics. No ROS, no simulator; numpy, scipy, pydantic and PyYAML only.</description>
  <maintainer email="ltr2@example.com">LTR2 maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
</package>
