# Energy saving: walk while spending less mechanical energy.
defaults:
  - walk
  - /rewards@rewards.energy: energy
  - _self_

name: energy
description: walk at 0.5 m/s with less mechanical energy
rewards:
  energy:
    weight: 1.0   # dmpc calibrate --keep-tracking 0.97 (16 envs x 5 s): the strongest of 0.02, 0.1, 0.3, 1.0
