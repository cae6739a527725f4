# v7 (trial): v4 fine-tuned through the point-to-plane steps the `cmr` method runs on its pose
# (train.plane_steps, registration.cmr_plane's settings as shipped in config/ltr2.yaml): the
# steps' pose is one more loss level, the finest, so the network learns a pose and point
# weights the steps finish well from, rather than a pose good on its own. 4 epochs
# (lr 1e-4 -> 1e-5, 1200 pairs an epoch; 86-480 s an epoch, sharing the machine): training
# validation RTE with the steps 0.265 -> 0.211 m; on the validation route's open loop
# (campus-long seed 2, 80 m, stride 2, 502 pairs, yaw search off) 0.138 m against v4's
# 0.137 m at the nominal prior, 0.322 against 0.350 m at 15 deg. Not better where it counts,
# so not shipped (docs/cmr_trials.md). Only what differs from small_v4.yaml is here.
name: small_v7
base: small_v4
train:
  epochs: 4
  lr: 1.0e-4
  lr_min: 1.0e-5
  init_from: models/cmr_small_v4.pt
  loss:
    level_weights: [1.6, 1.6, 0.8, 0.4, 0.2]   # finest first: the steps' pose, then v4's own four
  plane_steps:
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
