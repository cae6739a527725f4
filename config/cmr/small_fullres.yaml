# The small network with its refinement levels on the full-resolution LiDAR pixels
# (model.full_resolution_levels, beyond the paper), fine-tuned from the v2 small
# checkpoint (train.init_from; every tensor has small.yaml's shapes) with half of the training
# priors tracking-sized (train.augment.tracking_fraction). See docs/cmr.md.
# Only what differs from small.yaml is written here (base:).
name: small_fullres
base: small
model:
  full_resolution_levels: [1, 2, 3]   # refinements against the LiDAR's own pixels
  full_resolution_search_window: [5, 15]
train:
  epochs: 6
  lr: 1.0e-4                  # Adam (0.9, 0.999); a fine-tune: 5e-4 wrecked the warm start
  init_from: runs/train/cmr_small.pt   # fine-tune the small network (v2; scripts/train_shipped.sh)
  max_train_pairs: 1200       # ~150 steps an epoch
  augment:
    tracking_fraction: 0.5    # half the priors the size of the closed loop's prediction
    tracking_sigma_t_m: 0.07
    tracking_sigma_yaw_deg: 1.0
