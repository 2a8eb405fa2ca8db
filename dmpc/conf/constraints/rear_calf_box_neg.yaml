# Tightened rear-calf range on the bent side: the planned rear calves must stay in [-2.6, -2.35] rad.
type: box
params:
  field: q
  elements: [RR_calf, RL_calf]
  low: -2.6
  high: -2.35
