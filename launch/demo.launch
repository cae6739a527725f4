<?xml version="1.0"?>
<!-- LTR2 live demo: the simulated campus drives the repeat. The sim runs the smoke
     scenario's repeat world with the base following /cmd_vel, in lockstep with the repeat
     node (sim time stops after each radar frame until the node has answered it), and the
     repeat node follows the route that `make demo` builds (runs/demo/route.db: the smoke
     teach, seed 0, scenario length).

     make demo                                   # once: builds the route
     roslaunch launch/demo.launch                # headless; watch /ltr2/repeat/status
     roslaunch launch/demo.launch rviz:=true     # with rviz (LTR2_WITH_RVIZ=1 make setup once)
     roslaunch launch/demo.launch route:=$PWD/runs/smoke.db seed:=3 length:=200

     scenario / seed / length must be those the route was taught on.
-->
<launch>
  <arg name="route" default="$(dirname)/../runs/demo/route.db" doc="route database (make demo builds the default)"/>
  <arg name="scenario" default="smoke"/>
  <arg name="seed" default="0"/>
  <arg name="length" default="0" doc="route length in metres; 0: the scenario's default"/>
  <arg name="method" default="cmr"/>
  <arg name="checkpoint" default=""/>
  <arg name="registration" default="inprocess" doc="inprocess or service"/>
  <arg name="rate" default="1.0" doc="sim realtime factor; 0: as fast as the repeat answers"/>
  <arg name="lockstep" default="true"/>
  <arg name="rviz" default="false" doc="start rviz (needs a display and Debian's rviz)"/>
  <arg name="output" default="screen"/>

  <include file="$(dirname)/sim.launch">
    <arg name="scenario" value="$(arg scenario)"/>
    <arg name="seed" value="$(arg seed)"/>
    <arg name="length" value="$(arg length)"/>
    <arg name="phase" value="repeat"/>
    <arg name="driver" value="cmd_vel"/>
    <arg name="rate" value="$(arg rate)"/>
    <arg name="lockstep" value="$(arg lockstep)"/>
    <arg name="lockstep_timeout_s" value="30.0"/>
    <arg name="lockstep_startup_s" value="120.0"/>
    <arg name="hold_on_finish" value="false"/>
    <arg name="use_sim_time" value="true"/>
    <arg name="rviz" value="$(arg rviz)"/>
    <arg name="output" value="$(arg output)"/>
  </include>

  <include file="$(dirname)/repeat.launch">
    <arg name="route" value="$(arg route)"/>
    <arg name="method" value="$(arg method)"/>
    <arg name="checkpoint" value="$(arg checkpoint)"/>
    <arg name="registration" value="$(arg registration)"/>
    <arg name="lockstep_ack" value="$(arg lockstep)"/>
    <arg name="output" value="$(arg output)"/>
  </include>
</launch>
