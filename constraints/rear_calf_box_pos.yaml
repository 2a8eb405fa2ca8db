# Tightened rear-calf range above nominal: the planned rear calves must stay in [-1.3, -0.9] rad.
type: box
params:
  field: q
  elements: [RR_calf, RL_calf]
  low: -1.3
  high: -0.9
