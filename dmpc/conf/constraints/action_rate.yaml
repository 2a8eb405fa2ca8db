# Couples time steps: the action may change by at most 0.2 rad per control step (exact convex set).
type: rate_limit
params:
  field: action
  delta: 0.2
