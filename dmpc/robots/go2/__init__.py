"""Go2-class quadruped: MJCF model, constants, env, randomization, scripted demonstrator, and its entry.

Everything dmpc knows about the Go2 lives in this folder; :data:`ROBOT` below is its one registry
entry. Importing it registers the gymnasium id ``dmpc/Go2-v0`` (``import dmpc.robots.go2;
gymnasium.make("dmpc/Go2-v0", terrain="rough")``, or in one call
``gymnasium.make("dmpc.robots.go2.env:dmpc/Go2-v0")``), whether gymnasium was imported before or
after. ``Go2Env``, ``Go2VecEnv``, ``Go2Config``, ``Demonstrator`` and ``layout`` are importable from
here (loaded on first access, so listing robots imports no MuJoCo).
"""

from __future__ import annotations

import importlib
from typing import Any

from dmpc.assets import ASSETS
from dmpc.robots import RobotEntry, register_robot

GYM_ID = "dmpc/Go2-v0"

ROBOT = RobotEntry(
    name="go2",
    description="Go2-class quadruped (12 joints, PD position control at 50 Hz) in MuJoCo",
    # the simulator
    env="dmpc.robots.go2.env:Go2Env",
    vec_env="dmpc.robots.go2.env:Go2VecEnv",
    config="dmpc.robots.go2.config:Go2Config",
    gym_id=GYM_ID,
    # the per-step vector, what its fields mean, and the 45-D proprioception a policy reads
    layout="dmpc.robots.go2.constants:layout",
    field_docs="dmpc.robots.go2.fields:FIELD_DOCS",
    policy_obs=("base_ang_vel", "gravity", "command", "q", "qdot", "prev_action"),
    # the apps: default prior, data recipe, reward-model labels, summary metrics, finetuning return, video
    checkpoint=ASSETS / "go2_walk",
    recipe="dmpc.robots.go2.recipe:Go2Recipe",
    reward_labels="dmpc.robots.go2.labels:reward_labels",
    metrics="dmpc.robots.go2.metrics:Go2Metrics",
    finetune_return="dmpc.robots.go2.returns:tracking_return",
    render="dmpc.robots.go2.render:render_episode",
)
register_robot(ROBOT)


def register_gym_id() -> None:
    """Register ``dmpc/Go2-v0`` with gymnasium (idempotent)."""
    import gymnasium

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ID, entry_point="dmpc.robots.go2.env:Go2Env")


# Unconditionally: registering only when gymnasium was already imported left the id missing for
# `import dmpc.robots.go2; import gymnasium` (gymnasium costs ~90 ms on top of numpy; no MuJoCo).
register_gym_id()

# name -> "module:attribute"; the env, config and layout as the registry entry names them
_LAZY = {
    "Go2Env": ROBOT.env,
    "Go2VecEnv": ROBOT.vec_env,
    "Go2Config": ROBOT.config,
    "layout": ROBOT.layout,
    "Demonstrator": "dmpc.robots.go2.demonstrator:Demonstrator",
    "BatchedDemonstrator": "dmpc.robots.go2.demonstrator:BatchedDemonstrator",
}

__all__ = ["GYM_ID", "ROBOT", "register_gym_id", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attribute = _LAZY[name].split(":")
        return getattr(importlib.import_module(module), attribute)
    raise AttributeError(f"module 'dmpc.robots.go2' has no attribute '{name}'")
