# Balancing: stay level under a lateral push.
defaults:
  - walk
  - /rewards@rewards.balance: balance
  - _self_

name: balance
description: walk and stay level through a lateral push
env:
  push:
    times_s: [4.0, 10.0, 16.0]
    speed: 0.6
    direction: [0.0, 1.0]
