# Track the commanded planar velocity and yaw rate (exp kernel); the walk objective.
term: velocity_tracking_exp
weight: 1.0
params:
  sigma: 0.25
  yaw_weight: 0.5
