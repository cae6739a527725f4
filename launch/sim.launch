<?xml version="1.0"?>
<!-- LTR2 simulated campus: the sim node publishes the real drivers' topics
     (/rslidar_points, /radar_enhanced_pcl, /radar_enhanced_pcl2, /odom, /tf, /tf_static),
     ground truth (/ground_truth/odom), the route (/sim/path), /sim/status and, with
     use_sim_time, /clock. See src/ltr2_sim/src/ltr2_sim/sim_node.py for every parameter.

     roslaunch launch/sim.launch scenario:=smoke length:=200 rviz:=true
     roslaunch launch/sim.launch driver:=cmd_vel phase:=repeat lockstep:=true rate:=0
-->
<launch>
  <arg name="scenario" default="smoke" doc="scenario name (smoke, A, B, ...)"/>
  <arg name="seed" default="0" doc="world and noise seed"/>
  <arg name="length" default="0" doc="route length in metres; 0: the scenario's default"/>
  <arg name="phase" default="teach" doc="scenario phase (teach, repeat, ...)"/>
  <arg name="driver" default="pilot" doc="pilot (scripted teach drive) or cmd_vel (follow /cmd_vel)"/>
  <arg name="rate" default="1.0" doc="realtime factor; 0: as fast as possible"/>
  <arg name="lockstep" default="false" doc="after each radar frame wait for /ltr2/frame_ack"/>
  <arg name="lockstep_timeout_s" default="5.0" doc="wall seconds to wait for one ack"/>
  <arg name="lockstep_startup_s" default="30.0" doc="wall seconds to wait for a lockstep consumer at start"/>
  <arg name="exit_on_finish" default="false" doc="shut the node down at the route's end"/>
  <arg name="hold_on_finish" default="true" doc="cmd_vel driver: stop the base at the route's end; false: keep following /cmd_vel"/>
  <arg name="use_sim_time" default="true" doc="the sim node publishes /clock and is the clock"/>
  <arg name="rviz" default="false" doc="start rviz with config/rviz/ltr2.rviz"/>
  <arg name="rviz_config" default="$(dirname)/../config/rviz/ltr2.rviz"/>
  <arg name="node_name" default="ltr2_sim"/>
  <arg name="output" default="screen"/>

  <param name="/use_sim_time" value="$(arg use_sim_time)"/>

  <node pkg="ltr2_sim" type="sim_node" name="$(arg node_name)" output="$(arg output)">
    <param name="scenario" value="$(arg scenario)"/>
    <param name="seed" value="$(arg seed)"/>
    <param name="length" value="$(arg length)"/>
    <param name="phase" value="$(arg phase)"/>
    <param name="driver" value="$(arg driver)"/>
    <param name="rate" value="$(arg rate)"/>
    <param name="lockstep" value="$(arg lockstep)"/>
    <param name="lockstep_timeout_s" value="$(arg lockstep_timeout_s)"/>
    <param name="lockstep_startup_s" value="$(arg lockstep_startup_s)"/>
    <param name="exit_on_finish" value="$(arg exit_on_finish)"/>
    <param name="hold_on_finish" value="$(arg hold_on_finish)"/>
  </node>

  <group if="$(arg rviz)">
    <node pkg="rviz" type="rviz" name="rviz" args="-d $(arg rviz_config)"/>
  </group>
</launch>
