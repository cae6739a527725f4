#!/usr/bin/env bash
# Reproduce the shipped CMR checkpoints (models/cmr_small.pt, models/cmr_small_no_intensity.pt):
# record the training and validation bags from the simulator (seeds 1 and 2; the benchmarks
# use seed 100), train both sizes side by side (one core each on a 2-core machine, ~35 min),
# and export the best epoch of each as a slim checkpoint.
#   scripts/train_shipped.sh [EPOCHS]        (default 30)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
ENV=scripts/env.sh
EPOCHS="${1:-30}"
mkdir -p runs/train_bags runs/val_bags
for sc in campus-long pedestrians parked-cars corridor slopes change-1; do
    for ph in teach repeat; do
        bag=runs/train_bags/${sc}_s1_${ph}.bag
        [ -f "$bag.meta.json" ] || $ENV ltr2 sim record --scenario "$sc" --seed 1 --length 80 --phase "$ph" --quiet --out "$bag"
    done
done
for sc in campus-long smoke; do
    for ph in teach repeat; do
        bag=runs/val_bags/val_${sc}_s2_${ph}.bag
        [ -f "$bag.meta.json" ] || $ENV ltr2 sim record --scenario "$sc" --seed 2 --length 80 --phase "$ph" --quiet --out "$bag"
    done
done
pids=()
for cfg in small small_no_intensity; do
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $ENV ltr2 train --config "config/cmr/$cfg.yaml" --data runs/train_bags \
        --val runs/val_bags --out "runs/train/$cfg" --cache runs/train/cache --epochs "$EPOCHS" \
        --set train.num_workers=0 --quiet > "runs/train/$cfg.log" 2>&1 &
    pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for cfg in small small_no_intensity; do
    $ENV python3 -c "from ltr2_cmr.cmr.export import slim_checkpoint as s; print(s('runs/train/$cfg/best.pt', 'models/cmr_$cfg.pt'))"
done
