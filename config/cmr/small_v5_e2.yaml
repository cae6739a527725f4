# v5 with two extra refinement levels instead of three (each costs ~2.8 ms a radar frame on
# one core): the trade-off against small_v5.yaml. Only what differs from it is written here.
name: small_v5_e2
base: small_v5
model:
  extra_refinements: 2
train:
  loss:
    level_weights: [1.6, 0.8, 0.8, 0.8, 0.4, 0.2]   # finest first
