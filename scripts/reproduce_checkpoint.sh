#!/usr/bin/env bash
# Reproduce the shipped Go2 walking checkpoint (dmpc/assets/go2_walk): collect demonstrations,
# train the prior, copy the result into the package. About 3 min of collection and ~20-40 min of
# training on 2 CPU cores; pass STEPS=... to train longer.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-12000}
RESUME=""
[ -f runs/train/go2_walk/train_state.safetensors ] && RESUME="--resume"   # continue a killed run
dmpc collect --out data/go2.h5 --episodes 240 --seconds 20 --workers 2 --seed 0 --resume
dmpc train --dataset data/go2.h5 --out runs/train/go2_walk --steps "$STEPS" --batch-size 128 \
  --model transformer --model-kwargs '{"width": 128, "depth": 3}' --warmup-steps 500 \
  --save-every 1000 --val-every 3000 --val-max-windows 1024 --log-every 200 $RESUME
mkdir -p dmpc/assets/go2_walk
cp runs/train/go2_walk/checkpoint.json runs/train/go2_walk/checkpoint.safetensors dmpc/assets/go2_walk/
