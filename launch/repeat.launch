<?xml version="1.0"?>
<!-- LTR2 repeat: radar-only localization against a taught route and path following.
     The repeat node (src/ltr2_ros/src/ltr2_ros/repeat_node.py, every parameter there)
     subscribes the radar (/radar_enhanced_pcl), /odom and /tf_static (extrinsics) and
     publishes /cmd_vel, /NS/repeat/{pose,target_node,status,teach_path,graph}, the pose on
     /tf (base_link -> route by default) and, for the simulator's lockstep, /ltr2/frame_ack.

     roslaunch launch/repeat.launch route:=$PWD/runs/demo/route.db
     roslaunch launch/repeat.launch route:=$PWD/route.db registration:=service     (+ cmr_server)
     roslaunch launch/repeat.launch route:=$PWD/route.db method:=icp overrides:="{tracking.speed_mps: 0.8}"
     roslaunch launch/repeat.launch route:=$PWD/route.db record:=false      (do not record the run into the route)

     Every run is recorded into the route (record:=true) for launch/finetune.launch; the CMR
     uses the route's active (fine-tuned) checkpoint unless checkpoint:= names one.

     With a simulator: launch/demo.launch, or sim.launch driver:=cmd_vel phase:=repeat
     lockstep:=true beside this file. Give the route as an absolute path: roslaunch starts
     nodes in ~/.ros.
-->
<launch>
  <arg name="route" default="" doc="route database built by ltr2 teach (absolute path); required"/>
  <arg name="wait_for_route_s" default="0" doc="wait this long for the route to appear complete; 0: fail at once"/>
  <arg name="method" default="cmr" doc="registration method: cmr, cmr-no-intensity, icp, gicp, ndt, ..."/>
  <arg name="checkpoint" default="" doc="CMR checkpoint; empty: the route's active (fine-tuned) one, else the config's or the shipped one"/>
  <arg name="config" default="" doc="ltr2.yaml (or its directory); empty: the repository's config/"/>
  <arg name="overrides" default="{}" doc="repeat.* config overrides as a YAML mapping"/>
  <arg name="registration" default="inprocess" doc="inprocess, or service (the cmr_server_node)"/>
  <arg name="start_server" default="true" doc="with registration:=service, also start cmr_server_node here"/>
  <arg name="service_timeout_s" default="5.0" doc="wall seconds per registration service call"/>
  <arg name="device" default="cpu" doc="torch device of the server (registration:=service)"/>
  <arg name="radar_topic" default="/radar_enhanced_pcl"/>
  <arg name="radar_form" default="pcl" doc="pcl (sensor_msgs/PointCloud) or pcl2 (PointCloud2)"/>
  <arg name="odom_topic" default="/odom" doc="wheel odometry (a between factor in the repeat graph)"/>
  <arg name="use_wheel_odometry" default="true"/>
  <arg name="cmd_vel_topic" default="/cmd_vel"/>
  <arg name="base_frame" default="base_link"/>
  <arg name="route_frame" default="route"/>
  <arg name="tf_mode" default="base_to_route" doc="base_to_route, route_to_odom, route_to_base or none"/>
  <arg name="extrinsics" default="tf" doc="tf (/tf_static), config (config/sensors) or tf_or_config"/>
  <arg name="tf_timeout_s" default="30.0" doc="wall seconds to wait for the extrinsics on /tf_static"/>
  <arg name="lockstep_ack" default="true" doc="publish /ltr2/frame_ack after each frame (sim lockstep)"/>
  <arg name="frame_log" default="" doc="per-frame JSON-lines log file; empty: none"/>
  <arg name="record" default="true" doc="record the run into the route (what finetune.launch learns from)"/>
  <arg name="rviz" default="false" doc="start rviz with config/rviz/ltr2.rviz"/>
  <arg name="rviz_config" default="$(dirname)/../config/rviz/ltr2.rviz"/>
  <arg name="ns" default="ltr2"/>
  <arg name="node_name" default="repeat"/>
  <arg name="server_name" default="cmr_server"/>
  <arg name="output" default="screen"/>

  <include if="$(eval registration == 'service' and start_server)" file="$(dirname)/cmr_server.launch">
    <arg name="route" value="$(arg route)"/>
    <arg name="wait_for_route_s" value="$(arg wait_for_route_s)"/>
    <arg name="method" value="$(arg method)"/>
    <arg name="checkpoint" value="$(arg checkpoint)"/>
    <arg name="config" value="$(arg config)"/>
    <arg name="device" value="$(arg device)"/>
    <arg name="ns" value="$(arg ns)"/>
    <arg name="node_name" value="$(arg server_name)"/>
    <arg name="output" value="$(arg output)"/>
  </include>

  <group ns="$(arg ns)">
    <node pkg="ltr2_ros" type="repeat_node" name="$(arg node_name)" output="$(arg output)">
      <param name="route" value="$(arg route)"/>
      <param name="wait_for_route_s" value="$(arg wait_for_route_s)"/>
      <param name="method" value="$(arg method)"/>
      <param name="checkpoint" value="$(arg checkpoint)"/>
      <param name="config" value="$(arg config)"/>
      <rosparam param="overrides" subst_value="true">$(arg overrides)</rosparam>
      <param name="registration" value="$(arg registration)"/>
      <param name="service_name" value="/$(arg ns)/$(arg server_name)/register"/>
      <param name="service_timeout_s" value="$(arg service_timeout_s)"/>
      <param name="radar_topic" value="$(arg radar_topic)"/>
      <param name="radar_form" value="$(arg radar_form)"/>
      <param name="odom_topic" value="$(arg odom_topic)"/>
      <param name="use_wheel_odometry" value="$(arg use_wheel_odometry)"/>
      <param name="cmd_vel_topic" value="$(arg cmd_vel_topic)"/>
      <param name="base_frame" value="$(arg base_frame)"/>
      <param name="route_frame" value="$(arg route_frame)"/>
      <param name="tf_mode" value="$(arg tf_mode)"/>
      <param name="extrinsics" value="$(arg extrinsics)"/>
      <param name="tf_timeout_s" value="$(arg tf_timeout_s)"/>
      <param name="lockstep_ack" value="$(arg lockstep_ack)"/>
      <param name="frame_log" value="$(arg frame_log)"/>
      <param name="record" value="$(arg record)"/>
    </node>
  </group>

  <group if="$(arg rviz)">
    <node pkg="rviz" type="rviz" name="rviz_repeat" args="-d $(arg rviz_config)"/>
  </group>
</launch>
