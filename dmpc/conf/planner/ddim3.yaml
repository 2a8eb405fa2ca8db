# DDIM with 3 inference steps and no caching (deployment config C).
defaults:
  - ddpm
  - _self_
scheduler: ddim
steps: 3
cache_skip: 0
cache_refresh: false
