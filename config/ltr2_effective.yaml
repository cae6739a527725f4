# Every parameter the system runs with, as `ltr2 config show` prints it: the models' defaults
# (the paper's values where it gives them, Tab. param) with config/ltr2.yaml applied. Generated and
# never edited: regenerate it with `ltr2 config show` (everything below this header);
# tests/test_config_show.py checks it is current. Change a parameter in config/ltr2.yaml (or a
# model's default), then regenerate.

doppler:
  min_sample: 3
  confidence: 0.99
  inlier_ratio: 0.7
  max_iterations: 120
  inlier_threshold_mps: 0.1
  min_points: 5
  max_condition_number: 10000.0
  zero_velocity_threshold_mps: 0.05
  zero_velocity_min_fraction: 0.5
  min_range_m: 1.0
  min_inlier_ratio: 0.3
  refine_iterations: 2
  noise_floor_mps: 0.01
  prior_gate_mps: 0.25
  seed: 0
preprocess:
  theta_mask_deg: 135.0
  elevation_mask_deg: [-30.0, 30.0]
  min_range_m: 0.0
  max_range_m: 80.0
  atmospheric_alpha_per_km: 0.03
  image_rows: 32
  image_cols: 675
  rows_by_ring: true
  lidar_config: sensors/helios32.yaml
  ring_elevations_deg: null
  fov_up_deg: 15.0
  fov_down_deg: -55.0
  row_margin_deg: 2.0
  normalization:
    method: robust_max
    percentile_low: 1.0
    percentile_high: 99.0
    lidar_fixed_scale: 255.0
    radar_fixed_scale: 500.0
registration:
  max_correspondence_m: 1.5
  max_iterations: 50
  voxel_m: 0.3
  min_radar_points: 8
  min_target_points: 20
  min_target_pixels_in_view: 500
  min_fitness: 0.3
  max_correction_m: 2.0
  max_correction_deg: 20.0
  score_sigma_m: 0.3
  rigid_tolerance: 0.0001
  num_threads: 1
  icp: {}
  gicp:
    covariance_neighbours: 20
    source_covariance_neighbours: 10
    epsilon: 0.001
  ndt:
    resolution_m: 1.0
    min_points_per_voxel: 6
    outlier_thresholds: [100000.0, 9.0]
    covariance_regularization: 0.001
    neighbour_search: 1
    target: downsampled
  gicp_sg:
    covariance_neighbours: 20
    source_covariance_neighbours: 10
  vgicp:
    voxel_resolution_m: 1.0
    covariance_neighbours: 20
    source_covariance_neighbours: 10
  adpgicp:
    range_sigma_m: 0.248
    azimuth_sigma_deg: 0.144
    elevation_sigma_deg: 0.289
    covariance_neighbours: 20
    use_driver_accuracy: false
    min_sigma_m: 0.02
  cmr_refine:
    max_correspondence_m: 1.0
    max_iterations: 30
    max_correction_m: 0.5
    max_correction_deg: 3.0
  cmr_plane:
    iterations: 3
    huber_m: 0.05
    sigma_residual_m: 0.05
    prior_sigma_t_m: 0.1
    prior_sigma_yaw_deg: 1.5
    window: [5, 15]
    k: 8
    min_neighbours: 5
    max_planarity: 0.1
    refit_planes: true
  yaw_search:
    enabled: true
    range_deg: 45.0
    step_deg: 1.0
    shift_m: 0.4
    shift_step_m: 0.4
    cell_m: 0.25
    sigma_m: 0.4
    extent_m: 40.0
    band_m: [0.4, 3.0]
    ground_ring_m: [2.0, 12.0]
    min_points: 10
    max_points: 100
    min_gain: 0.05
    gain_per_deg: 0.005
    apply_shift: false
    fine_shift_m: 0.8
    fine_step_m: 0.1
    fine_yaw_deg: 2.0
    fine_yaw_step_deg: 0.5
    fine_sigma_m: 0.2
    fine_cell_m: 0.1
    fine_temperature: 0.01
    fine_prior_sigma_m: 0.25
teach:
  odometry:
    source: topic:/odom
    max_range_m: 80.0
    min_range_m: 1.0
    voxel_size_m: 0.5
    deskew: true
    max_points_per_voxel: 20
    max_threads: 1
    min_height_m: null
    max_frame_translation_m: 1.0
    max_gap_s: 0.5
    doppler_scale: true
    doppler_scale_window_m: 40.0
    doppler_scale_min_speed_mps: 0.3
    doppler_scale_max_ratio_error: 0.2
    doppler_scale_min_samples: 100
    plausibility: refuse
    plausibility_min_speed_mps: 0.3
    plausibility_speed_tolerance: 0.3
    plausibility_max_disagreeing_fraction: 0.3
    plausibility_max_length_error: 0.1
    plausibility_min_samples: 20
    lidar_attitude:
      mode: auto
      passes: 2
      keyframe_spacing_m: 1.0
      keyframe_yaw_deg: 10.0
      min_range_m: 1.0
      max_range_m: 40.0
      voxel_m: [0.6, 0.3]
      max_correspondence_m: [1.5, 0.6]
      max_iterations: 30
      min_fitness: 0.08
      max_horizontal_deviation_m: 0.5
      max_yaw_deviation_deg: 5.0
      lidar_sigma_rot_rad: [0.0035, 0.0035, 0.05]
      lidar_sigma_trans_m: [0.3, 0.3, 0.02]
      planar_sigma_roll_pitch_rad: 0.3
      planar_sigma_z_m: 0.5
  selection: adaptive
  registration_method: cmr
  checkpoint: null
  node_selection:
    hermite_speed_mps: 1.2
    w_pos: 1.0
    w_rot_m_per_rad: 1.15
    epsilon_global_m: 0.16
    epsilon_segment_m: 0.04
    max_refinement_rounds: 50
    stage1_max_error_m: 0.3
    stage1_max_error_deg: 3.0
    stage1_stride: 2
    stage1_min_gap_frames: 1
    max_node_gap_m: 3.0
    max_node_gap_deg: 20.0
  stage1_prior:
    sigma_t_m: 0.1
    sigma_yaw_deg: 1.0
    seed: 0
  stage1_confirm: 3
  node_target_search_frames: 10
  radar_topic_form: pcl
  lidar_topic: null
  radar_topic: null
  base_frame: base_link
repeat:
  method: cmr
  checkpoint: null
  switch_delta_m: 0.12
  switch_when_behind: true
  max_switch_per_frame: 2
  stand_in_nodes: 2
  radar_rate_hz: 14.0
  min_radar_points: 20
  blind_dead_reckoning_m: 2.0
  max_frame_gap_s: 0.5
  doppler_yaw_sigma_floor_deg: 1.5
  doppler_roll_pitch_sigma_deg: 0.115
  teach_attitude: true
  terrain_prior:
    enabled: true
    sigma_roll_pitch_deg: 0.5
    sigma_z_m: 0.05
  wheel_noise:
    mode: fixed
    fixed_sigmas: [0.02, 0.02, 0.005, 0.01, 0.01, 0.02]
    yaw_per_turned: 0.08
    yaw_deg_per_m: 0.2
    translation_per_m: 0.1
    floor_deg: 0.02
    floor_m: 0.002
  max_correction_m: 0.6
  max_correction_deg: 5.0
  tracking_prior_sigma_m: 0.05
  drop_moving_points: false
  doppler_wheel_gate: true
  target_cache_nodes: 12
  prefetch_nodes: 2
  prefetch_background: true
  prefetch_worker: process
  freeze_gc_at_start: true
  place_recognition:
    node_stride: 1
    start_window: 8
    start_score_margin: 0.1
    local_behind: 2
    local_ahead: 3
    max_local_correction_m: 1.0
    max_local_correction_deg: 10.0
    relocalization_budget_m: 1.0
    relocalization_budget_deg: 10.0
    relocalization_memory_m: 5.0
    local_attempts_before_reset: 28
    max_dead_reckoning_m: 10.0
    min_score: 0.3
    max_offset_m: 3.0
  degeneracy:
    enabled: true
    voxel_m: 0.3
    normal_radius_m: 1.0
    normal_max_nn: 20
    min_range_m: 1.0
    max_range_m: 40.0
    max_normal_z: 0.7
    min_normals: 50
    ratio_degenerate: 0.05
    ratio_observed: 0.1
    sigma_degenerate_m: 1.0
    min_observed_fix: 0.5
  graph:
    lag_s: 3.0
    registration_sigma_t_m: 0.2
    registration_sigma_rot_deg: 2.0
    robust_kernel: cauchy
    robust_k: 1.0
    motion_sigma_floor_t_m: 0.005
    motion_sigma_floor_rot_deg: 0.1
    wheel_sigma_floor_t_m: 0.005
    wheel_sigma_floor_rot_deg: 0.1
    missing_motion_sigma_t_m: 1.0
    missing_motion_sigma_rot_deg: 20.0
    initial_prior_sigma_t_m: 1.0
    initial_prior_sigma_rot_deg: 10.0
    smoother: batch
    outlier_chi2: 22.458
    max_iterations: 50
    relinearize_threshold: 0.01
    incremental_extra_updates: 1
    keep_history: true
  health:
    min_score_ok: 0.35
    min_score_degraded: 0.25
    max_innovation_m: 0.5
    max_innovation_deg: 10.0
    max_position_sigma_m: 0.3
    lost_after_failures: 5
    recover_after_successes: 3
    max_dead_reckoning_m: 3.0
    max_weak_axis_dead_reckoning_m: 350.0
    stale_sensor_s: 0.5
    max_time_jump_back_s: 0.05
    max_future_stamp_s: 0.5
    max_past_stamp_s: 2.0
    clock_jump_back_s: 1.0
    restart_after_frames: 3
    degraded_speed_scale: 0.5
  tracking:
    speed_mps: 1.2
    lookahead_m: 1.5
    min_lookahead_m: 0.6
    max_linear_mps: 1.5
    max_angular_rps: 0.5235
    max_linear_accel: 1.0
    max_angular_accel: 2.0
    max_lateral_accel: 0.6
    kp_heading: 0.1
    kd_heading: 0.4
    derivative_filter_s: 0.1
    goal_tolerance_m: 0.3
    slow_down_distance_m: 2.0
    min_speed_mps: 0.1
    rotate_in_place_deg: 60.0
    search_ahead_m: 3.0
finetune:
  window_m: 10.0
  stride_m: 5.0
  min_window_frames: 10
  classifier: offset
  a: 0.3
  b: 0.245
  positive_margin_m: 0.1
  positive_ratio: 3.0
  tau_mu_m: 0.25
  min_negative_length_m: 400.0
  frames: registered
  seed: 0
  train:
    epochs: 30
    lr: 0.0001
    ssim_weight: 0.5
    anchor_weight: 1.0
    pairs_per_node: 2
    max_steps_per_epoch: 120
    anchors_per_node: 2
    nn_max_m: 1.0
    heldout_fraction: 0.2
    trainable: [radar_geo., radar_int., levels.]
    grad_clip: 10.0
    torch_threads: 1
    seed: 0
    ssim:
      rows: 16
      cols: 96
      azimuth_deg: 140.0
      elevation_deg: [-30.0, 30.0]
      max_range_m: 60.0
      blur_sigma_px: 1.0
      window: 5
  gate:
    positive_tolerance_m: 0.005
    min_negative_gain_m: 0.0
    max_frames: 300
