<?xml version="1.0"?>
<package format="2">
  <name>ltr2_cmr</name>
  <version>0.1.0</version>
  <description>LTR2 cross-modal registration: frames and preprocessing, Doppler ego-velocity, the CMR network, training, the fine-tuning phase (self-assessed drift, sample library, self-supervised losses, gate, checkpoint history) and classical registration baselines.</description>
  <maintainer email="ltr2@example.com">LTR2 maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>ltr2_core</exec_depend>
  <exec_depend>ltr2_gtsam</exec_depend>
  <test_depend>rostest</test_depend>
</package>
