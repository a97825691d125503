#!/usr/bin/env bash
# One-shot GPU training for a lent device machine (one H100/H200, 16 cores, no network; its image has
# torch, numpy, opencv and tqdm, which is all that rendering and training need).
#
#   bash scripts/device_train.sh            # on the device machine, from the repo root; OUT=folder to keep
#
# 1. renders a large, attitude-diverse training set with every core (`sim_link.synth`, many short
#    sequences: the 2-core runs memorised long ones), 2. probes the training speed on the GPU for
#    PROBE_ITERS iterations, 3. sets max_iters so the lr schedule (warm-up, ×0.1 at 2/3 and 9/10)
#    fits TRAIN_MIN minutes and trains (time_limit_min guards the wall time), 4. leaves the checkpoint,
#    the log and the validation diagnostic in $OUT. Ship locally from the checkpoint:
#    python -m export.ship --checkpoint ckpt.pt --data data/cube512 --out models --training-json J
#
# Knobs (environment): SCENES, FRAMES, SIZE, TRAIN_MIN, BATCH, LR (AdamW base lr per batch of 8; the
# trainer scales it linearly with BATCH, so the default keeps the effective lr at ~1e-3·sqrt(BATCH/8)),
# CONFIG, SEED, EXTRA (more --set KEY=VALUE arguments). Minutes on an H100 are estimates until measured.
set -euo pipefail
OUT=${OUT:-runs/device}
SCENES=${SCENES:-4000}
FRAMES=${FRAMES:-10}
SIZE=${SIZE:-512}
TRAIN_MIN=${TRAIN_MIN:-5}
BATCH=${BATCH:-64}
LR=${LR:-$(python3 -c "import math; print(1e-3 / math.sqrt($BATCH / 8))")}
CONFIG=${CONFIG:-configs/flight.toml}
SEED=${SEED:-11}
PROBE_ITERS=${PROBE_ITERS:-60}
WORKERS=${WORKERS:-$(($(nproc) - 2))}
DATA=${DATA:-/tmp/fp_data}
WORK=${WORK:-/tmp/fp_run}
EXTRA=${EXTRA:-}
export PYTHONUNBUFFERED=1
mkdir -p "$OUT" "$WORK"
t0=$(date +%s)

python3 -m sim_link.synth --out "$DATA" --train-scenes "$SCENES" --val-scenes 40 --frames "$FRAMES" \
  --size "$SIZE" --seed "$SEED" --workers "$(nproc)" --no-progress
echo "synth: $(( $(date +%s) - t0 )) s"

common=(--config "$CONFIG" --set "data=\"$DATA\"" --set "cache_dir=\"$WORK/cache\"" --set "batch_size=$BATCH"
        --set "lr=$LR" --set "workers=$WORKERS" --set "threads=2" --set "eval_interval=100000000"
        --set "log_interval=10")
# shellcheck disable=SC2206
extra=($EXTRA)
python3 -m export.train "${common[@]}" "${extra[@]}" --out "$WORK/probe" --set "max_iters=$PROBE_ITERS" \
  --set "warmup_iters=10" --set "curriculum_iters=0"
ms=$(python3 - "$WORK/probe/log.jsonl" <<'EOF'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if '"loss"' in l][2:]  # skip start-up iterations
times = [r["time"] for r in rows]
print(1e3 * statistics.median(b - a for a, b in zip(times, times[1:])) / 10)  # log_interval = 10
EOF
)
iters=$(python3 -c "print(int($TRAIN_MIN * 60e3 / $ms))")
echo "probe: $ms ms an iteration at batch $BATCH -> max_iters $iters for $TRAIN_MIN min"

python3 -m export.train "${common[@]}" --out "$WORK/run" --set "max_iters=$iters" \
  --set "warmup_iters=$((iters / 40 + 1))" --set "curriculum_iters=$((iters / 10))" \
  --set "time_limit_min=$(python3 -c "print($TRAIN_MIN * 1.15)")" --set "eval_interval=$iters" \
  --set "checkpoint_interval=$((iters / 4 + 1))" "${extra[@]}"
cp "$WORK/run/ckpt.pt" "$WORK/run/log.jsonl" "$OUT/"
python3 -m export.diagnose "$WORK/run/ckpt.pt" --split validation --every 4 | tee "$OUT/diagnose.txt"
echo "total: $(( $(date +%s) - t0 )) s"
