# Joint velocity and acceleration regularization, with a joint-speed limit by projection.
defaults:
  - walk
  - /rewards@rewards.joint_vel: joint_vel
  - /rewards@rewards.joint_acc: joint_acc
  - /constraints@constraints.qdot_limit: qdot_limit
  - _self_

name: joint_regularization
description: walk with slower, smoother joints
