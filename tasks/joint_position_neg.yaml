# Joint position N: rear calves toward -2.0 rad (reward) and inside [-2.4, -1.8] (projection).
defaults:
  - walk
  - /rewards@rewards.rear_calf: rear_calf_posture_neg
  - /constraints@constraints.rear_calf_box: rear_calf_box_neg
  - _self_

name: joint_position_neg
description: walk with the rear calves more bent than nominal
