# CMR network at the paper's size (Sec. V-A), for GPUs; train with torchrun on several GPUs.
name: paper
model:
  # Sec. V-A: window 4, shift 2; image 32 x 675 (Helios, self-collected; VoD: [64, 768]).
  # The paper gives no widths/depths: these follow Swin-T proportions at a width that
  # trains on GPUs in reasonable time.
  image_size: [32, 675]
  patch_size: [2, 4]          # stage 0 at 16 x 169, then 8 x 85, 4 x 43, 2 x 22
  channels: [32, 64, 128, 256]
  depths: [2, 2, 4, 2]
  heads: [2, 4, 8, 8]
  window: 4
  shift: 2
  mlp_ratio: 4.0
  xyz_scale: 10.0
  use_intensity: true
  use_doppler: false
  n_scales: 4
  pose_head: regress
  assoc_dim: [128, 128, 64, 64]  # coarse -> fine
  assoc_heads: 4
  k_neighbours: 16
  search_window: [3, 9]
  radar_neighbours: 16
  patch_grid: [2, 4]
  cross_patch_heads: 4
  detach_between_levels: false
train:
  # ltr2_cmr.cmr.train.TrainConfig at the paper's settings (Sec. V-A); torchrun --nproc_per_node=N
  epochs: 60
  batch_size: 16              # global batch, split over the ranks
  lr: 2.0e-3                  # Adam (0.9, 0.999)
  lr_min: 1.0e-5
  decay: exponential
  decay_every_steps: 1        # paper: every 350k steps; here gamma reaches lr_min at the last step
  grad_clip: 10.0
  num_workers: 6              # per rank
  seed: 0
  val_fraction: 0.2
  best_metric: val_rte
  device: auto
  augment:
    sigma_t_m: 0.25
    sigma_z_m: 0.02
    sigma_yaw_deg: 5.0
    max_yaw_deg: 15.0
    max_t_m: 1.0
    sigma_roll_pitch_deg: 1.0
  data:
    ground_truth_topic: /ground_truth/odom
    odom_topic: /ground_truth/odom
    max_pair_distance_m: 3.0
    radar_per_lidar: 3
    max_dt_s: 0.2
    radar_stride: 1
  loss:
    level_weights: [1.6, 0.8, 0.4, 0.2]
    s_q_init: -2.5
    s_t_init: 0.0
