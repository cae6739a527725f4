# LTR2 system parameters: only what differs from the config models' defaults. Each section is
# read by one pydantic model (named below), whose fields hold every default with the doc comment
# that explains it; the defaults are the paper's "Parameters of the LTR2 system" table (Tab.
# param). Everything not written here is the model's default: `ltr2 config show [--section NAME]`
# prints the effective config, and config/ltr2_effective.yaml holds it with every parameter
# listed. Override any key with `--set section.key=value` on the CLI or a launch arg.

doppler: {}            # Sec. III-D, eq. 10-11: RANSAC ego-velocity from radar Doppler; ltr2_cmr.doppler.DopplerConfig

preprocess: {}         # Sec. IV-A; ltr2_cmr.preprocess.PreprocessConfig

registration:          # classical baselines and the CMR; ltr2_cmr.registration.base.RegistrationConfig
  cmr_plane:                    # methods cmr, cmr-no-intensity (beyond the paper): point-to-plane Gauss-Newton
    # steps on the network's pose in x, y, yaw, weighted by its own point weights (ltr2_cmr/cmr/plane.py).
    # v4 from the nominal prior on the held-out routes: RTE 0.214 -> 0.111 m (campus-long);
    # closed loop on smoke: localization error 0.084 -> 0.021 m (docs/cmr.md). 0: off.
    iterations: 3
  yaw_search:                   # every method (beyond the paper): correlative heading search in front of the
    # registration (ltr2_cmr/registration/yaw_search.py); ~1.6 ms a frame, 2.5 ms with the fine stage below.
    enabled: true
    # the fine stage: the start moves to the posterior mean of offsets +-fine_shift_m and headings
    # +-fine_yaw_deg about the heading stage's start, in a sharper field; 0: off. Held-out open loop, cmr at the
    # nominal prior: RTE 0.112 -> 0.099 m (campus-long), 0.140 -> 0.126 m (pedestrians); docs/cmr.md.
    fine_shift_m: 0.8

teach:                 # Sec. III-C, Alg. 1; ltr2_ros.teach.TeachConfig
  odometry:                     # ltr2_cmr.odometry.TeachOdometryConfig
    # kiss-icp | topic:/odom_topic (LIO-SAM, FAST-LIO, wheel odometry). Default: the Scout's wheel
    # odometry. Measured on simulated 80 m teach drives (benchmarks/teach_odometry.py, docs/measured.md):
    # kiss-icp drifts 10 % (smoke) / 44 % (campus-long) per 10 m on the simulator's smooth ground,
    # wheel odometry 1.4 % / 12.8 % (2-D odometry on 3-D slopes; 0.7 % / 5.2 % with the LiDAR attitude).
    source: topic:/odom
  node_selection:               # ltr2_gtsam.node_selection.NodeSelectionConfig
    stage1_stride: 2            # test every 2nd LiDAR frame (5 Hz at 10 Hz)

repeat:                # Sec. III-D; ltr2_ros.repeat_config.RepeatConfig
  max_correction_deg: 5.0       # registrations turning farther than this from the motion prediction are rejected
  graph:                        # ltr2_gtsam.repeat_graph.RepeatGraphConfig
    registration_sigma_t_m: 0.20      # the small CMR's error at node offsets (measured, docs/measured.md)
    registration_sigma_rot_deg: 2.0
    motion_sigma_floor_t_m: 0.005     # per frame (0.085 m at 1.2 m/s and 14 Hz)
    motion_sigma_floor_rot_deg: 0.1
    wheel_sigma_floor_t_m: 0.005      # the wheel factor's floors (repeat.wheel_noise is its covariance); with
    wheel_sigma_floor_rot_deg: 0.1    # wheel_noise.mode=motion, 0.001 / 0.01 let the wheels hold the heading
  health:                       # ltr2_ros.health.HealthConfig
    min_score_ok: 0.35          # CMR scores of good registrations: 0.35-0.75 (kernel inlier fraction)
    min_score_degraded: 0.25

finetune: {}           # Sec. III-E, Alg. 2; ltr2_cmr.finetune.config.FinetuneConfig
