"""The x0-prediction denoising loss, the optimizer step and EMA every trainer shares, and a small loop.

Loss (the paper's denoising objective, optionally reward-weighted), computed in normalized space:

    x0   = normalize(tau)                     (B, L, D), L = H + 1 rows
    k    ~ U{1..K},  eps ~ N(0, I)            (B,), (B, L, D)
    x_k  = sqrt(abar_k) x0 + sqrt(1 - abar_k) eps
    loss = mean_b  w_b * mean_{l,d} (model(x_k, k) - x0)^2

``w`` are per-sample weights (None = all ones); for reward-weighted finetuning pass weights that
are already normalized to mean 1 over the data (the caller owns the top-K filter and temperature).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.schedulers import Scheduler
from dmpc.errors import DmpcError


def x0_loss(
    wrapper: DenoiserWrapper,
    scheduler: Scheduler,
    tau_phys: torch.Tensor,
    weights: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    *,
    cond_idx: Sequence[int] | None = None,
    k: torch.Tensor | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Scalar x0-prediction MSE of ``wrapper.model`` on the physical batch ``tau_phys`` (B, L, D).

    ``cond_idx``: columns of the first step that are given at sampling time (the sampler imposes
    s0 on ``layout.indices("state")``). When set, those entries of x_k are replaced by their clean
    values, so the model trains on the inputs it will see when planning. None: plain objective.

    ``k`` (B,) and ``noise`` (B, L, D): the diffusion steps and the noise to use instead of drawing
    them from ``generator`` (which draws k first, then the noise). A data-parallel rank passes its
    rows of the draws made for the whole minibatch (:mod:`dmpc.apps.distributed`).
    """
    if tau_phys.ndim != 3 or tau_phys.shape[1:] != (wrapper.length, wrapper.dim):
        raise DmpcError(f"training batch must be (B, {wrapper.length}, {wrapper.dim}), got {tuple(tau_phys.shape)}")
    B = tau_phys.shape[0]
    device = tau_phys.device
    x0 = wrapper.normalize(tau_phys)
    if k is None:
        k = scheduler.sample_training_steps(B, device, generator)
    elif k.shape != (B,):
        raise DmpcError(f"diffusion steps k must be shaped ({B},), got {tuple(k.shape)}")
    if noise is None:
        noise = torch.randn(x0.shape, generator=generator, device=device, dtype=x0.dtype)
    elif noise.shape != x0.shape:
        raise DmpcError(f"noise must be shaped {tuple(x0.shape)} like the batch, got {tuple(noise.shape)}")
    x_k = scheduler.add_noise(x0, noise, k)
    if cond_idx is not None and len(cond_idx) > 0:
        idx = list(cond_idx)
        x_k = x_k.clone()
        x_k[:, 0, idx] = x0[:, 0, idx]
    pred = wrapper.model(x_k, k)
    per_sample = (pred - x0).pow(2).mean(dim=(1, 2))  # (B,)
    if weights is not None:
        if weights.shape != (B,):
            raise DmpcError(f"loss weights must be shaped ({B},), got {tuple(weights.shape)}")
        per_sample = per_sample * weights.to(per_sample)
    return per_sample.mean()


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, params: Sequence[torch.nn.Parameter],
                   grad_clip: float | None) -> None:
    """One AdamW-style step: zero the gradients, backpropagate ``loss``, clip the norm, step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model (parameters); buffers are copied."""
    for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
        pe.lerp_(pm.detach(), 1.0 - decay)
    for be, bm in zip(ema.buffers(), model.buffers(), strict=True):
        be.copy_(bm)


def fit(
    wrapper: DenoiserWrapper,
    scheduler: Scheduler,
    data: torch.Tensor,
    steps: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    *,
    weights: torch.Tensor | None = None,
    weight_decay: float = 0.0,
    grad_clip: float | None = 1.0,
    cosine_decay: bool = True,
    cond_idx: Sequence[int] | None = None,
    generator: torch.Generator | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Train ``wrapper.model`` with AdamW on minibatches drawn uniformly from ``data`` (N, L, D), physical.

    The normalizer is not touched (fit it from the same data beforehand). ``weights`` (N,) are per-
    window loss weights. The learning rate decays along a cosine to 10 % when ``cosine_decay``.
    ``callback(step, loss)`` runs after every step. ``generator`` (minibatches, steps, noise) must live
    on the model's device. Leaves the model in eval mode; returns the per-step losses.
    """
    if steps < 1 or batch_size < 1 or not lr > 0:
        raise DmpcError(f"fit needs steps >= 1, batch_size >= 1 and lr > 0; got {steps}, {batch_size}, {lr}")
    if data.ndim != 3 or data.shape[0] == 0:
        raise DmpcError(f"training data must be a non-empty (N, L, D) tensor, got {tuple(data.shape)}")
    device = wrapper.device
    data = data.to(device=device, dtype=wrapper.dtype)
    if weights is not None:
        if weights.shape != (data.shape[0],):
            raise DmpcError(f"fit weights must be shaped ({data.shape[0]},), got {tuple(weights.shape)}")
        weights = weights.to(device=device, dtype=wrapper.dtype)
    params = [p for p in wrapper.model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=0.1 * lr)
             if cosine_decay else None)
    wrapper.model.train()
    losses: list[float] = []
    n = data.shape[0]
    for step in range(steps):
        idx = torch.randint(0, n, (batch_size,), device=device, generator=generator)  # with replacement
        loss = x0_loss(wrapper, scheduler, data[idx], None if weights is None else weights[idx], generator,
                       cond_idx=cond_idx)
        optimizer_step(opt, loss, params, grad_clip)
        if sched is not None:
            sched.step()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise DmpcError(f"training diverged at step {step}: loss is {value}")
        losses.append(value)
        if callback is not None:
            callback(step, value)
    wrapper.model.eval()
    return losses
