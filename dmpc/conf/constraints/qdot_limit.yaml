# Joint speed limit |qdot| <= 10 rad/s on every joint.
type: box
params:
  field: qdot
  low: -10.0
  high: 10.0
