# AgileX Scout 2.0 base with the paper's sensor mounting.
name: scout_2
cmd_vel_topic: /cmd_vel
odom_topic: /odom
odom_rate_hz: 50.0
base_frame: base_link
odom_frame: odom
max_linear_mps: 1.5
max_angular_radps: 0.5235
max_linear_accel_mps2: 1.0
max_angular_accel_radps2: 1.5
wheel_base_m: 0.498      # distance between left and right wheels
body_height_m: 0.35      # base_link above the ground contact
# Skid-steer slip: the true yaw rate is (1 - slip) of the commanded one, with noise;
# forward speed loses a little on slopes. Wheel odometry integrates what the wheels do.
yaw_slip_fraction: 0.04
yaw_slip_noise: 0.02
linear_slip_fraction: 0.01
linear_noise_mps: 0.01
cmd_timeout_s: 0.5       # base stops when /cmd_vel goes quiet (watchdog)
extrinsics:
  # T_base_sensor as x y z (m) and roll pitch yaw (deg)
  lidar: {xyz: [0.05, 0.0, 0.62], rpy_deg: [0.0, 0.0, 0.0]}
  radar: {xyz: [0.36, 0.0, 0.30], rpy_deg: [0.0, 0.0, 0.0]}
