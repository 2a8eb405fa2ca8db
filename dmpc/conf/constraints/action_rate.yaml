# Couples time steps: each action element may change by at most 1.5 units per control step (exact convex set).
# Go2 actions are PD-target offsets of 0.25 rad per unit (ACTION_SCALE), so 1.5 units is 0.375 rad per 20 ms:
# it clips the gait's largest swing spikes (0.3 % of joint-steps of the demonstrator's 0.5 m/s trot) and keeps
# tracking within 97 % of the unconstrained walk (32 envs x 10 s: linear 100 %, yaw 98 %); 0.2 (0.05 rad) cut a
# third of the trot's motion and the robot stood still (E_v 95 %).
type: rate_limit
params:
  field: action
  delta: 1.5
