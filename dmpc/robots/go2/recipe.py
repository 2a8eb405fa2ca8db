"""The Go2's demonstration recipe for `dmpc collect`: diverse commands, gaits, pushes and randomization.

Its options (the recipe's knobs, each a ``dmpc collect`` flag) are :class:`Go2CollectOptions`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from typing import Any

import numpy as np
import pydantic

from dmpc.errors import DmpcError
from dmpc.io.files import to_jsonable
from dmpc.layout import Layout
from dmpc.robots.go2 import constants as C
from dmpc.robots.go2 import demonstrator as D
from dmpc.robots.recipes import DemoEpisode, merge, spec_rng
from dmpc.settings import Settings

Range = tuple[float, float]

# Privileged info keys a Go2 episode stores as labels (per time point, T+1 rows).
GO2_LABELS: tuple[str, ...] = (
    "base_height", "base_lin_vel", "base_ang_vel", "joint_torque", "foot_pos", "foot_contact", "mech_power",
    "base_pos", "base_quat",
)


def _uniform(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


class Go2CollectOptions(Settings):
    """The Go2 recipe's knobs. Ranges are ``(low, high)`` with ``low <= high``; fractions are
    probabilities per episode."""

    source = "collect option"

    # commands
    command: tuple[float, float, float] | None = pydantic.Field(
        None, description="one fixed command (vx, vy, yaw) for every episode instead of sampled ones")
    vx: Range = pydantic.Field((-1.0, 1.0), description="forward velocity command range, m/s")
    vy: Range = pydantic.Field((-0.5, 0.5), description="lateral velocity command range, m/s")
    yaw: Range = pydantic.Field((-1.0, 1.0), description="yaw-rate command range, rad/s")
    schedule_fraction: float = pydantic.Field(0.4, description="episodes whose command changes in segments")
    segment_seconds: Range = pydantic.Field((2.0, 5.0), description="duration range of a schedule segment, s")
    stand_fraction: float = pydantic.Field(0.05, description="episodes (or segments) commanded to stand still")
    # demonstrator
    base_height: Range = pydantic.Field((0.18, 0.30), description="demonstrator base height range, m")
    step_height: Range = pydantic.Field((0.04, 0.10), description="demonstrator swing height range, m")
    gait_freq: Range = pydantic.Field((2.2, 3.0), description="demonstrator trot frequency range, Hz")
    action_noise: Range = pydantic.Field((0.0, 0.1), description="demonstrator action noise std range")
    # perturbations
    push_fraction: float = pydantic.Field(0.2, description="episodes with 1-2 pushes (recovery data)")
    push_speed: Range = pydantic.Field((0.3, 0.8), description="push velocity kick range, m/s")
    randomize: float = pydantic.Field(0.0, description="episodes with domain randomization (0 off, 1 all)")
    privileged: float = pydantic.Field(
        1.0, description="episodes whose demonstrator knows what was randomized (mass, CoM, friction, strength, "
                         "undelayed state); the others drive the nominal robot from the delayed observation")

    @pydantic.field_validator(
        "vx", "vy", "yaw", "segment_seconds", "base_height", "step_height", "gait_freq", "action_noise", "push_speed"
    )
    @classmethod
    def _range(cls, value: Range) -> Range:
        lo, hi = float(value[0]), float(value[1])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"range bounds must be finite, got [{lo}, {hi}]")
        if lo > hi:
            raise ValueError(f"inverted range [{lo}, {hi}]: low must not exceed high")
        return (lo, hi)

    @pydantic.field_validator("schedule_fraction", "stand_fraction", "push_fraction", "randomize", "privileged")
    @classmethod
    def _fraction(cls, value: float) -> float:
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"must be a fraction in [0, 1], got {value}")
        return value

    @pydantic.field_validator("segment_seconds")
    @classmethod
    def _segment(cls, value: Range) -> Range:
        if value[0] <= 0:
            raise ValueError(f"segment durations must be positive, got [{value[0]}, {value[1]}]")
        return value

class Go2Recipe:
    """Go2 quadruped + the scripted trotting demonstrator (``dmpc.robots.go2``).

    Spec diversity: commands sampled in the ``vx``/``vy``/``yaw`` ranges (a third of the moving
    commands keep only one axis: pure forward, sideways or turning), ``schedule_fraction`` of the
    episodes change command every ``segment_seconds``; ``stand_fraction`` stand still; demonstrator
    base height, step height, gait frequency and action noise uniform in their ranges;
    ``push_fraction`` of the episodes get 1-2 pushes (world-frame kick of ``push_speed`` m/s, random
    direction, at random times); ``randomize`` of them sample the env's domain randomization (mass,
    CoM, friction, motor strength, latency, initial joints). ``privileged`` of the episodes give the
    demonstrator what the env randomized (its ``info`` keys ``domain``, ``state``, ``foot_contact``);
    the others hide them (:func:`~dmpc.robots.go2.demonstrator.unprivileged`), so under
    randomization it walks, tilts and falls as a nominal controller does: replay data for finetuning
    that covers the states a randomized planner meets (docs/neural-rewards-and-finetuning.md). The
    env's randomization sample, the demonstrator parameters and ``privileged`` are stored in each
    episode's ``params``.
    """

    name = "go2"
    label_keys = GO2_LABELS
    options = Go2CollectOptions

    def __init__(self) -> None:
        self._env_cache: tuple[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._env_cache = None

    def layout(self) -> Layout:
        return C.layout()

    def _config_class(self) -> Any:
        from dmpc.robots.go2.env import Go2Config

        return Go2Config

    def env_config(self, opts: Any) -> dict[str, Any]:
        cfg_cls = self._config_class()
        try:
            cfg = cfg_cls.coerce(merge({"episode_length_s": opts.seconds}, opts.env))
        except DmpcError as exc:
            raise DmpcError(f"collect option 'env': {exc}") from None
        return to_jsonable(cfg.model_dump(mode="json"))

    def validate(self, opts: Any) -> None:
        self.env_config(opts)  # DmpcError naming the bad env key
        limits = dict(zip(("vx", "vy", "yaw"), D.COMMAND_LIMITS.tolist(), strict=True))
        for key, lim in limits.items():
            lo, hi = getattr(opts, key)
            if lo < -lim - 1e-9 or hi > lim + 1e-9:
                raise DmpcError(f"collect option '{key}': range [{lo}, {hi}] leaves the demonstrator's range +-{lim:g}")
        if opts.command is not None:
            D.check_command(np.asarray(opts.command))
        for key in ("base_height", "step_height", "gait_freq", "action_noise"):
            lo, hi = getattr(opts, key)
            vlo, vhi = D.RANGES[key]
            if lo < vlo - 1e-12 or hi > vhi + 1e-12:
                raise DmpcError(
                    f"collect option '{key}': range [{lo}, {hi}] leaves the demonstrator's validated range "
                    f"[{vlo}, {vhi}]"
                )

    def notes(self, opts: Any) -> list[str]:
        """Options that run but are rarely what is meant."""
        if opts.randomize > 0 and opts.privileged > 0:
            return [f"--randomize {opts.randomize:g} with --privileged {opts.privileged:g}: in those episodes the "
                    "demonstrator adapts to what the env randomized, which a prior trained on the rows cannot "
                    "see; pass --privileged 0 for prior or replay data (docs/go2.md, Collecting data)"]
        return []

    def _command(self, opts: Any, rng: np.random.Generator) -> list[float]:
        if rng.uniform() < opts.stand_fraction:
            return [0.0, 0.0, 0.0]
        cmd = [_uniform(rng, opts.vx), _uniform(rng, opts.vy), _uniform(rng, opts.yaw)]
        if rng.uniform() < 1.0 / 3.0:  # a single-axis motion: pure forward/back, sideways or turning
            keep = int(rng.integers(0, 3))
            cmd = [c if i == keep else 0.0 for i, c in enumerate(cmd)]
        return [round(c, 4) for c in cmd]

    def spec(self, opts: Any, index: int) -> dict[str, Any]:
        rng = spec_rng(opts.seed, index)
        spec: dict[str, Any] = {
            "index": int(index),
            "env_seed": int(rng.integers(0, 2**31 - 1)),
            "demo_seed": int(rng.integers(0, 2**31 - 1)),
        }
        if opts.command is not None:
            spec["command"] = {"mode": "fixed", "value": [float(c) for c in opts.command]}
        elif rng.uniform() < opts.schedule_fraction:
            segments, total = [], 0.0
            while total < opts.seconds:
                dur = round(_uniform(rng, opts.segment_seconds), 3)
                segments.append([dur, *self._command(opts, rng)])
                total += dur
            spec["command"] = {"mode": "schedule", "schedule": segments}
        else:
            spec["command"] = {"mode": "fixed", "value": self._command(opts, rng)}
        spec["demo"] = {
            "base_height": round(_uniform(rng, opts.base_height), 4),
            "step_height": round(_uniform(rng, opts.step_height), 4),
            "gait_freq": round(_uniform(rng, opts.gait_freq), 3),
            "action_noise": round(_uniform(rng, opts.action_noise), 4),
        }
        push = None
        if rng.uniform() < opts.push_fraction and opts.seconds > 2.0:
            n = int(rng.integers(1, 3))
            times = sorted(round(float(t), 2) for t in rng.uniform(1.0, opts.seconds - 1.0, size=n))
            ang = float(rng.uniform(0, 2 * math.pi))
            push = {"times_s": times, "speed": round(_uniform(rng, opts.push_speed), 3),
                    "direction": [round(math.cos(ang), 4), round(math.sin(ang), 4)], "frame": "world"}
        spec["push"] = push
        spec["randomize"] = bool(rng.uniform() < opts.randomize)
        if opts.privileged < 1.0:  # drawn only then, so the specs of earlier datasets are unchanged
            spec["privileged"] = bool(rng.uniform() < opts.privileged)
        return spec

    def _env(self, config: dict[str, Any]) -> Any:
        from dmpc.robots.go2.env import Go2Env

        key = json.dumps(config, sort_keys=True)
        if self._env_cache is None or self._env_cache[0] != key:
            self._env_cache = (key, Go2Env(config))
        return self._env_cache[1]

    def episode(self, opts: Any, spec: dict[str, Any]) -> DemoEpisode:
        config = self.env_config(opts)
        cmd = spec["command"]
        over: dict[str, Any] = {"randomization": {"enabled": bool(spec["randomize"])}}
        reset_options = None
        if cmd["mode"] == "schedule":
            over["command"] = {"mode": "schedule", "schedule": cmd["schedule"]}
        else:
            reset_options = {"command": cmd["value"]}
        if spec.get("push"):
            over["push"] = spec["push"]
        config = merge(config, over)
        env = self._env(config)
        demo = D.Demonstrator(env.config)
        demo_params = demo.reset(spec["demo_seed"], **spec["demo"])
        domain: dict[str, Any] = {}
        privileged = bool(spec.get("privileged", True))

        def policy(obs: Any, info: dict[str, Any]) -> Any:
            if not domain:
                domain.update(info.get("domain", {}))
            return demo.act(obs, info if privileged else D.unprivileged(info))

        def params() -> dict[str, Any]:
            return {"domain": to_jsonable(domain), "demonstrator": asdict(demo_params),
                    "randomized": bool(spec["randomize"]), "privileged": privileged}

        return DemoEpisode(env=env, policy=policy, steps=int(round(opts.seconds / env.config.control_dt)),
                           seed=spec["env_seed"], reset_options=reset_options, params=params)

    def action_bounds(self, opts: Any) -> tuple[np.ndarray, np.ndarray]:
        clip = float(self.env_config(opts)["action_clip"])
        return np.full(12, -clip, np.float32), np.full(12, clip, np.float32)
