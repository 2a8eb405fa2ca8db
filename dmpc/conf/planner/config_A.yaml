# Deployment config A: no replan margin, no early-step caching (every plan runs all K steps).
defaults:
  - ddpm
  - _self_
replan_margin: 0
cache_skip: 0
cache_refresh: false
