# Pull the rear calves toward a straighter (less negative) angle than nominal (-1.5 rad).
term: joint_posture_l2
weight: 1.0
params:
  field: q
  elements: [RR_calf, RL_calf]
  target: -1.1
