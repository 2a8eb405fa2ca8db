# Foot lifting on rough ground: walk at 0.5 m/s over the rough patch while raising the swing feet.
# A learned reward model estimates the mean swing-foot clearance (m above the stance feet) of the
# trajectory; R = f, so higher clearance is rewarded. `checkpoint: foot_clearance` is the shipped model
# in dmpc/assets/reward_models/foot_clearance, trained on rough-terrain demonstrations with
#   dmpc collect --out data/go2_rough.h5 --episodes 100 --seconds 10 --env terrain=rough
#   dmpc train-reward --dataset data/go2_rough.h5 --label foot_clearance --prior <planner checkpoint> --out <folder>
defaults:
  - walk
  - _self_

name: foot_lift_rough
description: walk at 0.5 m/s on rough terrain lifting the feet higher (neural foot-clearance reward)
env:
  terrain: rough
# Stronger guidance than the default (see tasks/height_transition.yaml): with weight 50 and
# guidance_scale 10 the planned clearance rose from ~0.041 m to ~0.048 m (measured on 8 states).
planner:
  guidance_scale: 10.0
rewards:
  foot_lift:
    term: neural_reward
    weight: 50.0
    params:
      checkpoint: foot_clearance
