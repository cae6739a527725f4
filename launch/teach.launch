<?xml version="1.0"?>
<!-- LTR2 teach: the teach node records the sensor topics with rosbag record while a person
     drives, and builds the route database from the bag when the drive ends:
       rosservice call /ltr2_teach/finish          (or, with idle_finish_s > 0, when the
                                                     LiDAR topic has been silent that long)
     Progress and the result: rostopic echo /ltr2_teach/status (latched JSON: state
     starting|recording|building|done|failed, bag, route, message, nodes, length_m,
     storage_mb). On a failure, or Ctrl-C before finish, the bag is kept and the node logs
     the commands that build the route from it (rebuild_only:=true below, or the same
     `ltr2 teach` command line). See src/ltr2_ros/src/ltr2_ros/teach_node.py.

     roslaunch launch/teach.launch route:=$HOME/routes/campus.db
     roslaunch launch/teach.launch route:=/tmp/r.db odometry:=topic:/odom idle_finish_s:=3 rviz:=true
     roslaunch launch/teach.launch rebuild_only:=true bag:=$HOME/.ros/ltr2/teach_DATE.bag route:=/tmp/r.db
-->
<launch>
  <arg name="route" default="" doc="route database to write (.db); required"/>
  <arg name="bag" default="" doc="teach bag to record (or, with rebuild_only, to build from); empty: ~/.ros/ltr2/teach_DATE.bag"/>
  <arg name="topics" default="[/rslidar_points, /radar_enhanced_pcl, /radar_enhanced_pcl2, /tf_static, /tf, /odom, /ground_truth/odom]"
       doc="YAML list of topics to record"/>
  <arg name="config" default="$(dirname)/../config/ltr2.yaml" doc="ltr2.yaml with the teach section"/>
  <arg name="odometry" default="" doc="kiss-icp or topic:/odom; empty: the config's teach.odometry.source"/>
  <arg name="selection" default="" doc="adaptive or fixed:DIST_M,YAW_DEG; empty: the config's teach.selection"/>
  <arg name="checkpoint" default="" doc="CMR checkpoint of stage 1; empty: the config's teach.checkpoint, else the shipped one"/>
  <arg name="overrides" default="{}" doc="teach settings as YAML, e.g. {node_selection: {stage1_stride: 4}}"/>
  <arg name="idle_finish_s" default="0" doc="finish when the LiDAR is silent this long (wall s); 0: off"/>
  <arg name="min_frames" default="10" doc="refuse to build from fewer LiDAR frames"/>
  <arg name="rebuild_only" default="false" doc="record nothing; build the route from the existing bag"/>
  <arg name="overwrite" default="false" doc="replace an existing bag / route"/>
  <arg name="compression" default="lz4" doc="rosbag record compression: lz4, bz2 or none"/>
  <arg name="exit_on_done" default="true" doc="the teach node ends after the build (done or failed)"/>
  <arg name="required" default="true" doc="the whole launch ends when the teach node ends"/>
  <arg name="rviz" default="false" doc="start rviz with config/rviz/ltr2.rviz"/>
  <arg name="rviz_config" default="$(dirname)/../config/rviz/ltr2.rviz"/>
  <arg name="node_name" default="ltr2_teach"/>
  <arg name="output" default="screen"/>

  <node pkg="ltr2_ros" type="teach_node" name="$(arg node_name)" output="$(arg output)"
        required="$(arg required)">
    <param name="route" value="$(arg route)"/>
    <param name="bag" value="$(arg bag)"/>
    <rosparam param="topics" subst_value="true">$(arg topics)</rosparam>
    <param name="config" value="$(arg config)"/>
    <param name="odometry" value="$(arg odometry)"/>
    <param name="selection" value="$(arg selection)"/>
    <param name="checkpoint" value="$(arg checkpoint)"/>
    <!-- YAML text, not a rosparam dict: a dict would merge with the keys a previous launch
         left on a long-running master -->
    <param name="overrides" type="str" value="$(arg overrides)"/>
    <param name="idle_finish_s" value="$(arg idle_finish_s)"/>
    <param name="min_frames" value="$(arg min_frames)"/>
    <param name="rebuild_only" value="$(arg rebuild_only)"/>
    <param name="overwrite" value="$(arg overwrite)"/>
    <param name="compression" value="$(arg compression)"/>
    <param name="exit_on_done" value="$(arg exit_on_done)"/>
  </node>

  <group if="$(arg rviz)">
    <node pkg="rviz" type="rviz" name="rviz" args="-d $(arg rviz_config)"/>
  </group>
</launch>
