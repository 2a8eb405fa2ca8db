# Balancing with calm joints: stay level under a lateral push, rocking less.
defaults:
  - balance
  - /rewards@rewards.joint_vel: joint_vel
  - _self_

name: balance_calm
description: walk, stay level through a lateral push, keep the joints calm
rewards:
  # Calm joints are what lowers the trunk's steady rocking. Table I's cells (64 envs x 20 s, C1,
  # guided vs not): the balance term alone -0.8 % with go2_walk, -12.3 % with go2_walk_2880; with
  # this term beside it -13.7 % and -22.0 %, tracking kept (docs/table1.md). The price is impact
  # recovery: under the pendulum test tasks/balance.yaml is the better task (docs/go2.md).
  joint_vel:
    weight: 0.2
