# The Diffusion Policy baseline of the paper's Table I: action-only diffusion conditioned on the
# current observation (dmpc/apps/policy.py). Rewards are logged on what it executes, not planned;
# constraints are not applied. The same receding horizon as the planner (H = 11, D = 3), every plan
# from noise.
defaults:
  - ddpm
  - _self_
kind: diffusion_policy
policy_checkpoint: go2_walk_policy
n_candidates: 1
guidance: false
projection: false
cache_skip: 0
cache_refresh: false
