# The base of every task: the paper's planner defaults and the run settings.
# Tasks pull it with `- base` in their defaults list; it ships inside the dmpc package.
defaults:
  - planner: ddpm
  - _self_

name: task
description: ""
robot: go2
checkpoint: null
seed: 0
plugins: []
rewards: {}
constraints: {}
env: {}
run:
  clock: lockstep
  episodes: 1
  seconds: 20.0
  num_envs: 1
  output_dir: null
  video: false
  live: true
  weight_schedule: {}
