# Pull the rear calves toward a more bent angle (-2.5 rad) than they take while walking
# (about -2.2 rad with the shipped prior at 0.5 m/s; the standing nominal is -1.5).
term: joint_posture_l2
weight: 1.0
params:
  field: q
  elements: [RR_calf, RL_calf]
  target: -2.5
