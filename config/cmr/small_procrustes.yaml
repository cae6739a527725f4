# The small CMR network with the differentiable weighted-Procrustes pose head instead of
# the RegFormer-style regression head (issue 4: measure both heads, ship the better).
# Everything else equals small.yaml (base:).
name: small-procrustes
base: small
model:
  pose_head: procrustes   # weighted SVD Procrustes over the soft correspondences
