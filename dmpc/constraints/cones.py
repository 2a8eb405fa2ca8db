"""Closed-form Euclidean projections onto p-norm balls (p = 1, 2, inf), batched over leading dims.

All functions take offsets ``v`` (..., k) from the ball's center and a radius broadcastable to
``v.shape[:-1]``, and return the projected offsets. They are exact (the l1 case by the sort-based
algorithm of Duchi et al., 2008) and work on any device and floating dtype.
"""

from __future__ import annotations

import math

import torch


def ball_norm(v: torch.Tensor, p: float) -> torch.Tensor:
    """(...,): the p-norm of the last dimension."""
    if p == 1:
        return v.abs().sum(-1)
    if p == 2:
        return torch.linalg.vector_norm(v, dim=-1)
    return v.abs().amax(-1)


def project_l2_ball(v: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    scale = torch.where(norm > radius[..., None], radius[..., None] / norm.clamp_min(torch.finfo(v.dtype).tiny), 1.0)
    return v * scale


def project_linf_ball(v: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    r = radius[..., None]
    return torch.maximum(torch.minimum(v, r), -r)


def project_l1_ball(v: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    a = v.abs()
    inside = a.sum(-1, keepdim=True) <= radius[..., None]
    u = torch.sort(a, dim=-1, descending=True).values
    css = u.cumsum(-1) - radius[..., None]
    j = torch.arange(1, v.shape[-1] + 1, device=v.device, dtype=v.dtype)
    count = (u - css / j > 0).sum(-1, keepdim=True).clamp_min(1)  # how many coordinates stay nonzero
    theta = (css.gather(-1, count - 1) / count.to(v.dtype)).clamp_min(0.0)
    w = torch.sign(v) * (a - theta).clamp_min(0.0)
    return torch.where(inside, v, w)


def project_ball(v: torch.Tensor, radius: torch.Tensor, p: float) -> torch.Tensor:
    """Project offsets ``v`` (..., k) onto {||w||_p <= radius}; p in {1, 2, inf}."""
    radius = torch.as_tensor(radius, dtype=v.dtype, device=v.device).expand(v.shape[:-1])
    if p == 1:
        return project_l1_ball(v, radius)
    if p == 2:
        return project_l2_ball(v, radius)
    if math.isinf(p):
        return project_linf_ball(v, radius)
    raise ValueError(f"p must be 1, 2 or inf, got {p}")
