# Paper defaults: H=11, D=3, K=10 DDPM steps, m=7 cached steps with a refresh (config E).
horizon: 11
n_candidates: 16
scheduler: ddpm
steps: 10
guidance: true
guidance_scale: 1.0
projection: true
replan_margin: 3
cache_skip: 7
cache_refresh: true
refresh_every: 0
device: auto
cpu_threads: 1
