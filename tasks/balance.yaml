# Balancing: stay level under a lateral push.
defaults:
  - walk
  - /rewards@rewards.balance: balance
  - _self_

name: balance
description: walk and stay level through a lateral push
