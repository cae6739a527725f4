# LTR2 system parameters. Defaults are the paper's "Parameters of the LTR2 system" table
# (Tab. param); each section is read by one core's config schema. Override any key with
# `--set section.key=value` on the CLI or a launch arg.

doppler:               # Sec. III-D, eq. 10-11: RANSAC ego-velocity from radar Doppler
  min_sample: 3                 # M
  confidence: 0.99              # p
  inlier_ratio: 0.7             # eta, expected
  max_iterations: 120           # N_iter
  inlier_threshold_mps: 0.10    # gamma_doppler
  min_points: 5                 # below: no estimate
  max_condition_number: 1.0e4   # reject ill-conditioned H^T H
  zero_velocity_threshold_mps: 0.05   # median |doppler| below ...
  zero_velocity_min_fraction: 0.5     # ... and this fraction within gamma of zero: the sensor stands still
  min_range_m: 1.0              # nearer points are dropped
  min_inlier_ratio: 0.3         # consensus below this fraction of the points: no estimate
  refine_iterations: 2          # re-select the inliers with the refit, refit again
  noise_floor_mps: 0.01         # lower bound of sigma in the covariance sigma^2 (H^T H)^-1
  prior_gate_mps: 0.25          # with a velocity prior (last frame, odometry): hypotheses farther are skipped
  seed: 0                       # RANSAC sampling seed (deterministic)

preprocess:            # Sec. IV-A
  theta_mask_deg: 135.0         # azimuth of the LiDAR mask around the prior (radar FOV widened)
  elevation_mask_deg: [-30.0, 30.0]   # widened elevation band of the mask
  max_range_m: 80.0
  atmospheric_alpha_per_km: 0.03      # alpha of the pseudo radar intensity
  image_rows: 32                # Helios-32 rings
  image_cols: 675               # 360 deg / 675 columns
  rows_by_ring: true            # non-uniform beams: one row per ring
  min_range_m: 0.0              # range gate from the prior radar pose (LiDAR crop and radar points)
  lidar_config: sensors/helios32.yaml   # ring elevations of the image rows (config dir relative)
  ring_elevations_deg: null     # explicit ring table in ring order; overrides lidar_config
  fov_up_deg: 15.0              # evenly spaced rows over [fov_down, fov_up] when there is no ring table
  fov_down_deg: -55.0
  row_margin_deg: 2.0           # points this far beyond the outermost rings are not projected
  normalization:                # each modality separately, per frame, to [0, 1]
    method: robust_max          # robust_max (x / p_high, keeps eq. 9's proportionality) | log_minmax | fixed
    percentile_low: 1.0         # log_minmax only
    percentile_high: 99.0
    lidar_fixed_scale: 255.0    # fixed: x / scale (per-dataset statistics)
    radar_fixed_scale: 500.0     # sqrt(linear SNR): 500 is a 54 dB return (about p99 in the simulator)

registration:          # classical baselines; every method shares the interface
  max_correspondence_m: 1.5
  max_iterations: 50
  voxel_m: 0.3                  # LiDAR target downsampling (the radar source never is)
  min_radar_points: 8
  min_target_points: 20         # LiDAR points left after downsampling
  min_target_pixels_in_view: 500  # CMR: target pixels inside the radar's widened view (a node has 3400-6000)
  min_fitness: 0.3              # success needs this fraction of radar points matched
  max_correction_m: 2.0         # larger jumps from the prior count as failures
  max_correction_deg: 20.0
  score_sigma_m: 0.3            # score = mean exp(-d^2 / 2 sigma^2) over radar points, d <= max_correspondence_m
  num_threads: 1                # small_gicp; open3d follows OMP_NUM_THREADS
  icp: {}
  gicp: {covariance_neighbours: 20, source_covariance_neighbours: 10}
  ndt:
    resolution_m: 1.0
    outlier_thresholds: [1.0e+5, 9.0]   # one open3d NDT run per gate (squared Mahalanobis), coarse to fine
  gicp_sg: {covariance_neighbours: 20, source_covariance_neighbours: 10}
  vgicp: {voxel_resolution_m: 1.0, covariance_neighbours: 20, source_covariance_neighbours: 10}
  adpgicp:                      # GICP with the radar's measurement uncertainty as covariances
    # A detection is uniform within its resolution cell: sigma = resolution / sqrt(12)
    # (0.86 m, 0.5 deg, 1.0 deg from config/sensors/oculii_eagle.yaml).
    range_sigma_m: 0.248
    azimuth_sigma_deg: 0.144
    elevation_sigma_deg: 0.289
    covariance_neighbours: 20   # LiDAR neighbourhood covariances of the target
    use_driver_accuracy: false  # true: per-point rangeAccu/aziAccu/eleAccu from the driver where present
  cmr_refine:                   # method cmr-gicp (beyond the paper): open3d GICP from the CMR's pose
    max_correspondence_m: 1.0
    max_iterations: 30
    max_correction_m: 0.5       # GICP moving the pose farther is not trusted: the network's pose stands
    max_correction_deg: 3.0
  cmr_plane:                    # methods cmr, cmr-no-intensity (beyond the paper): point-to-plane Gauss-Newton
    # steps on the network's pose in x, y, yaw, weighted by its own point weights (ltr2_cmr/cmr/plane.py).
    # v4 from the nominal prior on the held-out routes: RTE 0.214 -> 0.111 m (campus-long);
    # closed loop on smoke: localization error 0.084 -> 0.021 m (docs/cmr.md). 0: off.
    iterations: 3
    huber_m: 0.05               # point-to-plane residuals beyond are down-weighted (IRLS)
    sigma_residual_m: 0.05      # one point's residual noise, weighed against the prior below
    prior_sigma_t_m: 0.1        # how far the steps may take the pose from the network's, per axis
    prior_sigma_yaw_deg: 1.5
    window: [5, 15]             # full-resolution LiDAR pixels searched around each radar point
    k: 8                        # nearest pixels per radar point for its plane
    min_neighbours: 5
    max_planarity: 0.1          # smallest / middle eigenvalue above this: not a plane
    refit_planes: true          # new neighbours and planes each step; false: the first step's (3.5 ms less
                                # a frame, validation RTE 0.144 against 0.136 m)
  yaw_search:                   # every method (beyond the paper): correlative heading search in front of the
    # registration (ltr2_cmr/registration/yaw_search.py). Headings +-range_deg about the prior, each at its
    # best offset within +-shift_m, scored in a 2-D likelihood field of the teach scan; the best replaces the
    # prior's heading when it scores min_gain + gain_per_deg * |turn| more (docs/cmr.md,
    # "Correlative yaw search"); ~1.6 ms a frame, 2.5 ms with the fine stage below.
    enabled: true
    range_deg: 45.0
    step_deg: 1.0
    shift_m: 0.4                # offsets only score the headings (apply_shift false): the start keeps the
    shift_step_m: 0.4           # prior's position (handing the 0.4 m-grid offset on was 0.01 m worse at 0 deg)
    apply_shift: false
    cell_m: 0.25
    sigma_m: 0.4
    extent_m: 40.0
    band_m: [0.4, 3.0]          # height band above the ground (median height below the sensor, 2-12 m out)
    min_points: 10
    max_points: 100
    min_gain: 0.05
    gain_per_deg: 0.005         # an aliased heading at the search's edge must be clearly better (pedestrians)
    # the fine stage: the start moves to the posterior mean of offsets +-fine_shift_m and headings
    # +-fine_yaw_deg about the heading stage's start, in a sharper field; 0: off. Held-out open loop, cmr at the
    # nominal prior: RTE 0.112 -> 0.099 m (campus-long), 0.140 -> 0.126 m (pedestrians); docs/cmr.md.
    fine_shift_m: 0.8
    fine_step_m: 0.1
    fine_yaw_deg: 2.0
    fine_yaw_step_deg: 0.5
    fine_sigma_m: 0.2
    fine_cell_m: 0.1
    fine_temperature: 0.01      # score difference per e-fold of likelihood (a score is a mean over <= 100 points)
    fine_prior_sigma_m: 0.25    # the prior's expected position error per axis (the benchmark's nominal prior)

teach:                 # Sec. III-C, Alg. 1; read by ltr2_ros.teach.TeachConfig
  odometry:                     # ltr2_cmr.odometry.TeachOdometryConfig
    # kiss-icp | topic:/odom_topic (LIO-SAM, FAST-LIO, wheel odometry). Default: the Scout's wheel
    # odometry. Measured on simulated 80 m teach drives (benchmarks/teach_odometry.py, docs/measured.md):
    # kiss-icp drifts 10 % (smoke) / 44 % (campus-long) per 10 m on the simulator's smooth ground,
    # wheel odometry 1.4 % / 12.8 % (2-D odometry on 3-D slopes; 0.7 % / 5.2 % with the LiDAR attitude below).
    source: topic:/odom
    max_range_m: 80.0
    min_range_m: 1.0
    voxel_size_m: 0.5
    deskew: true
    max_threads: 1
    min_height_m: null             # drop LiDAR points below this height (sensor frame) before kiss-icp
    max_frame_translation_m: 1.0   # larger jumps between 10 Hz frames: track lost
    max_gap_s: 0.5                 # larger LiDAR/odometry gaps: dropped sensor
    # Rescale the odometry's translations to the teach radar's Doppler forward speed (beyond
    # the paper; ltr2_cmr.odometry.doppler_scale_correction): wheel slip makes the Scout's
    # odometry long (the simulator's 1 %), and a featureless corridor leaves nothing else to fix it.
    doppler_scale: true
    doppler_scale_window_m: 40.0       # one least-squares scale per 40 m of path
    doppler_scale_min_speed_mps: 0.3
    doppler_scale_max_ratio_error: 0.2 # |v_doppler / v_odom - 1| above: outlier sample
    doppler_scale_min_samples: 100     # fewer in a window: the route's scale; fewer on the route: none
    # Plausibility (beyond the paper; ltr2_cmr.odometry.odometry_plausibility): the final odometry
    # against the Doppler ego-speed over the whole drive; a frame where only one of them moves counts
    # as disagreement. Bounds measured on simulated drives (docs/teach.md).
    plausibility: refuse               # refuse: no route is written | warn: a warning, marked in the route
    plausibility_min_speed_mps: 0.3    # slower: standing
    plausibility_speed_tolerance: 0.3  # |v_odom / v_doppler - 1| above: the frame disagrees
    plausibility_max_disagreeing_fraction: 0.3
    plausibility_max_length_error: 0.1 # odometry vs Doppler-integrated path length
    plausibility_min_samples: 20
    # Roll, pitch and z of a planar (2-D wheel) odometry from GICP between LiDAR key frames
    # (beyond the paper; ltr2_cmr.lidar_attitude): without it a route over ramps has flat nodes
    # whose scans are pitched by the terrain (median 4 deg, up to 23 deg between nodes on slopes).
    lidar_attitude:
      mode: auto                       # auto: only for a planar odometry | on | off
      passes: 2                        # the 2nd deskews the key frames with the 1st's 3-D track
      keyframe_spacing_m: 1.0
      keyframe_yaw_deg: 10.0
      min_range_m: 1.0
      max_range_m: 40.0
      voxel_m: [0.6, 0.3]              # coarse-to-fine GICP rounds
      max_correspondence_m: [1.5, 0.6]
      max_iterations: 30
      min_fitness: 0.08                # a crest hides most of the next scan: 0.10-0.20 seen with a right match
      max_horizontal_deviation_m: 0.5  # farther from the odometry increment: dropped
      max_yaw_deviation_deg: 5.0
      lidar_sigma_rot_rad: [0.0035, 0.0035, 0.05]  # roll pitch yaw: tight where the ground constrains a scan match
      lidar_sigma_trans_m: [0.3, 0.3, 0.02]        # x y z: the Doppler-scaled wheels are better along the track
      planar_sigma_roll_pitch_rad: 0.3 # a planar odometry does not measure these
      planar_sigma_z_m: 0.5
  selection: adaptive           # adaptive (two-stage, Alg. 1) | fixed:DIST_M,YAW_DEG (e.g. fixed:1.0,10)
  registration_method: cmr      # what stage 1 registers with
  checkpoint: null              # null: the method's shipped one (ltr2_cmr.registration.LEARNED_METHODS)
  node_selection:               # ltr2_gtsam.node_selection.NodeSelectionConfig
    hermite_speed_mps: 1.2      # v_i
    w_pos: 1.0                  # w_pos
    w_rot_m_per_rad: 1.15       # w_rot
    epsilon_global_m: 0.16      # epsilon (mean E over the route; see DESIGN.md)
    epsilon_segment_m: 0.04     # epsilon_seg
    max_refinement_rounds: 50
    stage1_max_error_m: 0.3     # stage 1: a registration farther than this from the odometry truth fails
    stage1_max_error_deg: 3.0
    stage1_stride: 2            # test every 2nd LiDAR frame (5 Hz at 10 Hz)
    stage1_min_gap_frames: 1
    max_node_gap_m: 3.0         # beyond the paper: a node reaches at most 3 m / 20 deg (the small CMR's
    max_node_gap_deg: 20.0      # training offsets are 0-5 m; from an exact prior it "passes" far beyond)
  radar_topic_form: pcl         # pcl (sensor_msgs/PointCloud) | pcl2
  lidar_topic: null             # null: config/sensors topics
  radar_topic: null
  base_frame: base_link
  stage1_confirm: 3             # (L_i, R_j) fails when it and the next 2 tested frames fail (CMR error tail)
  # a node the repeat's registration cannot use as a target (slopes seed 101: a ramp's crest with
  # no LiDAR point in the radar's field of view) moves to the nearest usable frame this many
  # frames away at most, or is dropped; 0: nodes as selected (beyond the paper)
  node_target_search_frames: 10
  stage1_prior:                 # the prior stage 1 registers from: truth moved by N(0, sigma), seeded
    sigma_t_m: 0.1
    sigma_yaw_deg: 1.0
    seed: 0

repeat:                # Sec. III-D; read by ltr2_ros.repeat.RepeatConfig
  method: cmr                   # cmr | cmr-gicp | cmr-no-intensity | icp | gicp | ndt | gicp_sg | vgicp | adpgicp
  checkpoint: null              # null: the method's shipped one (ltr2_cmr.registration.LEARNED_METHODS)
  switch_delta_m: 0.12          # delta: keep the target node while the base offset >= delta
  switch_when_behind: true      # beyond the paper: switch once the node is behind the robot
  max_switch_per_frame: 2       # a heading error must not make the target skip down the route
  stand_in_nodes: 2             # a target the method cannot use (no LiDAR in the radar's view): the next usable node ahead
  radar_rate_hz: 14.0
  min_radar_points: 20
  blind_dead_reckoning_m: 2.0   # fewer (all finite) points: on the wheels at degraded speed this far (a ramp crest)
  max_frame_gap_s: 0.5
  doppler_yaw_sigma_floor_deg: 1.5   # per frame: the yaw rate from a 0.3 m lever arm is weak (crowds)
  doppler_roll_pitch_sigma_deg: 0.115  # per frame; the Doppler does not observe them (1.5 did not save slopes)
  teach_attitude: true          # the prediction takes roll, pitch, z from the teach track where the robot is (3-D routes)
  terrain_prior:                # beyond the paper, with teach_attitude on a 3-D route: the ground as a graph prior
    enabled: true               # tight in roll, pitch, height; free in x, y, yaw (RepeatPipeline._terrain_prior)
    sigma_roll_pitch_deg: 0.5
    sigma_z_m: 0.05
  wheel_noise:                  # the wheel odometry's between factor, per radar frame (RepeatPipeline; beyond the paper)
    mode: fixed                 # fixed: fixed_sigmas | motion: from the frame's motion (skid-steer; measured: docs/repeat.md)
    fixed_sigmas: [0.02, 0.02, 0.005, 0.01, 0.01, 0.02]  # roll pitch yaw (rad), x y z (m)
    yaw_per_turned: 0.08        # motion: 1-sigma yaw per radian turned (the sim's Scout slips 4 % +- 2 %)
    yaw_deg_per_m: 0.2          # motion: 1-sigma yaw per metre driven
    translation_per_m: 0.1      # motion: 1-sigma x, y per metre driven (as the fixed 0.01 m a frame at 1.2 m/s)
    floor_deg: 0.02
    floor_m: 0.002
  max_correction_m: 0.6         # registrations farther than this from the motion prediction are rejected
  max_correction_deg: 5.0
  tracking_prior_sigma_m: 0.05  # the prediction's position error per axis, for the yaw search's fine stage
                                # (place recognition and relocalisation keep its fine_prior_sigma_m)
  drop_moving_points: false     # true: register only the Doppler inliers (measured worse: docs/repeat.md)
  doppler_wheel_gate: true      # Doppler RANSAC only near the wheels' velocity (crowds outnumber the static points)
  target_cache_nodes: 12
  prefetch_nodes: 2
  prefetch_background: true     # prepare upcoming nodes outside the frames' latency ...
  prefetch_worker: process      # ... in a second process for the CMR (a thread slowed the frames 2.5x: GIL)
  freeze_gc_at_start: true      # gc.freeze() once localized: no 35-120 ms full collections inside frames
  place_recognition:
    node_stride: 1
    start_window: 8             # first localization tries the route's first nodes, then all (null: all at once)
    start_score_margin: 0.1     # ... and takes the first within 0.1 of the best score (corridors alias)
    local_behind: 2             # relocalization after a loss: nodes around the target, from the
    local_ahead: 3              # dead-reckoned pose; global search only beyond max_dead_reckoning_m
    max_local_correction_m: 1.0
    max_local_correction_deg: 10.0
    relocalization_budget_m: 1.0    # successive local relocalizations together (parked-cars: five walked 6.5 m)
    relocalization_budget_deg: 10.0
    relocalization_memory_m: 5.0    # ... until the robot has tracked this far again
    local_attempts_before_reset: 28   # failed local attempts in a row (standing still): the budget is whole again
    max_dead_reckoning_m: 10.0
    min_score: 0.3
    max_offset_m: 3.0
  degeneracy:                   # ltr2_cmr.degeneracy.DegeneracyConfig (beyond the paper): corridors
    enabled: true               # along a direction a node's scan does not constrain, a registration
    voxel_m: 0.3                # keeps the prior's translation and its sigma grows to sigma_degenerate_m
    normal_radius_m: 1.0
    max_range_m: 40.0
    min_normals: 50             # fewer structure normals: no verdict
    ratio_degenerate: 0.05      # weak/strong eigenvalue of sum(n n^T): corridor nodes 0.03-0.12,
    ratio_observed: 0.10        # every other scenario's nodes 0.10-0.99 (measured)
    sigma_degenerate_m: 1.0     # 10 m let millimetre residuals slide the estimate along the corridor (docs/repeat.md)
    min_observed_fix: 0.5       # a registration to a node observed at least this much ends weak-axis dead reckoning
  graph:                        # ltr2_gtsam.repeat_graph.RepeatGraphConfig
    lag_s: 3.0
    registration_sigma_t_m: 0.20      # the small CMR's error at node offsets (measured, docs/measured.md)
    registration_sigma_rot_deg: 2.0
    robust_kernel: cauchy
    robust_k: 1.0
    motion_sigma_floor_t_m: 0.005     # per frame (0.085 m at 1.2 m/s and 14 Hz)
    motion_sigma_floor_rot_deg: 0.1
    wheel_sigma_floor_t_m: 0.005      # the wheel factor's floors (repeat.wheel_noise is its covariance); with
    wheel_sigma_floor_rot_deg: 0.1    # wheel_noise.mode=motion, 0.001 / 0.01 let the wheels hold the heading
    smoother: batch
  health:                       # ltr2_ros.health.HealthConfig
    min_score_ok: 0.35            # CMR scores of good registrations: 0.35-0.75 (kernel inlier fraction)
    min_score_degraded: 0.25
    max_innovation_m: 0.5
    max_innovation_deg: 10.0
    max_position_sigma_m: 0.3
    lost_after_failures: 5
    recover_after_successes: 3
    max_dead_reckoning_m: 3.0
    # along degenerate nodes (a corridor) the registrations are accepted but the along-track
    # position is the Doppler's and the wheels': bound it. 350 m: where the simulator's measured
    # along-track drift (0.51 m over 300 m of corridor, 0.17 %) reaches max_correction_m (0.6 m),
    # beyond which the first registration out of the corridor would be rejected. Set it from the
    # robot's own odometry drift: max_correction_m / drift rate
    max_weak_axis_dead_reckoning_m: 350.0
    stale_sensor_s: 0.5
    max_time_jump_back_s: 0.05
    # input faults are frame faults: a frame stamped this far ahead of / behind the clock is
    # rejected (counted by reason), the next good one processed; a clock read back by more than
    # clock_jump_back_s resets the repeat by itself (rosbag play --loop, a restarted simulator)
    max_future_stamp_s: 0.5
    max_past_stamp_s: 2.0
    clock_jump_back_s: 1.0
    restart_after_frames: 3     # without a clock: frames agreeing on a new time that make it the clock
  tracking:                     # ltr2_ros.tracking.TrackingConfig
    speed_mps: 1.2              # v_i
    lookahead_m: 1.5
    min_lookahead_m: 0.6
    max_linear_mps: 1.5         # Scout 2.0
    max_angular_rps: 0.5235
    max_linear_accel: 1.0
    max_angular_accel: 2.0
    max_lateral_accel: 0.6
    goal_tolerance_m: 0.3
    slow_down_distance_m: 2.0
    rotate_in_place_deg: 60.0

finetune:              # Sec. III-E, Alg. 2; read by ltr2_cmr.finetune.config.FinetuneConfig
  # sliding windows along the teach path (arc length of each frame's nearest teach point)
  window_m: 10.0                # ~8 s of driving, ~110 radar frames at 1.2 m/s and 14 Hz
  stride_m: 5.0                 # half a window: every frame lies in two windows
  min_window_frames: 10
  classifier: offset            # offset: negative when mu - a*sigma - b > 0 (DESIGN.md); paper: a*sigma - mu - b > 0
  a: 0.3
  b: 0.245
  positive_margin_m: 0.1        # positive: mu - a*sigma - b < -0.1 m (consistent, not borderline)
  positive_ratio: 3.0           # r_a: positive samples per negative one
  tau_mu_m: 0.25                # the rule: max mu of the negative windows > tau_mu ...
  min_negative_length_m: 400.0  # ... or the negative windows cover more than L_min
  frames: registered            # registered (every successful registration) | accepted
  seed: 0
  train:
    epochs: 30
    lr: 1.0e-4
    ssim_weight: 0.5            # lambda of eq. 17 (the paper gives none)
    anchor_weight: 1.0          # beta: positives pulled to the repeat's accepted poses (0: the paper's loss alone)
    pairs_per_node: 2
    max_steps_per_epoch: 120    # an epoch visits a random subset of the nodes beyond this (30 epochs in ~25 min on 2 cores)
    anchors_per_node: 2
    nn_max_m: 1.0
    heldout_fraction: 0.2
    trainable: ["radar_geo.", "radar_int.", "levels."]   # the LiDAR branches stay frozen (cached node features)
    grad_clip: 10.0
    torch_threads: 1             # 0: all cores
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
