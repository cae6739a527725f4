# CMR network sized for 2 CPU cores: trains in under an hour there and runs in real time
# with cached LiDAR features. `model:` is read by ltr2_cmr.cmr.config.CMRModelConfig,
# `train:` by ltr2_cmr.cmr.train.TrainConfig.
name: small
model:
  image_size: [32, 675]
  patch_size: [2, 4]          # stage 0 at 16 x 169, then 8 x 85, 4 x 43, 2 x 22
  channels: [16, 32, 48, 64]
  depths: [2, 2, 2, 2]        # W-MSA + SW-MSA per stage
  heads: [1, 2, 2, 4]
  window: 4
  shift: 2
  mlp_ratio: 2.0
  xyz_scale: 10.0
  use_intensity: true
  use_doppler: false
  n_scales: 4                 # association on stage 3, refinements on stages 2, 1, 0
  pose_head: regress
  assoc_dim: [32, 32, 32, 16] # coarse -> fine
  assoc_heads: 2
  k_neighbours: 8
  search_window: [3, 7]
  radar_neighbours: 8
  patch_grid: [2, 4]
  cross_patch_heads: 2
  detach_between_levels: false
train:
  # ltr2_cmr.cmr.train.TrainConfig; 2 CPU cores: a smaller batch, a capped pair count
  epochs: 20
  batch_size: 8               # global batch (split over DDP ranks); the paper uses 16
  lr: 2.0e-3                  # Adam (0.9, 0.999), paper Sec. V-A
  lr_min: 1.0e-5
  decay: exponential
  decay_every_steps: 1        # gamma derived so lr reaches lr_min at the last step
  grad_clip: 10.0
  num_workers: 1
  seed: 0
  val_fraction: 0.2           # held-out sequences when no --val bags are given
  max_train_pairs: 600        # ~75 steps an epoch
  max_val_pairs: 120
  best_metric: val_rte
  device: auto
  augment:                    # prior = truth perturbed in the radar frame, fresh every epoch
    sigma_t_m: 0.25           # per horizontal axis
    sigma_z_m: 0.02
    sigma_yaw_deg: 5.0
    max_yaw_deg: 15.0
    max_t_m: 1.0
    sigma_roll_pitch_deg: 1.0
  data:
    ground_truth_topic: /ground_truth/odom   # teach/repeat pairs (simulator)
    odom_topic: /ground_truth/odom           # single bags; on a robot: its odometry topic
    single_poses: topic                      # single bags: odom_topic's poses, or kiss-icp (LiDAR odometry,
                                             # settings under lidar_odometry:, defaults as teach.odometry)
    max_pair_distance_m: 3.0
    pair_ahead_m: [0.0, 5.0]                 # teach/repeat: LiDAR 0-5 m ahead of the radar (a node spacing)
    radar_per_lidar: 3                       # N radar frames per LiDAR frame (single bags)
    max_dt_s: 0.2
    radar_stride: 2
  loss:
    level_weights: [1.6, 0.8, 0.4, 0.2]      # finest level first
    s_q_init: -2.5
    s_t_init: 0.0
