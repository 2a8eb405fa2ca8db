# Foot lifting on rough ground: walk at 0.5 m/s over the rough patch while raising the swing feet.
# A learned reward model estimates the mean swing-foot clearance (m above the stance feet) of the
# trajectory; R = f, so higher clearance is rewarded. `checkpoint: foot_clearance` is the shipped model
# in dmpc/assets/reward_models/foot_clearance, trained on rough-terrain demonstrations with
#   dmpc collect --out data/go2_rough.h5 --episodes 100 --seconds 10 --env terrain=rough
#   dmpc train-reward --dataset data/go2_rough.h5 --label foot_clearance --prior <planner checkpoint> --out <folder>
defaults:
  - walk
  - _self_

name: foot_lift_rough
description: walk at 0.5 m/s on rough terrain lifting the feet higher (neural foot-clearance reward)
env:
  terrain: rough
# The paper's guidance update at lambda 10: with the default x0 guidance this weight takes 91 % of every
# move and the robot lifts its feet 2-3x higher but stops tracking (E_v 91-120 %; lower weights in
# docs/neural-rewards-and-finetuning.md). Measured on the shipped prior, 8 envs x 10 s on the rough patch
# (`python benchmarks/bench_foot_clearance.py --episodes 8`): executed swing clearance 0.0420 m walking,
# 0.0491 m with weight 10 (100% without a fall, E_v 32.1% vs 29.1%); weight 15: 0.0495 m but 1 fall in 8;
# weight 25: 0.0534 m, 3 falls in 8.
planner:
  guidance_mode: paper
  guidance_scale: 10.0
rewards:
  foot_lift:
    term: neural_reward
    weight: 10.0
    params:
      checkpoint: foot_clearance
