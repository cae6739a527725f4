# v7 (trial): v5's recipe on v6. v6 (small_v6.yaml: v4 fine-tuned on pairs from 2 m behind to
# 5 m ahead) with three extra refinement levels after its finest one, each starting as a copy
# of v6's finest level (train.init_from fills them), and only those three trained on v6's
# pairs (train.trainable), so v6's own levels stay as they were (README, "The CMR network").
# Only what differs from small_v5.yaml is written here.
name: small_v7
base: small_v5
train:
  init_from: models/cmr_small_v6.pt
  data:
    pair_ahead_m: [-2.0, 5.0]
