#!/usr/bin/env bash
# Reproduce the shipped CMR checkpoints: record the training and validation bags from the
# simulator (seeds 1 and 2; the benchmarks use seed 100), train v2 (runs/train/cmr_small.pt) and
# its no-intensity ablation (runs/train/cmr_small_no_intensity.pt) side by side (one core each on
# a 2-core machine, ~35 min) and export the best epoch of each as a slim checkpoint; both ran
# the first 16 epochs of a 30-epoch schedule (validation RTE flat from epoch 11 on). Then the
# two fine-tunes that lead to the default, each from the one before (train.init_from):
# runs/train/cmr_small_fullres.pt (6 epochs, ~30 min) and models/cmr_small_v4.pt (3 epochs,
# ~10 min), and beside them the same chain without intensity (models/cmr_small_v4_no_intensity.pt).
# Only the last step of each chain ships in models/; the steps before it stay under runs/train/.
#   scripts/train_shipped.sh [EPOCHS [STOP_AFTER]]        (default 30 16)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
ENV=scripts/env.sh
EPOCHS="${1:-30}"
STOP_AFTER="${2:-16}"
SEQUENCES=(campus-long pedestrians parked-cars corridor slopes change-1)
mkdir -p runs/train_bags runs/val_bags
for sc in "${SEQUENCES[@]}"; do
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
# the training sequences by name: runs/train_bags may hold more (other experiments)
DATA=()
for sc in "${SEQUENCES[@]}"; do DATA+=("runs/train_bags/${sc}_s1_teach.bag" "runs/train_bags/${sc}_s1_repeat.bag"); done
pids=()
for cfg in small small_no_intensity; do
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $ENV ltr2 train --config "config/cmr/$cfg.yaml" --data "${DATA[@]}" \
        --val runs/val_bags --out "runs/train/$cfg" --cache runs/train/cache --epochs "$EPOCHS" \
        --set train.stop_after_epoch="$STOP_AFTER" --set train.num_workers=0 --quiet > "runs/train/$cfg.log" 2>&1 &
    pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for cfg in small small_no_intensity; do
    $ENV python3 -c "from ltr2_cmr.cmr.export import slim_checkpoint as s; print(s('runs/train/$cfg/best.pt', 'runs/train/cmr_$cfg.pt'))"
done
# the fine-tunes, each chain from the one before (train.init_from), the network and its
# no-intensity ablation side by side (one core each). small_fullres (its best was epoch 1 of
# 6) and v4 are exported from their last epoch; small_fullres_no_intensity is not shipped:
# small_v4_no_intensity starts from runs/train/small_fullres_no_intensity/last.pt.
finetune() {
    local cfg=$1
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $ENV ltr2 train --config "config/cmr/$cfg.yaml" --data "${DATA[@]}" \
        --val runs/val_bags --out "runs/train/$cfg" --cache runs/train/cache --set train.num_workers=0 \
        --quiet > "runs/train/$cfg.log" 2>&1
}
export_last() { # export_last CONFIG DIR: the last epoch of CONFIG, slim, as DIR/cmr_CONFIG.pt
    $ENV python3 -c "from ltr2_cmr.cmr.export import slim_checkpoint as s; print(s('runs/train/$1/last.pt', '$2/cmr_$1.pt'))"
}
(finetune small_fullres && export_last small_fullres runs/train && finetune small_v4 && export_last small_v4 models) &
chain=$!
finetune small_fullres_no_intensity && finetune small_v4_no_intensity && export_last small_v4_no_intensity models
wait "$chain"
