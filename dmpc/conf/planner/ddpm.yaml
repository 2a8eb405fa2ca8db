# The paper's defaults: H=11, D=3, K=10 DDPM steps, m=7 cached steps, refresh on command change
# (deployment config E). A warm start fills the rows its shifted plan lacks from the prior
# (warm_tail: prior); with warm_tail: repeat the robot stops walking at m=7 (docs/runtime.md).
kind: diffusion_mpc
policy_checkpoint: null
horizon: 11
n_candidates: 16
scheduler: ddpm
steps: 10
guidance: true
guidance_mode: x0
guidance_scale: null
guidance_norm: term
guidance_schedule: constant
guidance_substeps: 2
guidance_last_step: false
projection: true
replan_margin: 3
cache_skip: 7
cache_refresh: true
warm_tail: prior
refresh_every: 0
device: auto
cpu_threads: 1
compile: auto
