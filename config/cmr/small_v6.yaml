# v6 (trial, not shipped): v4 fine-tuned on pairs whose LiDAR frame is from 2 m behind to 5 m
# ahead of the radar frame (train.data.pair_ahead_m) instead of 0-5 m ahead. From the exact prior
# v4's forward error has a bias that grows as the offset leaves the range it was trained on
# (-0.02 m at 1-4 m ahead, -0.04 m at 0-1 m, -0.09 / -0.15 m at 1-2 / 2-3 m behind on the
# validation pairs). v6 shifts that bias by about +0.03 m everywhere: held-out open loop 3 %
# better than v4 at the nominal prior, worse at 15 deg; closed loop better on smoke, worse on
# campus-long and pedestrians (docs/cmr_trials.md). Only what differs from
# small_v4.yaml is here.
name: small_v6
base: small_v4
train:
  epochs: 4
  lr: 1.0e-4
  lr_min: 1.0e-5
  init_from: models/cmr_small_v4.pt
  data:
    pair_ahead_m: [-2.0, 5.0]
