<?xml version="1.0"?>
<package format="2">
  <name>ltr2_sim</name>
  <version>0.1.0</version>
  <description>LTR2 simulated campus: worlds, LiDAR/radar/odometry sensors, robot, scenarios, bag writer and the sim node.</description>
  <maintainer email="ltr2@example.com">LTR2 maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>ltr2_core</exec_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>rosbag</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <test_depend>rostest</test_depend>
</package>
