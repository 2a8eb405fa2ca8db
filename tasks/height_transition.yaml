# Base height variation: walk at 0.5 m/s while lowering the trunk from its nominal ~0.26 m to 0.18 m.
# The base height is not part of the planner's state, so a learned reward model f(tau_k, k) estimates
# it from the (noisy) joint state-action trajectory; R = -(f - 0.18)^2.
# `checkpoint: base_height` is the shipped model in dmpc/assets/reward_models/base_height (a path
# relative to the working directory is tried first). Retrain it for another prior with
#   dmpc train-reward --dataset data/go2.h5 --label base_height --prior <planner checkpoint> --out <folder>
defaults:
  - walk
  - _self_

name: height_transition
description: walk at 0.5 m/s with the base lowered to 0.18 m (neural base-height reward)
# The reward model's gradient is small next to the sampler's noise, so the task strengthens guidance;
# with weight 200 and guidance_scale 10 the base went from 0.29 m to 0.18 m in about 1 s in closed
# loop (but it then sank further, to ~0.13 m, with the not yet converged prior measured).
planner:
  guidance_scale: 10.0
rewards:
  height:
    term: neural_reward
    weight: 200.0
    params:
      checkpoint: base_height
      target: 0.18
