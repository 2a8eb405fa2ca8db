# The Go2's mechanical joint ranges (rad), per joint in order FR, FL, RR, RL x (hip, thigh, calf).
type: box
params:
  field: q
  low: [-1.0472, -1.5708, -2.7227, -1.0472, -1.5708, -2.7227, -1.0472, -0.5236, -2.7227, -1.0472, -0.5236, -2.7227]
  high: [1.0472, 3.4907, -0.83776, 1.0472, 3.4907, -0.83776, 1.0472, 4.5379, -0.83776, 1.0472, 4.5379, -0.83776]
