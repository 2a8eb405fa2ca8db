"""The one env-stepping loop: a batched policy drives E envs, and every executed step is recorded.

    out = rollout(envs, policy, steps, seeds=[0, 1, 2, 3])
    out.episodes[i].rows()          # (T_i, W): [state the policy saw, action it sent] per step

Used by ``dmpc collect`` (the demonstrator, E = 1), ``dmpc run`` (the MPC controller over E envs
planned in one batch) and ``dmpc finetune`` (the same, recording what the envs applied).

Per step ``t``: the policy gets the (E, S) states it may see and the envs' info dicts and returns
(E, A) actions; each env still alive is stepped with its row; an env that terminates or truncates
stops being stepped (its last state keeps being fed, so the batch stays rectangular); the loop
ends after ``steps`` steps or when no env is alive.

What is recorded per env (T = its number of steps):

    observations  (T+1, O)  what the env returned
    states        (T+1, S)  ``info["state"]``: the true planner state
    seen          (T+1, S)  ``info["observed_state"]`` when the env delays observations, else states:
                            what the policy was given
    actions       (T, A)    what the policy sent
    applied       (T, A)    ``info["action"]`` (the action as the env applied it, e.g. clipped) when the
                            env reports it, else the action clipped to the action space
    commands      (T, C)    ``info["command"]`` in effect when the action was chosen (when present)
    labels[key]   (T+1,...) ``info[key]`` of every time point, for ``label_keys``
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dmpc.errors import DmpcError

StepHook = Callable[[int, int, dict[str, Any], bool, bool], None]  # (env index, step, info, terminated, truncated)


class Policy(Protocol):
    """Acts for E envs at once from the (E, S) states it may see (and the envs' observations and infos)."""

    def reset(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> None: ...

    def act(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> np.ndarray:
        """(E, S) float64 -> (E, A) actions."""
        ...


class RolloutInterrupted(Exception):
    """Raised by :func:`rollout` when ``should_stop()`` turned true; the partial episodes are dropped."""


@dataclass
class EnvEpisode:
    """What one env did in a rollout (see the module docstring for the arrays)."""

    observations: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    seen: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    labels: dict[str, list[Any]] = field(default_factory=dict)
    terminated: bool = False
    truncated: bool = False
    seed: int | None = None

    @property
    def length(self) -> int:
        return len(self.actions)

    def rows(self, state: str = "seen", action: str = "actions") -> np.ndarray:
        """(T, S + A) float64 step rows ``[state_t, action_t]``: ``state`` is ``"seen"`` or ``"states"``,
        ``action`` is ``"actions"`` or ``"applied"``."""
        s, a = getattr(self, state), getattr(self, action)
        if not a:
            width = (s[0].shape[0] if s else 0)
            return np.zeros((0, width), dtype=np.float64)
        return np.concatenate([np.stack(s[:len(a)]), np.stack(a).reshape(len(a), -1)], axis=1)


@dataclass
class RolloutResult:
    """The rollout of E envs: one :class:`EnvEpisode` each, and the number of control ticks run."""

    episodes: list[EnvEpisode]
    ticks: int

    @property
    def env_steps(self) -> int:
        return sum(e.length for e in self.episodes)

    @property
    def falls(self) -> int:
        return sum(int(e.terminated) for e in self.episodes)


def _vector(info: Mapping[str, Any], key: str, obs: Any, width: int | None, what: str) -> np.ndarray:
    value = np.asarray(info.get(key, obs), dtype=np.float64).reshape(-1)
    if width is not None and value.shape[0] != width:
        where = f"info['{key}']" if key in info else "the observation (the env gives no info['state'])"
        raise DmpcError(f"rollout: {where} has {value.shape[0]} values; the layout's {what} has {width}")
    return value


def _label(info: Mapping[str, Any], key: str) -> Any:
    if key not in info:
        raise DmpcError(f"rollout: label '{key}' is not in the env's info; keys: {', '.join(sorted(info))}")
    return info[key]


def _record_start(ep: EnvEpisode, obs: Any, info: dict[str, Any], state_dim: int | None,
                  label_keys: Sequence[str]) -> None:
    ep.observations.append(np.asarray(obs))
    ep.states.append(_vector(info, "state", obs, state_dim, "state"))
    ep.seen.append(_vector(info, "observed_state", ep.states[-1], state_dim, "state") if "observed_state" in info
                   else ep.states[-1])
    for k in label_keys:
        ep.labels.setdefault(k, []).append(_label(info, k))


def rollout(
    envs: Sequence[Any],
    policy: Policy,
    steps: int,
    *,
    seeds: Sequence[int | None],
    reset_options: Sequence[Mapping[str, Any] | None] | None = None,
    state_dim: int | None = None,
    label_keys: Sequence[str] = (),
    on_start: Callable[[int, dict[str, Any]], None] | None = None,
    on_step: StepHook | None = None,
    on_tick: Callable[[int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RolloutResult:
    """Reset ``envs`` (env i with ``seeds[i]``, ``reset_options[i]``) and run ``policy`` for up to ``steps``.

    ``state_dim`` checks the width of every state; ``on_start(i, info)`` runs after env i's reset,
    ``on_step(i, t, info, terminated, truncated)`` runs
    after env i's step t, ``on_tick(t)`` after every env stepped at tick t. ``should_stop()`` is
    asked before every tick; when true, :class:`RolloutInterrupted` is raised.

    Envs of one class that has ``step_many(envs, actions) -> [step result per env]`` (a staticmethod
    returning what each ``env.step(actions[i])`` would) are stepped through it, all live envs of a tick
    in one call (the Go2 env batches its PD law, observations and info that way); the others one by one.
    Either way every env of a tick is stepped before the tick's ``on_step`` calls.
    """
    if int(steps) < 1:
        raise DmpcError(f"rollout: steps must be at least 1, got {steps}")
    n = len(envs)
    episodes = [EnvEpisode(seed=None if s is None else int(s)) for s in seeds]
    infos: list[dict[str, Any]] = []
    for i, env in enumerate(envs):
        opts = None if reset_options is None or reset_options[i] is None else dict(reset_options[i] or {})
        obs, info = env.reset(seed=episodes[i].seed, options=opts)
        _record_start(episodes[i], obs, info, state_dim, label_keys)
        infos.append(info)
        if on_start is not None:
            on_start(i, info)
    bounds = [(getattr(getattr(e, "action_space", None), "low", None),
               getattr(getattr(e, "action_space", None), "high", None)) for e in envs]
    alive = np.ones(n, dtype=bool)
    kind = type(envs[0])
    step_many = getattr(kind, "step_many", None) if all(type(e) is kind for e in envs) else None
    policy.reset(np.stack([e.seen[-1] for e in episodes]), [e.observations[-1] for e in episodes], infos)
    tick = 0
    for t in range(int(steps)):
        if should_stop is not None and should_stop():
            raise RolloutInterrupted
        actions = np.asarray(policy.act(np.stack([e.seen[-1] for e in episodes]),
                                        [e.observations[-1] for e in episodes], infos))
        live = np.flatnonzero(alive)
        if step_many is not None:
            results = step_many([envs[i] for i in live], actions[live])
        else:
            results = [envs[i].step(actions[i]) for i in live]
        for i, (obs, reward, terminated, truncated, info) in zip(live, results, strict=True):
            ep, a = episodes[i], actions[i]
            if "command" in infos[i]:
                ep.commands.append(np.asarray(infos[i]["command"], dtype=np.float64))
            ep.actions.append(np.asarray(a))
            low, high = bounds[i]
            ep.applied.append(np.asarray(info["action"], dtype=np.float64) if "action" in info
                              else (np.clip(a, low, high) if low is not None else np.asarray(a)))
            ep.rewards.append(float(reward))
            _record_start(ep, obs, info, state_dim, label_keys)
            infos[i] = info
            if on_step is not None:
                on_step(i, t, info, bool(terminated), bool(truncated))
            if terminated or truncated:
                alive[i] = False
                ep.terminated, ep.truncated = bool(terminated), bool(truncated)
        tick = t + 1
        if on_tick is not None:
            on_tick(t)
        if not alive.any():
            break
    for ep in episodes:
        if not ep.terminated:
            ep.truncated = True  # ran out of steps (or the env truncated it)
    return RolloutResult(episodes=episodes, ticks=tick)


class PerEnvPolicy:
    """A batched :class:`Policy` from one ``policy(obs, info) -> action`` callable per env (a demonstrator)."""

    def __init__(self, policies: Sequence[Callable[[Any, dict[str, Any]], Any]]) -> None:
        self.policies = list(policies)

    def reset(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> None:
        return None

    def act(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> np.ndarray:
        return np.stack([np.asarray(p(observations[i], infos[i])) for i, p in enumerate(self.policies)])


class NoisyPolicy:
    """A :class:`Policy` whose actions get i.i.d. Gaussian noise N(0, ``std``^2) per entry (exploration).

    The noise comes from its own seeded generator, one (E, A) draw per tick, so a rollout is repeatable;
    the env applies (and the rollout records as ``applied``) the noisy action, while ``policy`` keeps
    planning from what the envs then do. ``std`` 0 returns the policy's actions unchanged.
    """

    def __init__(self, policy: Policy, std: float, seed: int) -> None:
        if not std >= 0.0:
            raise DmpcError(f"action noise: the standard deviation must be >= 0, got {std}")
        self.policy, self.std = policy, float(std)
        self.rng = np.random.default_rng(int(seed))

    def reset(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> None:
        self.policy.reset(states, observations, infos)

    def act(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> np.ndarray:
        actions = np.asarray(self.policy.act(states, observations, infos), dtype=np.float64)
        if self.std == 0.0:
            return actions
        return actions + self.rng.normal(0.0, self.std, size=actions.shape)
