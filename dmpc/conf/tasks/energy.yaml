# Energy saving: walk while spending less mechanical energy.
defaults:
  - walk
  - /rewards@rewards.energy: energy
  - _self_

name: energy
description: walk at 0.5 m/s with less mechanical energy
rewards:
  energy:
    weight: 0.02
