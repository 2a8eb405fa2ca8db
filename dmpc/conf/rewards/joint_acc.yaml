# Penalize joint acceleration, sum_t ||(qdot_t - qdot_{t-1}) / dt||^2.
term: joint_acc_l2
weight: 1.0  # calibrated: dmpc calibrate --param rewards.joint_acc.weight (docs/table1.md)
params:
  field: qdot
