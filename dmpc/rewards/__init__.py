"""Built-in analytic reward terms and the weighted composite that forms the task reward.

Importing this package registers every built-in term with :mod:`dmpc.registry`.
"""

from dmpc.rewards import balance, body_rate, energy, field_target, posture, regularization, tracking
from dmpc.rewards.balance import Balance, GravityAlign, GravityTvL1
from dmpc.rewards.body_rate import base_ang_vel_xy_l2
from dmpc.rewards.composite import (
    CompositeReward,
    NonFiniteRewardError,
    RewardResult,
    RewardShapeError,
    RewardTermError,
)
from dmpc.rewards.energy import MechPowerL1
from dmpc.rewards.field_target import FieldTargetExp, FieldTargetL1, FieldTargetL2
from dmpc.rewards.neural import NeuralReward  # noqa: F401  (registers the neural_reward term)
from dmpc.rewards.posture import JointPostureL2, JointRangeL2
from dmpc.rewards.regularization import JointAccL2, JointVelL2
from dmpc.rewards.tracking import VelocityTrackingExp

__all__ = [
    "Balance",
    "CompositeReward",
    "FieldTargetExp",
    "FieldTargetL1",
    "FieldTargetL2",
    "GravityAlign",
    "GravityTvL1",
    "JointAccL2",
    "JointPostureL2",
    "JointRangeL2",
    "JointVelL2",
    "MechPowerL1",
    "NonFiniteRewardError",
    "RewardResult",
    "RewardShapeError",
    "RewardTermError",
    "VelocityTrackingExp",
    "balance",
    "base_ang_vel_xy_l2",
    "body_rate",
    "energy",
    "field_target",
    "posture",
    "regularization",
    "tracking",
]
