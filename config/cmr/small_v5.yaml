# v5 (trial): v4 with three extra refinement levels after its finest one
# (model.extra_refinements, beyond the paper), each starting as a copy of v4's finest level
# (train.init_from fills them), and only those three trained (train.trainable), so v4's own
# levels stay as they were. Untrained, the copies already take v4's open-loop error on the
# validation route from 0.227 to 0.170 m (docs/cmr_trials.md; extend_checkpoint makes them);
# a fine-tune of every weight at lr 1e-4 lost that gain after its first epoch.
# Only what differs from small_v4.yaml is written here.
name: small_v5
base: small_v4
model:
  extra_refinements: 3
train:
  epochs: 3
  lr: 1.0e-4
  lr_min: 1.0e-5
  init_from: models/cmr_small_v4.pt
  trainable: ["levels.4.", "levels.5.", "levels.6."]
  loss:
    level_weights: [1.6, 0.8, 0.8, 0.8, 0.8, 0.4, 0.2]   # finest first: the extras, v4's finest 0.8
