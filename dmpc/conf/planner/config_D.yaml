# Deployment config D: replan margin 3, 7 of 10 steps cached, no refresh on command change.
defaults:
  - ddpm
  - _self_
replan_margin: 3
cache_skip: 7
cache_refresh: false
