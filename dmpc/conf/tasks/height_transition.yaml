# Base height variation: walk at 0.5 m/s at the nominal height (0.25 m), then from t = 4 s lower the
# trunk to 0.18 m -- a transition the demonstrations never show (they hold one height per episode).
# The base height is not part of the planner's state, so a learned reward model f(tau_k, k) estimates
# it from the (noisy) joint state-action trajectory; R = -(f - target)^2. The two targets are two
# terms whose weights `run.weight_schedule` switches at 4 s (the plan after a switch is cold).
# `checkpoint: base_height` is the shipped model in dmpc/assets/reward_models/base_height (a path
# relative to the working directory is tried first). Retrain it for another prior with
#   dmpc train-reward --dataset data/go2.h5 --label base_height --prior <planner checkpoint> --out <folder>
# Plot the trace: python benchmarks/plot_height_trace.py <results folder> --target 0.18 --switch 4
defaults:
  - walk
  - _self_

name: height_transition
description: walk at 0.5 m/s at 0.25 m, then lower the base to 0.18 m (neural base-height reward)
# The default guidance (planner.guidance_mode=x0) moves each step's x0 prediction up the normalized height
# gradient, so the model turns the lower trunk into actions: settles at 0.181 m (paper mode, even with
# guidance_scale 10: 0.204 m). Measured in docs/runtime.md ("Guidance").
rewards:
  height_nominal:
    term: neural_reward
    weight: 200.0
    params:
      checkpoint: base_height
      target: 0.25
  height:
    term: neural_reward
    weight: 0.0
    params:
      checkpoint: base_height
      target: 0.18
run:
  seconds: 16.0
  weight_schedule:
    height_nominal: [[4.0, 0.0]]
    height: [[4.0, 200.0]]
