# v4, the shipped default network: small_fullres.yaml's network fine-tuned 3 more epochs
# from its 6-epoch checkpoint (train.init_from) with a fifth of the training priors
# tracking-sized instead of half. With half, the network followed a drifting prior's yaw on
# `slopes` seed 101's first ramp and was lost; with a fifth it finished that route (docs/cmr.md and
# docs/repeat.md). Only what differs from small_fullres.yaml is written here.
name: small_v4
base: small_fullres
train:
  epochs: 3
  num_workers: 0
  init_from: runs/train/cmr_small_fullres.pt   # 6 epochs from v2 with tracking_fraction 0.5
  augment:
    tracking_fraction: 0.2    # a fifth of the priors the size of the closed loop's prediction
