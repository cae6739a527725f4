<?xml version="1.0"?>
<package format="2">
  <name>ltr2_ros</name>
  <version>0.1.0</version>
  <description>LTR2 ROS integration: teach builder, repeat localizer, target-node switching, controller, fine-tune node, rospy nodes, driver adapters and the ltr2 CLI.</description>
  <maintainer email="ltr2@example.com">LTR2 maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>ltr2_core</exec_depend>
  <!-- message_generation is used only when msg/ or srv/ exists -->
  <build_depend>message_generation</build_depend>
  <build_depend>std_msgs</build_depend>
  <build_depend>geometry_msgs</build_depend>
  <build_depend>sensor_msgs</build_depend>
  <build_depend>nav_msgs</build_depend>
  <exec_depend>message_runtime</exec_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>rosbag</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ltr2_cmr</exec_depend>
  <exec_depend>ltr2_gtsam</exec_depend>
  <exec_depend>ltr2_sim</exec_depend>
  <test_depend>rostest</test_depend>
</package>
