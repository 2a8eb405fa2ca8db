# Paper defaults H=11, D=3, K=10 DDPM steps, refresh on command change -- but m=3 cached steps, not
# the paper's 7: a warm start noised only to step 3 of 10 cannot regrow the 8 padded rows of the
# shifted plan and the robot stops walking (10 s walk at 0.5 m/s on a snapshot of the shipped
# prior: E_v 97% at m=7, 93% at m=5, 29% at m=3, 31% at m=0; with the shipped prior configs D and
# E fall on the forward/turn/backward test). planner=config_E keeps the paper's m=7.
horizon: 11
n_candidates: 16
scheduler: ddpm
steps: 10
guidance: true
guidance_scale: 1.0
projection: true
replan_margin: 3
cache_skip: 3
cache_refresh: true
refresh_every: 0
device: auto
cpu_threads: 1
