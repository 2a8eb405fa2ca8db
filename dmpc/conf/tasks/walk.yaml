# Walk forward at 0.5 m/s: velocity tracking inside the Go2's joint limits.
defaults:
  - base
  - /rewards@rewards.tracking: velocity_tracking
  - /constraints@constraints.joint_limits: joint_limits
  - _self_

name: walk
description: walk at the commanded velocity (0.5 m/s forward)
env:
  command:
    mode: fixed
    value: [0.5, 0.0, 0.0]
