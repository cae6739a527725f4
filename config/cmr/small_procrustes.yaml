# The small CMR network with the differentiable weighted-Procrustes pose head instead of
# the RegFormer-style regression head (both heads were measured and the better shipped).
# Everything else equals small.yaml (base:).
name: small-procrustes
base: small
model:
  pose_head: procrustes   # weighted SVD Procrustes over the soft correspondences
