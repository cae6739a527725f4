# v8 (a trial; not shipped, docs/cmr_trials.md "Twice the training drives"): v4 fine-tuned on
# twice the training drives, seeds 1 and 3 of the same six scenarios (the benchmarks hold
# out seed 100, validation is seed 2), to see whether the held-out error is limited by the
# 480 m of training data. The training loss of v4 sat below its validation loss through its
# fine-tune (docs/img/cmr_small_v4_curves.png).
# Result: the same as v4 within a percent (validation route 0.1195 against 0.1208 m): the data
# is not the limit.
# Only what differs from small_v4.yaml is written here.
name: small_v8
base: small_v4
train:
  epochs: 3
  init_from: models/cmr_small_v4.pt
  max_train_pairs: 2400       # the same ~150 steps an epoch per drive as v4, over twice the drives
