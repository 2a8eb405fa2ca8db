"""Pydantic models of a task: what the YAML may say, with unknown keys refused.

A task is composed by Hydra (see :mod:`dmpc.config`) and then validated here. Every error
names the YAML key path, e.g. ``planner.n_candidates: Input should be greater than 0``.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from dmpc.errors import validation_error

_NUMBERS = (int, float, int | None, float | None, float | int)


class _Strict(BaseModel):
    """Unknown keys refused; a number field refuses ``true``/``false`` (pydantic would read them as 1/0)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if isinstance(value, bool) and field is not None and field.annotation in _NUMBERS:
            raise ValueError(f"expected a number, got {str(value).lower()}")
        return value


class PlannerSpec(_Strict):
    """Sampler and MPC-runtime settings (the knobs of docs/runtime.md)."""

    kind: Literal["diffusion_mpc", "diffusion_policy"] = Field(
        "diffusion_mpc", description="diffusion_mpc: plan joint state-action trajectories with the task's rewards "
                                     "and constraints; diffusion_policy: the action-only baseline (rewards logged, "
                                     "not planned; constraints not applied)")
    policy_checkpoint: str | None = Field(None, description="diffusion_policy: its checkpoint (a path or a shipped "
                                                            "name); None: the task's checkpoint")
    horizon: int = Field(11, ge=1, description="H: planned steps after the current one (trajectory length H+1)")
    n_candidates: int = Field(16, ge=1, description="N: candidates sampled per plan, ranked by reward")
    scheduler: Literal["ddpm", "ddim"] = "ddpm"
    steps: int = Field(10, ge=1, description="K: denoising steps (DDIM: inference steps)")
    guidance: bool = True
    guidance_mode: Literal["x0", "universal", "paper"] = Field(
        "x0", description="x0: move the model's x0 prediction up R before each reverse step; universal: the same "
                          "with the gradient taken through the denoiser; paper: tau += lambda * Sigma_k * grad R")
    guidance_scale: float | None = Field(None, ge=0.0, description="lambda; None: the mode's default (x0 and "
                                                                   "universal 5, paper 1)")
    guidance_norm: Literal["term", "total", "none"] = Field(
        "term", description="x0/universal: each term's gradient to unit length with shares |w_i|/sum|w| (term), "
                            "the whole gradient to unit length (total), or the raw gradient (none)")
    guidance_schedule: Literal["constant", "sigma"] = Field(
        "constant", description="x0/universal: lambda_k = lambda (constant) or lambda sqrt(1 - abar_k) (sigma)")
    guidance_substeps: int = Field(2, ge=1, description="x0/universal: guidance moves per reverse step")
    guidance_last_step: bool = Field(False, description="x0/universal: also guide the step that lands on x_0")
    projection: bool = True
    replan_margin: int = Field(3, ge=0, description="D: actions executed from the old plan while replanning")
    cache_skip: int = Field(7, ge=0, description="m: denoising steps skipped by the warm start")
    cache_refresh: bool = Field(True, description="plan from noise again on a command change")
    warm_tail: Literal["prior", "repeat"] = Field(
        "prior", description="fill the rows a shifted warm start lacks from the prior's one-shot prediction, "
                             "or repeat the plan's last row")
    refresh_every: int = Field(0, ge=0, description="also plan from noise every this many plans (0: never)")
    device: str = Field("auto", description="'auto', 'cpu', 'cuda' or 'cuda:N'")
    cpu_threads: int | None = Field(1, ge=1, description="torch intra-op threads when planning on the CPU "
                                                         "(None: torch's default); small batches run best on 1")
    compile: Literal["auto", "eager", "trace", "compile"] = Field(
        "auto", description="the denoiser's inference path: auto (= trace, measured fastest on the CPU), eager, "
                            "trace (torch.jit.trace) or compile (torch.compile, ~60 s to build); a compiled path "
                            "that fails to build or disagrees with eager by > 1e-5 falls back to eager")

    @model_validator(mode="after")
    def _check(self) -> PlannerSpec:
        if self.cache_skip >= self.steps:
            raise ValueError(f"cache_skip (m={self.cache_skip}) must be smaller than steps (K={self.steps})")
        if 2 * self.replan_margin > self.horizon:
            raise ValueError(f"replan_margin (D={self.replan_margin}) must be at most half the horizon "
                             f"(H={self.horizon}): one plan is in flight at a time and needs D ticks")
        return self


class RewardSpec(_Strict):
    """One weighted reward term: ``term`` names a registered reward, ``params`` its arguments."""

    term: str
    weight: float = 1.0
    params: dict[str, Any] = Field(default_factory=dict)


class ConstraintSpec(_Strict):
    """One constraint set: ``type`` names a registered constraint, ``params`` its arguments."""

    type: str
    enabled: bool = True
    params: dict[str, Any] = Field(default_factory=dict)


class RunSpec(_Strict):
    """Closed-loop evaluation settings used by `dmpc run`."""

    clock: Literal["lockstep", "realtime"] = Field(
        "lockstep", description="lockstep: each plan is computed at once and used D ticks later (deterministic, "
                                "for evaluation); realtime: the simulator runs at wall-clock speed, the planner "
                                "in its own thread, late plans are counted as deadline misses")
    episodes: int = Field(1, ge=1)
    seconds: float = Field(20.0, gt=0)
    num_envs: int = Field(1, ge=1, description="parallel envs planned in one batch")
    output_dir: str | None = None
    video: bool = False
    video_quality: Literal["fast", "high"] = Field(
        "fast", description="fast: 320x240 at 25 frames/s, light shadows (about 5 s per s of clip on 2 CPU cores, "
                            "planner included); high: 640x480 at 50 frames/s, the model's full visuals (about 6x that)")
    live: bool = True
    weight_schedule: dict[str, list[tuple[float, float]]] = Field(
        default_factory=dict,
        description="reward weights that change during an episode: term -> [[t_s, weight], ...]; from t_s "
                    "on the term has that weight (before the first breakpoint, its task weight)")

    @model_validator(mode="after")
    def _check_schedule(self) -> RunSpec:
        for name, points in self.weight_schedule.items():
            times = [t for t, _ in points]
            if not points:
                raise ValueError(f"weight_schedule.{name}: give at least one [t_s, weight] breakpoint")
            if any(not (math.isfinite(t) and t >= 0) for t in times) or times != sorted(set(times)):
                raise ValueError(f"weight_schedule.{name}: times must be >= 0 and strictly increasing, got {times}")
            if any(not math.isfinite(w) for _, w in points):
                raise ValueError(f"weight_schedule.{name}: weights must be finite")
        return self

    def weights_at(self, t: float) -> dict[str, float]:
        """The scheduled weight of every scheduled term at episode time ``t`` (s); unscheduled yet: absent."""
        out: dict[str, float] = {}
        for name, points in self.weight_schedule.items():
            for t_i, w in points:
                if t + 1e-9 >= t_i:
                    out[name] = w
        return out


class TaskSpec(_Strict):
    """A whole task: checkpoint, planner, rewards, constraints, plugins, seed, env and run settings."""

    name: str = "task"
    description: str = ""
    robot: str = "go2"
    checkpoint: str | None = None
    seed: int = 0
    plugins: list[str] = Field(default_factory=list)
    planner: PlannerSpec = Field(default_factory=PlannerSpec)
    rewards: dict[str, RewardSpec] = Field(default_factory=dict)
    constraints: dict[str, ConstraintSpec] = Field(default_factory=dict)
    env: dict[str, Any] = Field(default_factory=dict, description="robot env config, checked by the robot")
    run: RunSpec = Field(default_factory=RunSpec)

    @model_validator(mode="after")
    def _scheduled_terms_exist(self) -> TaskSpec:
        if not self.rewards:
            raise ValueError("rewards: a task needs at least one reward term (the planner ranks its candidates "
                             "by the reward); add one, e.g. defaults: [walk]")
        for name in self.run.weight_schedule:
            if name not in self.rewards:
                valid = ", ".join(sorted(self.rewards)) or "(no reward terms)"
                raise ValueError(f"run.weight_schedule.{name}: no such reward term; valid: {valid}")
        return self


def parse_task(data: dict[str, Any], source: str = "task") -> TaskSpec:
    """Validate a plain dict as a task; a failure is a one-line DmpcError naming the key path."""
    try:
        return TaskSpec.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        valid = _model_at(err["loc"][:-1]).model_fields if err["type"] == "extra_forbidden" else None
        raise validation_error(exc, source, valid=valid) from None


def _model_at(path: tuple[Any, ...]) -> type[BaseModel]:
    """The pydantic model that validates the mapping at ``path`` (for listing valid keys)."""
    model: type[BaseModel] = TaskSpec
    i = 0
    while i < len(path):
        key = path[i]
        ann = model.model_fields[str(key)].annotation if str(key) in model.model_fields else None
        if ann in (PlannerSpec, RunSpec):
            model = ann
        elif str(key) == "rewards":
            model, i = RewardSpec, i + 1
        elif str(key) == "constraints":
            model, i = ConstraintSpec, i + 1
        i += 1
    return model
