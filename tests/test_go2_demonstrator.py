"""Scripted Go2 demonstrator: kinematics, walking, parameter and command validation."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C
from dmpc.robots.go2.demonstrator import (
    BatchedDemonstrator,
    Demonstrator,
    leg_fk,
    leg_ik,
    leg_jacobian,
    level_rotation,
    run_episode,
)
from dmpc.robots.go2.env import Go2Env, Go2VecEnv


def test_leg_ik_inverts_fk_and_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = C.NOMINAL_Q + rng.uniform(-0.3, 0.3, 12)
        np.testing.assert_allclose(leg_ik(leg_fk(q)), q, atol=1e-9)
        jac = leg_jacobian(q)
        eps = 1e-6
        for j in range(12):
            dq = np.zeros(12)
            dq[j] = eps
            num = (leg_fk(q + dq) - leg_fk(q - dq)) / (2 * eps)
            np.testing.assert_allclose(num[j // 3], jac[j // 3, :, j % 3], atol=1e-7)


def test_level_rotation_maps_gravity_down() -> None:
    g = np.array([0.2, -0.3, -0.93])
    rot = level_rotation(g)
    np.testing.assert_allclose(rot @ (g / np.linalg.norm(g)), [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)


def test_walks_forward_without_falling() -> None:
    env = Go2Env()
    demo = Demonstrator(env.config)
    r = run_episode(env, demo, (0.5, 0.0, 0.0), seconds=4.0, seed=0)
    assert not r["fell"]
    assert r["displacement"][0] > 1.0  # 0.5 m/s for 4 s, minus the start-up ramp
    assert abs(r["displacement"][1]) < 0.3
    assert 0.3 < r["mean_vel"][0] < 0.7


def test_walks_crouched_sideways_and_turning() -> None:
    env = Go2Env()
    demo = Demonstrator(env.config)
    r = run_episode(env, demo, (-0.5, 0.3, 0.8), seconds=4.0, seed=1, base_height=0.2, step_height=0.06)
    assert not r["fell"]
    assert abs(r["mean_height"] - 0.2) < 0.02
    assert r["mean_yaw_rate"] > 0.5


def test_follows_a_command_schedule_with_noise() -> None:
    sched = [(1.5, 0.8, 0.0, 0.0), (1.5, 0.5, 0.0, 1.0), (1.5, -0.8, 0.0, 0.0)]
    env = Go2Env(command={"mode": "schedule", "schedule": sched}, episode_length_s=4.5)
    demo = Demonstrator(env.config)
    obs, info = env.reset(seed=0)
    demo.reset(env, action_noise=0.05)
    vx = []
    for _ in range(225):
        obs, _, terminated, truncated, info = env.step(demo.act(obs, info))
        assert not terminated
        vx.append(info["base_lin_vel"][0])
    assert truncated
    assert np.mean(vx[50:75]) > 0.4 and np.mean(vx[200:]) < -0.3


def test_batched_helper_matches_single() -> None:
    vec = Go2VecEnv(2)
    demos = BatchedDemonstrator(2, vec.config)
    obs, infos = vec.reset(seed=3)
    demos.reset(seeds=[0, 1], params=[{}, {"base_height": 0.25}])
    for _ in range(50):
        obs, _, term, _, infos = vec.step(demos.act(obs, infos))
        assert not term.any()
    assert abs(infos["base_height"][1] - 0.25) < 0.03


def test_rejects_out_of_range_commands_and_params() -> None:
    env = Go2Env()
    demo = Demonstrator(env.config)
    obs, info = env.reset(seed=0, options={"command": (1.5, 0.0, 0.0)})
    with pytest.raises(DmpcError, match="command.vx"):
        demo.act(obs, info)
    with pytest.raises(DmpcError, match="demonstrator.base_height"):
        demo.reset(0, base_height=0.5)
    with pytest.raises(DmpcError, match="demonstrator.step_hieght"):
        demo.reset(0, step_hieght=0.05)
    with pytest.raises(DmpcError, match="command.yaw"):
        run_episode(env, demo, (0.0, 0.0, -2.0), seconds=0.1)


def test_sampled_params_are_accepted_and_actions_bounded() -> None:
    rng = np.random.default_rng(0)
    env = Go2Env()
    demo = Demonstrator(env.config)
    for _ in range(5):
        demo.reset(rng, **Demonstrator.sample_params(rng))
    obs, info = env.reset(seed=0)
    a = demo.act(obs, info)
    assert a.shape == (12,) and a.dtype == np.float32 and np.all(np.abs(a) <= env.config.action_clip)
