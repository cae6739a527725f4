<?xml version="1.0"?>
<!-- LTR2 registration server: a route's registration method (the CMR) behind the service
     ~register (ltr2_ros/Register), for repeat.launch registration:=service. Parameters:
     src/ltr2_ros/src/ltr2_ros/cmr_server_node.py. It loads the route's active (fine-tuned)
     checkpoint unless checkpoint:= names one, and reports its choice on ~status (latched).

     repeat.launch starts it itself (start_server:=true). To run the network on another host
     (a GPU machine), start it there with the same ROS master and the route file, and the
     repeat without it:

     host A$ roslaunch launch/cmr_server.launch route:=/abs/path/route.db device:=cuda
     host B$ roslaunch launch/repeat.launch route:=/abs/path/route.db registration:=service start_server:=false
-->
<launch>
  <arg name="route" default="" doc="route database (absolute path: nodes start in ~/.ros); required"/>
  <arg name="wait_for_route_s" default="0" doc="wait this long for the route to appear complete; 0: fail at once"/>
  <arg name="method" default="cmr" doc="registration method"/>
  <arg name="checkpoint" default="" doc="CMR checkpoint; empty: the route's active (fine-tuned) one, else the config's or the shipped one"/>
  <arg name="config" default="" doc="ltr2.yaml (or its directory); empty: the repository's"/>
  <arg name="device" default="cpu" doc="torch device: cpu or cuda"/>
  <arg name="torch_threads" default="1" doc="torch CPU threads"/>
  <arg name="ns" default="ltr2" doc="namespace; the service is /NS/NODE_NAME/register"/>
  <arg name="node_name" default="cmr_server"/>
  <arg name="output" default="screen"/>

  <group ns="$(arg ns)">
    <node pkg="ltr2_ros" type="cmr_server_node" name="$(arg node_name)" output="$(arg output)">
      <param name="route" value="$(arg route)"/>
      <param name="wait_for_route_s" value="$(arg wait_for_route_s)"/>
      <param name="method" value="$(arg method)"/>
      <param name="checkpoint" value="$(arg checkpoint)"/>
      <param name="config" value="$(arg config)"/>
      <param name="device" value="$(arg device)"/>
      <param name="torch_threads" value="$(arg torch_threads)"/>
    </node>
  </group>
</launch>
