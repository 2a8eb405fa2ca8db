#!/usr/bin/env bash
# Reproduce a shipped Go2 walking checkpoint: collect demonstrations, train the prior, copy the
# result into the package.
#   bash scripts/reproduce_checkpoint.sh         # dmpc/assets/go2_walk: transformer width 128, 12,000 steps
#                                                #   (~3 min collection, ~33 min training on 2 CPU cores)
#   bash scripts/reproduce_checkpoint.sh small   # dmpc/assets/go2_walk_small: width 64, 8,000 steps
#                                                #   (the real-time prior; ~16 min training on 2 shared cores)
#   bash scripts/reproduce_checkpoint.sh finetuned   # dmpc/assets/go2_walk_finetuned: the shipped go2_walk
#                                                #   finetuned under domain randomization (~1 min collection,
#                                                #   ~15 min finetuning on one core; ITERATIONS=214 for the
#                                                #   ~1M-env-step run, ~70 min)
#   bash scripts/reproduce_checkpoint.sh policy      # dmpc/assets/go2_walk_policy: the Diffusion Policy baseline
#                                                #   (Table I's first column) on the same demonstrations
#   bash scripts/reproduce_checkpoint.sh dr      # dmpc/assets/go2_walk_dr: the prior pretrained on randomized
#                                                #   data (1,000 episodes of 20 s, half under the paper's DR,
#                                                #   ~5 min collection, ~12 min training on 2 CPU cores)
#   bash scripts/reproduce_checkpoint.sh dr_obs  # dmpc/assets/go2_walk_dr_obs: the same episodes as dr, each row
#                                                #   recording the latency-delayed state the planner sees
#                                                #   (--states observed); the same training recipe
#   bash scripts/reproduce_checkpoint.sh 2880    # dmpc/assets/go2_walk_2880: default's recipe on 12x the
#                                                #   demonstrations (2,880 episodes, the first 240 are default's),
#                                                #   36,000 steps (~28 min collection, ~33 min training on 2 cores)
# The shipped go2_walk, go2_walk_small and go2_walk_policy come out bit-identical at commit 9741904
# (before the privileged demonstrator and the paper's friction semantics); later commits collect the
# new demonstrator's data, on which `default` trains a prior that walks with other numbers (walk E_v
# 22.4 %, 107.6 J/m on the data of 01e222f). `finetuned` collects its randomized replay data with the demonstrator's
# privileged inputs hidden (--privileged 0: with them the finetuning collapses in its second
# iteration, docs/neural-rewards-and-finetuning.md, Limits) and finetunes with the slower, anchored
# update that keeps improving at 1M env steps (lr 3e-5, an EMA of the weights, a 100,000-window replay
# buffer); with ITERATIONS=214 these are the settings the shipped go2_walk_finetuned was made with
# (docs/neural-rewards-and-finetuning.md, "Finetuning at scale").
# `dr` collects with the demonstrator's privileged inputs hidden (--privileged 0): a prior trained on
# what the privileged teacher did under randomization (actions that depend on the episode's hidden
# mass, CoM and friction) does not walk (docs/neural-rewards-and-finetuning.md, "Pretraining under
# domain randomization").
# Pass STEPS=... to train longer. A killed run continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
VARIANT=${1:-default}
case "$VARIANT" in
  default) NAME=go2_walk; WIDTH=128; STEPS=${STEPS:-12000}; VAL_EVERY=3000 ;;
  small) NAME=go2_walk_small; WIDTH=64; STEPS=${STEPS:-8000}; VAL_EVERY=4000 ;;
  finetuned) NAME=go2_walk_finetuned ;;
  policy) NAME=go2_walk_policy; STEPS=${STEPS:-8000} ;;
  dr) NAME=go2_walk_dr; WIDTH=128; STEPS=${STEPS:-12000}; VAL_EVERY=3000 ;;
  dr_obs) NAME=go2_walk_dr_obs; WIDTH=128; STEPS=${STEPS:-12000}; VAL_EVERY=3000 ;;
  2880) NAME=go2_walk_2880; WIDTH=128; STEPS=${STEPS:-36000}; VAL_EVERY=9000 ;;
  *) echo "usage: $0 [default|small|finetuned|policy|dr|dr_obs|2880]" >&2; exit 2 ;;
esac
if [ "$VARIANT" = finetuned ]; then
  # randomized demonstrations for the replay mix, then reward-weighted finetuning of go2_walk
  dmpc collect --out data/go2_dr_nominal_demo.h5 --episodes 160 --seconds 10 --workers 2 --seed 7 --vx 0.3,1.0 \
    --vy 0,0 --yaw 0,0 --randomize 1.0 --privileged 0 --schedule-fraction 0 --stand-fraction 0 --push-fraction 0 \
    --resume
  RESUME=""
  [ -f "runs/finetune/$NAME/finetune_state.safetensors" ] && RESUME="--resume"
  dmpc finetune --checkpoint dmpc/assets/go2_walk --task tasks/walk.yaml --out "runs/finetune/$NAME" \
    --iterations "${ITERATIONS:-40}" --envs 32 --rollout-seconds 5 --dataset data/go2_dr_nominal_demo.h5 \
    --mix-ratio 0.5 --max-normalized 20 --steps-per-iteration 100 --temperature 1.0 --top-k 32 \
    --lr 3e-5 --ema-decay 0.999 --buffer-size 100000 --fall-penalty 2.0 --fall-window 100 --no-progress $RESUME \
    env.command.mode=random '+env.command.vx=[0.3,1.1]' '+env.command.vy=[0.0,0.0]' '+env.command.yaw=[0.0,0.0]'
  mkdir -p "dmpc/assets/$NAME"
  cp "runs/finetune/$NAME/checkpoint.json" "runs/finetune/$NAME/checkpoint.safetensors" "dmpc/assets/$NAME/"
  exit 0
fi
if [ "$VARIANT" = policy ]; then
  dmpc collect --out data/go2.h5 --episodes 240 --seconds 20 --workers 2 --seed 0 --resume
  dmpc train-policy --dataset data/go2.h5 --out "runs/train/$NAME" --steps "$STEPS" --no-progress --overwrite
  mkdir -p "dmpc/assets/$NAME"
  cp "runs/train/$NAME/checkpoint.json" "runs/train/$NAME/checkpoint.safetensors" "dmpc/assets/$NAME/"
  exit 0
fi
RESUME=""
[ -f "runs/train/$NAME/train_state.safetensors" ] && RESUME="--resume"   # continue a killed run
DATA=data/go2.h5
if [ "$VARIANT" = dr ]; then
  DATA=data/go2_dr_pre.h5
  dmpc collect --out "$DATA" --episodes 1000 --seconds 20 --workers 2 --seed 11 --randomize 0.5 --privileged 0 --resume
elif [ "$VARIANT" = dr_obs ]; then
  DATA=data/go2_dr_obs.h5
  dmpc collect --out "$DATA" --episodes 1000 --seconds 20 --workers 2 --seed 11 --randomize 0.5 --privileged 0 \
    --states observed --resume
elif [ "$VARIANT" = 2880 ]; then
  DATA=data/go2_2880.h5   # episode i depends on (seed, i) alone: the first 240 are data/go2.h5's
  dmpc collect --out "$DATA" --episodes 2880 --seconds 20 --workers 2 --seed 0 --resume
else
  dmpc collect --out "$DATA" --episodes 240 --seconds 20 --workers 2 --seed 0 --resume
fi
dmpc train --dataset "$DATA" --out "runs/train/$NAME" --steps "$STEPS" --batch-size 128 \
  --model transformer --model-kwargs "{\"width\": $WIDTH, \"depth\": 3}" --warmup-steps 500 \
  --save-every 1000 --val-every "$VAL_EVERY" --val-max-windows 1024 --log-every 200 $RESUME
mkdir -p "dmpc/assets/$NAME"
cp "runs/train/$NAME/checkpoint.json" "runs/train/$NAME/checkpoint.safetensors" "dmpc/assets/$NAME/"
