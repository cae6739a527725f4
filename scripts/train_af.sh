#!/usr/bin/env bash
# Pre-train the CMR network as the paper does (Sec. V-B): on the trajectories A-F only. The
# test worlds of the closed-loop and fine-tuning experiments (slopes = G, change-1, change-2 =
# Finetune1/2, smoke) are never trained on. Training bags: seed 1, 80 m of each of A-F (teach +
# repeat); validation: seed 2 of campus-long and smoke; the benchmarks use seeds >= 100.
# Output: $OUT/cmr_small_v4_af.pt (docs/finetune.md, "Pre-training without the test worlds").
#
# The default network (v4) is the earlier chain (scripts/train_shipped.sh), trained on campus-long,
# pedestrians, parked-cars, corridor, slopes and change-1 (seed 1; docs/measured.md and
# docs/cmr.md tell its steps); it stays the default because the A-F network is
# measurably worse open loop (docs/finetune.md).
#
# The chain, each step from the one before (train.init_from), one core:
#   small          16 epochs of a 30-epoch schedule               (~40 min)
#   small_fullres   6 epochs, refinements on full-res pixels      (~25 min)
#   small_v4        3 epochs, a fifth of the priors tracking-sized (~12 min)
# and the last epoch of small_v4 is exported (slim) to $OUT/cmr_small_v4_af.pt.
#
#   scripts/train_af.sh [EPOCHS [STOP_AFTER]]        (default 30 16)
#   LTR2_TRAIN_OUT=runs/train_af   where the runs go (default)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
ENV=scripts/env.sh
EPOCHS="${1:-30}"
STOP_AFTER="${2:-16}"
OUT="${LTR2_TRAIN_OUT:-runs/train_af}"
# the paper's A-F (scenario names: ltr2_sim.scenarios.SCENARIOS)
SEQUENCES=(campus-long parked-cars pedestrians riverbank narrow corridor)
mkdir -p runs/train_bags runs/val_bags "$OUT"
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
DATA=()
for sc in "${SEQUENCES[@]}"; do DATA+=("runs/train_bags/${sc}_s1_teach.bag" "runs/train_bags/${sc}_s1_repeat.bag"); done
step() { # step CONFIG INIT_FROM EXTRA_ARGS...
    local cfg=$1 init=$2
    shift 2
    local init_args=()
    [ -n "$init" ] && init_args=(--set "train.init_from=$init")
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $ENV ltr2 train --config "config/cmr/$cfg.yaml" --data "${DATA[@]}" \
        --val runs/val_bags --out "$OUT/$cfg" --cache "$OUT/cache" --set train.num_workers=0 \
        "${init_args[@]}" "$@" --quiet > "$OUT/$cfg.log" 2>&1
}
slim() { # slim SRC DST
    $ENV python3 -c "from ltr2_cmr.cmr.export import slim_checkpoint as s; print(s('$1', '$2'))"
}
step small "" --epochs "$EPOCHS" --set train.stop_after_epoch="$STOP_AFTER"
slim "$OUT/small/best.pt" "$OUT/small.pt"
step small_fullres "$OUT/small.pt"
slim "$OUT/small_fullres/last.pt" "$OUT/small_fullres.pt"
step small_v4 "$OUT/small_fullres.pt"
slim "$OUT/small_v4/last.pt" "$OUT/cmr_small_v4_af.pt"
