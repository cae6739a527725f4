# The small CMR network without its intensity branch: the paper's "w/o Intensity" ablation.
# Everything else equals small.yaml (base:).
name: small-no-intensity
base: small
model:
  use_intensity: false        # the paper's "w/o Intensity" ablation
