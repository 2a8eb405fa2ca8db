# Tightened rear-calf range below nominal: the planned rear calves must stay in [-2.4, -1.8] rad.
type: box
params:
  field: q
  elements: [RR_calf, RL_calf]
  low: -2.4
  high: -1.8
