# Tightened rear-calf range on the straight side: the planned rear calves must stay in [-1.95, -1.7] rad.
type: box
params:
  field: q
  elements: [RR_calf, RL_calf]
  low: -1.95
  high: -1.7
