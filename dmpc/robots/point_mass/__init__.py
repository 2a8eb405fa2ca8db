"""A 2-D point mass: the toy robot that exercises the engine end to end without MuJoCo, and its entry.

The dynamics and a scripted data generator are in :mod:`dmpc.robots.point_mass.dynamics`, the
gymnasium env in :mod:`dmpc.robots.point_mass.env` (``dmpc/PointMass-v0``). :data:`ROBOT` registers
it as ``robot: point_mass``: its layout, env, a PD demonstrator recipe for ``dmpc collect`` and a
goal-distance measure for ``dmpc run``.
"""

from dmpc.robots import RobotEntry, register_robot
from dmpc.robots.point_mass.dynamics import DT, PointMass, generate_dataset, make_windows, point_mass_layout

ROBOT = RobotEntry(
    name="point_mass",
    description="2-D point mass with linear drag (the engine's toy system)",
    env="dmpc.robots.point_mass.env:PointMassEnv",
    config="dmpc.robots.point_mass.env:PointMassConfig",
    layout="dmpc.robots.point_mass.dynamics:point_mass_layout",
    recipe="dmpc.robots.point_mass.recipe:PointMassRecipe",
    metrics="dmpc.robots.point_mass.recipe:GoalMetrics",
    field_docs="dmpc.robots.point_mass.fields:FIELD_DOCS",
    gym_id="dmpc/PointMass-v0",
)
register_robot(ROBOT)

__all__ = ["DT", "ROBOT", "PointMass", "generate_dataset", "make_windows", "point_mass_layout"]
