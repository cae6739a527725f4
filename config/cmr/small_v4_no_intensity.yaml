# v4's "w/o Intensity" ablation (paper Table "Ablation"): v4's architecture and training
# chain without the intensity branches. It is trained the way v4 was, from the v2-size
# ablation (small_no_intensity.yaml): small_fullres_no_intensity.yaml's 6 epochs,
# then these 3 (scripts/train_shipped.sh). Only what differs from small_v4.yaml is written here.
name: small_v4_no_intensity
base: small_v4
model:
  use_intensity: false
train:
  init_from: runs/train/small_fullres_no_intensity/last.pt   # the 6-epoch step of this chain
