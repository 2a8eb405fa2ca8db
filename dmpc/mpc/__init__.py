"""The MPC runtime: a diffusion planner run as a receding-horizon controller (see :mod:`dmpc.mpc.runtime`)."""

from dmpc.mpc.plan_buffer import PlanBuffer, shift_trajectory
from dmpc.mpc.runtime import MODES, MPCController, Sampler

__all__ = ["MODES", "MPCController", "PlanBuffer", "Sampler", "shift_trajectory"]
