# Penalize joint speed, sum_t ||qdot_t||^2.
term: joint_vel_l2
weight: 0.001
params:
  field: qdot
