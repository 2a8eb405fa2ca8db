# Penalize joint acceleration, sum_t ||(qdot_t - qdot_{t-1}) / dt||^2.
term: joint_acc_l2
weight: 1.0e-6
params:
  field: qdot
