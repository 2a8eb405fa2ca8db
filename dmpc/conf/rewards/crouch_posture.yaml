# Lower the base through the joints that set its height (thighs and calves bent further):
# a stand-in for base height until the neural height reward is trained.
term: joint_posture_l2
weight: 1.0
params:
  field: q
  elements: [FR_thigh, FR_calf, FL_thigh, FL_calf, RR_thigh, RR_calf, RL_thigh, RL_calf]
  target: [1.1, -2.1, 1.1, -2.1, 1.3, -2.1, 1.3, -2.1]
