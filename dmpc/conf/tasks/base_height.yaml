# Base-height change through posture (the neural height reward replaces this once trained).
defaults:
  - walk
  - /rewards@rewards.crouch: crouch_posture
  - _self_

name: base_height
description: walk lower by bending thighs and calves
rewards:
  crouch:
    weight: 0.5
