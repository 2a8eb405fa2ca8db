# Joint position P: rear calves toward -1.8 rad (reward) and inside [-1.95, -1.7] (projection).
defaults:
  - walk
  - /rewards@rewards.rear_calf: rear_calf_posture_pos
  - /constraints@constraints.rear_calf_box: rear_calf_box_pos
  - _self_

name: joint_position_pos
description: walk with the rear calves straighter than nominal
