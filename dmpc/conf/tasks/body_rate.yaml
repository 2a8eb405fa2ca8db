# Roll/pitch rate: walk at 0.5 m/s with less rocking of the trunk (base angular velocity about x and y).
defaults:
  - walk
  - /rewards@rewards.body_rate: base_ang_vel_xy
  - _self_

name: body_rate
description: walk with a steadier trunk (less roll and pitch rate)
