# Keep the body level (gravity along -z in the body frame) and its tilt smooth in time.
term: balance
weight: 1.0
params:
  field: gravity
  lambda_tv: 0.5
