# Joint position N: rear calves toward -2.5 rad (reward) and inside [-2.6, -2.35] (projection).
defaults:
  - walk
  - /rewards@rewards.rear_calf: rear_calf_posture_neg
  - /constraints@constraints.rear_calf_box: rear_calf_box_neg
  - _self_

name: joint_position_neg
description: walk with the rear calves more bent than nominal
