# Penalize joint speed, sum_t ||qdot_t||^2.
term: joint_vel_l2
weight: 0.1   # dmpc calibrate --keep-tracking 0.97 on joint_regularization (joint_acc off): 1.0 lost 6 % planar tracking
params:
  field: qdot
