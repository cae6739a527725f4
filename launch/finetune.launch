<?xml version="1.0"?>
<!-- LTR2 fine-tune (paper Sec. III-E, Alg. 2), after a repeat: the fine-tune node evaluates the
     run the repeat node recorded into the route (self-assessed drift, windows, the decision
     rule), adds its samples to the route's library, fine-tunes the CMR when the rule fires
     (or force:=true), gates the result and promotes it into the route's checkpoint history,
     then exits (the launch ends with it: required). The next repeat.launch of the route uses
     the promoted checkpoint. See src/ltr2_ros/src/ltr2_ros/finetune_node.py.

     Progress and the result: rostopic echo /ltr2/finetune/status (latched JSON: stage
     starting|waiting_for_route|evaluate|train|gate|done|failed, message, decision, result)
     and /ltr2/finetune/progress (Float32 in [0, 1]). Files: evaluation_runN.json/.png,
     finetune_K.json, curves_K.png under out (default ROUTE.db.finetune/ beside the route).

     roslaunch launch/finetune.launch route:=$HOME/routes/campus.db
     roslaunch launch/finetune.launch route:=$HOME/routes/campus.db device:=cuda       (on a GPU host)
     roslaunch launch/finetune.launch route:=/abs/r.db run:=3 force:=true epochs:=2 overrides:="{train: {lr: 5.0e-5}}"
-->
<launch>
  <arg name="route" default="" doc="route database with a recorded run (absolute path: nodes start in ~/.ros); required"/>
  <arg name="run" default="latest" doc="run id to evaluate; latest: the newest recorded run"/>
  <arg name="config" default="" doc="ltr2.yaml (or its directory) with the finetune section; empty: the repository's"/>
  <arg name="device" default="cpu" doc="torch device of the training: cpu, or cuda on a GPU host"/>
  <arg name="epochs" default="0" doc="training epochs; 0: the config's finetune.train.epochs"/>
  <arg name="force" default="false" doc="train even when the decision rule does not fire"/>
  <arg name="out" default="" doc="output directory; empty: ROUTE.db.finetune/ beside the route"/>
  <arg name="overrides" default="{}" doc="finetune.* settings as YAML, dotted or nested, e.g. {train.epochs: 2}"/>
  <arg name="wait_for_route_s" default="0" doc="wait this long for the route and a complete recorded run; 0: fail at once"/>
  <arg name="required" default="true" doc="the whole launch ends when the fine-tune node ends"/>
  <arg name="ns" default="ltr2"/>
  <arg name="node_name" default="finetune"/>
  <arg name="output" default="screen"/>

  <group ns="$(arg ns)">
    <node pkg="ltr2_ros" type="finetune_node" name="$(arg node_name)" output="$(arg output)"
          required="$(arg required)">
      <param name="route" value="$(arg route)"/>
      <param name="run" type="str" value="$(arg run)"/>
      <param name="config" value="$(arg config)"/>
      <param name="device" value="$(arg device)"/>
      <param name="epochs" value="$(arg epochs)"/>
      <param name="force" value="$(arg force)"/>
      <param name="out" value="$(arg out)"/>
      <!-- YAML text, not a rosparam dict: a dict would merge with the keys a previous launch
           left on a long-running master -->
      <param name="overrides" type="str" value="$(arg overrides)"/>
      <param name="wait_for_route_s" value="$(arg wait_for_route_s)"/>
    </node>
  </group>
</launch>
