"""bench_rocking scores executed windows with the task's own balance term, after the first second."""

from __future__ import annotations

import numpy as np
import torch
from conftest import load_benchmark

import dmpc.rewards  # noqa: F401  (registers the built-ins)
from dmpc import registry
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext
from dmpc.robots.go2 import layout as go2_layout


def test_windows_start_after_settling_and_are_scored_by_the_balance_term() -> None:
    bench = load_benchmark("bench_rocking")
    layout, length, dt, params = go2_layout(), 12, 0.02, {"lambda_tv": 0.5}
    rng = np.random.default_rng(0)
    T = bench.SETTLE_TICKS + 3 * length + 5  # three whole windows after settling, and a partial one left out
    states = rng.standard_normal((T, layout.state_dim))
    g = layout.slice("gravity")
    states[:, g] = np.c_[0.1 * rng.standard_normal((T, 2)), -9.81 + 0.2 * rng.standard_normal(T)]
    total, tv = bench.window_scores([states, states[:-length]], layout, length, dt, params)

    starts = range(bench.SETTLE_TICKS, T - length + 1, length)
    data = torch.zeros(len(starts), length, layout.dim, dtype=torch.float64)
    for i, s in enumerate(starts):
        data[i, :, g] = torch.from_numpy(states[s:s + length, g])
    ctx = BuildContext(layout=layout, length=length, dt=dt)
    traj = Trajectory(data, layout, dt)
    expected = -registry.get("reward", "balance").bind(ctx, params, where="b")(traj).numpy()
    expected_tv = -registry.get("reward", "gravity_tv_l1").bind(ctx, params, where="t")(traj).numpy()
    assert len(total) == len(tv) == 3 + 2  # the second trace is one window shorter
    np.testing.assert_allclose(total, np.r_[expected, expected[:2]], rtol=1e-12)
    np.testing.assert_allclose(tv, np.r_[expected_tv, expected_tv[:2]], rtol=1e-12)
    # hand value of the first window's TV part: lambda_tv * sum_t ||g_t - g_{t-1}||_1 of the unit vectors
    w = states[bench.SETTLE_TICKS:bench.SETTLE_TICKS + length, g]
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    assert abs(tv[0] - 0.5 * np.abs(np.diff(w, axis=0)).sum()) < 1e-9
