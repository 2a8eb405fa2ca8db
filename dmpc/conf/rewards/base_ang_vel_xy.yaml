# Penalize the base's roll and pitch rate, -(1/L) sum_t (w_x^2 + w_y^2) (rad^2/s^2): a steadier trunk.
term: base_ang_vel_xy_l2
weight: 1.0
params:
  field: base_ang_vel
  elements: [x, y]
