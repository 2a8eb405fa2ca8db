# Pull the rear calves toward a straighter angle (-1.8 rad) than they take while walking
# (about -2.2 rad with the shipped prior at 0.5 m/s).
term: joint_posture_l2
weight: 1.0
params:
  field: q
  elements: [RR_calf, RL_calf]
  target: -1.8
