# v5 (trial): v4 with three extra refinement levels after its finest one
# (model.extra_refinements, beyond the paper), each starting as a copy of v4's finest level
# (train.init_from fills them), fine-tuned on v4's data and priors. Applied untrained, the
# copies took v4's validation error from a 0.25 m / 5 deg prior 0.264 -> 0.241 -> 0.224 ->
# 0.209 m (README, "The CMR network"). Only what differs from small_v4.yaml is written here.
name: small_v5
base: small_v4
model:
  extra_refinements: 3
train:
  epochs: 5
  lr: 1.0e-4
  max_train_pairs: 1200
  init_from: models/cmr_small_v4.pt
  loss:
    level_weights: [1.6, 0.8, 0.8, 0.8, 0.8, 0.4, 0.2]   # finest first: the extras, v4's finest 0.8
