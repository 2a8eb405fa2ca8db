"""bench_rocking scores executed windows with the balance term's own formula."""

from __future__ import annotations

import numpy as np
import torch
from conftest import load_benchmark

import dmpc.rewards  # noqa: F401  (registers the built-ins)
from dmpc import registry
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext
from dmpc.robots.go2 import layout as go2_layout


def test_window_penalty_is_minus_the_balance_term_after_settling() -> None:
    bench = load_benchmark("bench_rocking")
    layout, length, lambda_tv = go2_layout(), 12, 0.5
    rng = np.random.default_rng(0)
    T = bench.SETTLE_TICKS + 3 * length + 5  # three whole windows after settling, and a partial one left out
    gravity = np.c_[0.1 * rng.standard_normal((T, 2)), -9.81 + 0.2 * rng.standard_normal(T)]
    total, tv = bench.window_penalty(gravity, length, lambda_tv)

    term = registry.get("reward", "balance").bind(BuildContext(layout=layout, length=length, dt=0.02),
                                                  {"lambda_tv": lambda_tv}, where="rewards.balance")
    starts = range(bench.SETTLE_TICKS, T - length + 1, length)
    data = torch.zeros(len(starts), length, layout.dim, dtype=torch.float64)
    for i, s in enumerate(starts):
        data[i, :, layout.slice("gravity")] = torch.from_numpy(gravity[s:s + length])
    expected = -term(Trajectory(data, layout, 0.02))
    assert len(total) == len(tv) == 3
    np.testing.assert_allclose(total, expected.numpy(), rtol=1e-9, atol=1e-12)
    tv_only = registry.get("reward", "gravity_tv_l1").bind(BuildContext(layout=layout, length=length, dt=0.02),
                                                           {"lambda_tv": lambda_tv}, where="rewards.tv")
    np.testing.assert_allclose(tv, -tv_only(Trajectory(data, layout, 0.02)).numpy(), rtol=1e-9, atol=1e-12)
