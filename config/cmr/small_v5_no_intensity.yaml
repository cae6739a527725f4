# v5's "w/o Intensity" ablation: v4's ablation (models/cmr_small_v4_no_intensity.pt) with the
# same three extra refinement levels, only those trained, as small_v5.yaml does for v4.
# Only what differs from small_v5.yaml is written here.
name: small_v5_no_intensity
base: small_v5
model:
  use_intensity: false
train:
  init_from: models/cmr_small_v4_no_intensity.pt
