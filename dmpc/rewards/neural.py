"""Neural reward terms: a trained reward model f_phi(tau_k, k) as a task reward (see dmpc.apps.train_reward)."""

from __future__ import annotations

import math

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward


@register_reward("neural_reward")
class NeuralReward:
    """A learned trajectory reward: scale * f(tau_k, k), or scale * -(f - target)^2 when target is set; (B,).

    ``checkpoint`` is a reward model written by ``dmpc train-reward`` (its folder, stem or either file),
    resolved against the working directory; a relative path that is not found there is looked up among
    the shipped models in ``dmpc/assets/reward_models/`` (``checkpoint: base_height``). The model reads
    the noisy trajectory of the current denoising step together with its step ``traj.k`` (None, i.e. a
    clean trajectory being ranked, means k = 0), so the guidance gradient flows through it. Its
    layout, trajectory length and dt must be the task's; its noise schedule should be the planner's
    (train it with ``--prior`` = the planner's checkpoint).
    """

    name = "neural_reward"

    def __init__(self, ctx: BuildContext, *, checkpoint: str, target: float | None = None,
                 scale: float = 1.0) -> None:
        from dmpc.io.checkpoint import layout_differences
        from dmpc.io.reward_model import load_reward_model, resolve_reward_model_path

        t = self.name
        if not math.isfinite(scale):
            raise DmpcError(f"{t}.scale: must be finite, got {scale}")
        if target is not None and not math.isfinite(target):
            raise DmpcError(f"{t}.target: must be finite, got {target}")
        path = resolve_reward_model_path(checkpoint)
        loaded = load_reward_model(path, ctx.device)
        diffs = layout_differences(loaded.layout, ctx.layout, ("reward model", "task"))
        if diffs:
            raise DmpcError(f"{t}.checkpoint: {checkpoint}: the reward model's layout does not match the task's: "
                            + "; ".join(diffs))
        if loaded.horizon != ctx.horizon:
            raise DmpcError(f"{t}.checkpoint: {checkpoint}: the reward model reads windows of {loaded.horizon + 1} "
                            f"steps (H = {loaded.horizon}) but the task's trajectories have {ctx.length} "
                            f"(planner.horizon = {ctx.horizon})")
        if abs(loaded.dt - float(ctx.dt)) > 1e-9 * max(1.0, abs(loaded.dt)):
            raise DmpcError(f"{t}.checkpoint: {checkpoint}: the reward model was trained at dt = {loaded.dt} s, "
                            f"the task runs at dt = {ctx.dt} s")
        self.loaded = loaded
        self.model = loaded.model
        self.label = loaded.label
        self.target = None if target is None else float(target)
        self.scale = float(scale)

    def predict(self, traj: Trajectory) -> torch.Tensor:
        """(B,) the model's estimate of the clean trajectory's label (e.g. base height in m)."""
        data = traj.data
        k = traj.k
        if k is None:
            k = torch.zeros(data.shape[0], dtype=torch.long, device=data.device)
        model = self.model
        if next(model.parameters()).device != data.device or model.label_mean.dtype != data.dtype:
            model = self.model = model.to(device=data.device, dtype=data.dtype)
        return model(data, k)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        f = self.predict(traj)
        r = f if self.target is None else -(f - self.target) ** 2
        return self.scale * r
