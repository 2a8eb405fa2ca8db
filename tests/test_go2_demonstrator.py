"""Scripted Go2 demonstrator: kinematics, walking, parameter and command validation."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C
from dmpc.robots.go2.demonstrator import (
    LEGS_COM,
    BatchedDemonstrator,
    Demonstrator,
    Gains,
    leg_fk,
    leg_ik,
    leg_jacobian,
    level_rotation,
    run_episode,
    unprivileged,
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


# -- privileged inputs --------------------------------------------------------------------------------


def test_privileged_parameters_reach_the_demonstrator() -> None:
    env = Go2Env(randomization={"enabled": True})
    demo = Demonstrator(env.config)
    obs, info = env.reset(seed=4)
    demo.reset(0)
    demo.act(obs, info)
    p, plant = env.params, demo.plant
    assert plant is not None
    assert plant.mass == pytest.approx(C.TOTAL_MASS + p.added_mass)
    assert plant.friction == p.contact_friction != p.friction  # isaac_average: the contact value, not the sample
    np.testing.assert_allclose(plant.strength, p.motor_strength)
    trunk = C.TRUNK_MASS + p.added_mass
    legs = C.TOTAL_MASS - C.TRUNK_MASS
    com_trunk = (np.asarray(plant.com) * plant.mass - legs * np.asarray(LEGS_COM)) / trunk
    np.testing.assert_allclose(com_trunk - np.asarray(C.TRUNK_COM), p.com_offset, atol=1e-12)
    # the true whole-body CoM of the randomized model, at the nominal pose
    m, d = env.model, env.data
    d.qpos[:3], d.qpos[3:7], d.qpos[7:19] = 0.0, (1, 0, 0, 0), C.NOMINAL_Q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    np.testing.assert_allclose(d.subtree_com[env._trunk], plant.com, atol=2e-4)


@pytest.mark.parametrize(
    ("key", "value"),
    [("added_mass", 3.0), ("com_offset", np.array([0.15, -0.08, 0.0])), ("contact_friction", 0.5),
     ("motor_strength", np.full(12, 0.9))],
)
def test_each_privileged_parameter_changes_the_action(key: str, value: object) -> None:
    """The same state sequence (a push makes the friction limit bind), the nominal robot vs one changed
    parameter: the demonstrator acts differently."""
    env = Go2Env(command={"value": (0.7, 0.0, 0.0)}, push={"times_s": [0.2], "speed": 1.0, "direction": [0.0, 1.0]})
    obs, info = env.reset(seed=0)
    a = Demonstrator(env.config)
    b = Demonstrator(env.config)
    a.reset(0)
    b.reset(0)
    gap = 0.0
    for _ in range(30):
        changed = {**info, "domain": {**info["domain"], key: value}}
        act_a, act_b = a.act(obs, info), b.act(obs, changed)
        gap = max(gap, float(np.abs(act_a - act_b).max()))
        obs, *_, info = env.step(act_a)
    assert gap > 0.05


def test_batched_demonstrator_forwards_the_domain() -> None:
    vec = Go2VecEnv(2, randomization={"enabled": True})
    demos = BatchedDemonstrator(2, vec.config)
    obs, infos = vec.reset(seed=7)
    demos.reset(seeds=[0, 1])
    demos.act(obs, infos)
    for i, (env, demo) in enumerate(zip(vec.envs, demos.demos, strict=True)):
        assert demo.plant is not None and demo.plant.friction == env.params.contact_friction, i
        assert demo.plant.mass == pytest.approx(C.TOTAL_MASS + env.params.added_mass)
        np.testing.assert_allclose(demo.plant.strength, env.params.motor_strength)


def test_the_shipped_action_rate_limit_admits_the_demonstrators_gait() -> None:
    """constraints/action_rate.yaml bounds the per-step action change; the trot the prior learned from the
    demonstrator must fit it but for its rare swing spikes (a limit of 0.2 cut a third of it: no walking)."""
    from pathlib import Path

    import yaml

    import dmpc.conf

    spec = yaml.safe_load((Path(dmpc.conf.__file__).parent / "constraints" / "action_rate.yaml").read_text())
    delta = float(spec["params"]["delta"])
    env = Go2Env(command={"mode": "schedule", "schedule": [(4.0, 0.5, 0.0, 0.0)]}, episode_length_s=4.0)
    demo = Demonstrator(env.config)
    obs, info = env.reset(seed=0)
    demo.reset(env)
    actions = []
    for _ in range(150):
        actions.append(demo.act(obs, info))
        obs, _, terminated, _, info = env.step(actions[-1])
        assert not terminated
    steps = np.abs(np.diff(np.array(actions), axis=0))
    assert (steps > delta).mean() <= 0.01  # at most 1 % of joint-steps clipped
    assert (steps > 0.2).mean() >= 0.2  # the gait itself moves faster than the old limit allowed


def _bench_dr_episode(
    seed: int, command: tuple[float, float, float] = (-0.8, 0.0, 0.0), gains: Gains | None = None
) -> tuple[Go2Env, Demonstrator, np.ndarray, dict]:
    """A DR episode of benchmarks/bench_demonstrator.py's commands table (its seed and gait draw)."""
    env = Go2Env(randomization={"enabled": True}, episode_length_s=20.0)
    demo = Demonstrator(env.config, gains)
    obs, info = env.reset(seed=seed, options={"command": command})
    rng = np.random.default_rng(seed)
    demo.reset(seed, **Demonstrator.sample_params(rng) | {"base_height": float(rng.uniform(0.18, 0.30))})
    return env, demo, obs, info


def _first_fall(env: Go2Env, demo: Demonstrator, obs: np.ndarray, info: dict, steps: int) -> int | None:
    """The step of the episode's first (strict) fall within ``steps``, or None."""
    for step in range(steps):
        obs, _, terminated, _, info = env.step(demo.act(obs, info))
        if terminated:
            return step
    return None


def test_the_start_waits_until_a_front_heavy_robot_stands_on_four_feet() -> None:
    """Seed 3005 of the backward row: CoM 0.18 m forward, the drop lands on the front feet. The trot
    clock starts only once all four touch and the trunk is level (or at the 0.5 s cap), and the robot
    walks on; it fell at step 15 when the trot began after a fixed 0.06 s."""
    env, demo, obs, info = _bench_dr_episode(3005)
    assert env.params.com_offset[0] > 0.15
    ended = None
    for step in range(150):
        action = demo.act(obs, info)
        if ended is None and not demo.starting:  # ended on what this info showed
            ended = step
            assert step >= 25 or info["foot_contact"].all()  # 25 steps = the 0.5 s cap
        obs, _, terminated, _, info = env.step(action)
        assert not terminated, step
    assert ended is not None and ended > 3  # longer than the fixed 0.06 s (3 steps)


def test_without_privileged_contacts_the_start_is_the_fixed_drop() -> None:
    env, demo, obs, info = _bench_dr_episode(3005)
    starting = []
    for _ in range(6):
        obs, *_, info = env.step(demo.act(obs, unprivileged(info)))
        starting.append(demo.starting)
    assert starting == [True, True, True, False, False, False]  # 0.06 s at 50 Hz, then the trot


@pytest.mark.parametrize("hip_reach", [True, False])
def test_a_low_rear_hip_limits_its_feet_reach(hip_reach: bool) -> None:
    """Seed 50084 of the 0.5 m/s row with --seed 50000: CoM 0.15 m forward, +2.9 kg, friction 0.6. The
    trunk sags and pitches up, and a rear foot placed as far forward as the reference height allows
    folds its knee onto the ground (a strict fall at step 354 with the reach from h_ref); with each swing
    foot's reach capped by its hip's measured height it walks on."""
    env, demo, obs, info = _bench_dr_episode(50084, (0.5, 0.0, 0.0), Gains(hip_reach=hip_reach))
    fell = _first_fall(env, demo, obs, info, 450)
    assert (fell is None) == hip_reach, fell


@pytest.mark.parametrize("rear_min_height", [0.23, 0.0])
def test_a_rear_heavy_robot_does_not_trot_crouched(rear_min_height: float) -> None:
    """Seed 72 of the 0.5 m/s row: CoM 0.2 m back, base height 0.186 m drawn. Crouched, with the footholds
    shifted back under the CoM, the front legs fold and the head hits the ground (step 67); with the base
    height raised to 0.23 m it walks on."""
    env, demo, obs, info = _bench_dr_episode(72, (0.5, 0.0, 0.0), Gains(rear_min_height=rear_min_height))
    assert env.params.com_offset[0] < -0.15 and demo.params.base_height < 0.19
    fell = _first_fall(env, demo, obs, info, 150)
    assert (fell is None) == (rear_min_height > 0), fell
