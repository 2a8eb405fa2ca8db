"""dmpc: Diffusion-MPC, a trajectory-diffusion prior as the planner of a model-predictive controller."""

from dmpc.errors import DmpcError
from dmpc.layout import Field, Layout, Trajectory
from dmpc.registry import BuildContext, register_constraint, register_reward

__version__ = "0.1.0"
__all__ = [
    "BuildContext",
    "DmpcError",
    "Field",
    "Layout",
    "Trajectory",
    "register_constraint",
    "register_reward",
]
