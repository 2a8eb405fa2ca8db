# No planning: the prior's own sample (one candidate, no reward guidance, no projection).
defaults:
  - ddpm
  - _self_
n_candidates: 1
guidance: false
projection: false
