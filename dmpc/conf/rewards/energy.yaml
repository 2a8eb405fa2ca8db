# Mechanical energy over the horizon, sum |torque * qdot| dt, torque from the Go2's PD model of the
# action: kp * (nominal + action_scale * action - q) - kd * qdot, clipped to the torque limits.
term: mech_power_l1
weight: 1.0
params:
  kp: 40.0
  kd: 1.0
  action_scale: 0.25
  # Go2 nominal pose, joint order FR, FL, RR, RL x (hip, thigh, calf)
  nominal: [-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5]
  torque_limit: [23.7, 23.7, 45.43, 23.7, 23.7, 45.43, 23.7, 23.7, 45.43, 23.7, 23.7, 45.43]
  smooth: 0.5
