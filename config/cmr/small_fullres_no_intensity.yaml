# The first fine-tune of v4's ablation chain (small_v4_no_intensity.yaml): small_fullres.yaml
# without the intensity branches, from the v2-size ablation. Not shipped: the next step
# starts from its last epoch.
name: small_fullres_no_intensity
base: small_fullres
model:
  use_intensity: false
train:
  init_from: runs/train/cmr_small_no_intensity.pt
