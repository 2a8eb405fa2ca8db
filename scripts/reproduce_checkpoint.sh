#!/usr/bin/env bash
# Reproduce a shipped Go2 walking checkpoint: collect demonstrations, train the prior, copy the
# result into the package.
#   bash scripts/reproduce_checkpoint.sh         # dmpc/assets/go2_walk: transformer width 128, 12,000 steps
#                                                #   (~3 min collection, ~33 min training on 2 CPU cores)
#   bash scripts/reproduce_checkpoint.sh small   # dmpc/assets/go2_walk_small: width 64, 8,000 steps
#                                                #   (the real-time prior; ~16 min training on 2 shared cores)
# Pass STEPS=... to train longer. A killed run continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
VARIANT=${1:-default}
case "$VARIANT" in
  default) NAME=go2_walk; WIDTH=128; STEPS=${STEPS:-12000}; VAL_EVERY=3000 ;;
  small) NAME=go2_walk_small; WIDTH=64; STEPS=${STEPS:-8000}; VAL_EVERY=4000 ;;
  *) echo "usage: $0 [default|small]" >&2; exit 2 ;;
esac
RESUME=""
[ -f "runs/train/$NAME/train_state.safetensors" ] && RESUME="--resume"   # continue a killed run
dmpc collect --out data/go2.h5 --episodes 240 --seconds 20 --workers 2 --seed 0 --resume
dmpc train --dataset data/go2.h5 --out "runs/train/$NAME" --steps "$STEPS" --batch-size 128 \
  --model transformer --model-kwargs "{\"width\": $WIDTH, \"depth\": 3}" --warmup-steps 500 \
  --save-every 1000 --val-every "$VAL_EVERY" --val-max-windows 1024 --log-every 200 $RESUME
mkdir -p "dmpc/assets/$NAME"
cp "runs/train/$NAME/checkpoint.json" "runs/train/$NAME/checkpoint.safetensors" "dmpc/assets/$NAME/"
