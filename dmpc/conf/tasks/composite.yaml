# Composite: energy saving + rear-calf posture + balance, each weight sweepable.
defaults:
  - walk
  - /rewards@rewards.energy: energy
  - /rewards@rewards.rear_calf: rear_calf_posture_neg
  - /rewards@rewards.balance: balance
  - /constraints@constraints.action_rate: action_rate
  - _self_

name: composite
description: energy + posture + balance at once
rewards:
  energy:
    weight: 0.01
  rear_calf:
    weight: 0.5
