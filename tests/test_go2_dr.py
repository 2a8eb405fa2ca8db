"""Go2 domain-randomization semantics (friction models, physical-range checks) and the two fall criteria."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C
from dmpc.robots.go2.env import Go2Env
from dmpc.robots.go2.randomization import RandomizationConfig

ONLY_FRICTION = {"enabled": True, "added_mass": None, "com_x": None, "com_y": None, "com_z": None,
                 "init_joint_scale": None, "motor_strength": None, "latency": None}


def _contact_frictions(env: Go2Env) -> tuple[np.ndarray, np.ndarray]:
    """Sliding friction MuJoCo uses in each foot-ground contact after a short stand, and those feet's geoms."""
    for _ in range(10):
        env.step(np.zeros(12))
    d = env.data
    geoms = d.contact.geom[: d.ncon]
    feet = np.isin(geoms, env._foot_geoms).any(axis=1)
    assert feet.sum() >= 3
    return d.contact.friction[: d.ncon][feet, 0], geoms[feet]


@pytest.mark.parametrize("ground", [1.0, 0.8])
def test_isaac_average_writes_the_physx_average(ground: float) -> None:
    env = Go2Env(friction=ground, randomization=ONLY_FRICTION)
    m = env.model
    robot, floor = m.geom_group == 1, m.geom_group == 0
    assert np.all(m.geom_priority[robot] > m.geom_priority[floor].max())  # robot geoms decide the contact
    samples = []
    for seed in range(4):
        env.reset(seed=seed)
        f = env.params.friction
        samples.append(f)
        expected = 0.5 * (f + ground)
        assert env.params.contact_friction == pytest.approx(expected)
        np.testing.assert_allclose(m.geom_friction[robot, 0], expected)
        np.testing.assert_allclose(m.geom_friction[floor, 0], ground)
        used, _ = _contact_frictions(env)
        np.testing.assert_allclose(used, expected, rtol=1e-12)  # what MuJoCo really applies
    assert min(samples) >= 0.0 and max(samples) <= 2.0 and np.ptp(samples) > 0.3


def test_isaac_average_constant_sample_zero_gives_half_the_ground() -> None:
    env = Go2Env(randomization={**ONLY_FRICTION, "friction": (0.0, 0.0)})
    _, info = env.reset(seed=0)
    assert info["domain"]["friction"] == 0.0 and info["domain"]["ground_friction"] == 1.0
    assert info["domain"]["contact_friction"] == 0.5
    used, _ = _contact_frictions(env)
    np.testing.assert_allclose(used, 0.5)


def test_effective_model_uses_the_sample_itself() -> None:
    env = Go2Env(randomization={**ONLY_FRICTION, "friction_model": "effective", "friction": (0.0, 2.0)})
    lows = []
    for seed in range(4):
        _, info = env.reset(seed=seed)
        f = env.params.friction
        lows.append(f)
        assert env.params.contact_friction == f == info["domain"]["contact_friction"]
        np.testing.assert_allclose(env.model.geom_friction[env.model.geom_group == 1, 0], f)
        used, _ = _contact_frictions(env)
        np.testing.assert_allclose(used, f, rtol=1e-12)
    assert min(lows) >= 0.05


def test_nominal_friction_without_randomization() -> None:
    env = Go2Env(friction=0.7)
    env.reset(seed=0)
    used, _ = _contact_frictions(env)
    np.testing.assert_allclose(used, 0.7)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"friction_model": "physx"}, r"randomization\.friction_model: unknown friction model 'physx'; "
                                      r"choices: isaac_average, effective"),
        ({"friction": (-0.1, 1.0)}, r"randomization\.friction: negative friction"),
        ({"friction_model": "effective", "friction": (-0.5, 1.0)}, r"randomization\.friction: negative"),
        ({"added_mass": (-7.0, 1.0)}, r"randomization\.added_mass: .*trunk mass"),
        ({"added_mass": (-C.TRUNK_MASS, 0.0)}, r"randomization\.added_mass"),
        ({"com_x": (-0.2, 0.35)}, r"randomization\.com_x: .*outside the trunk"),
        ({"com_y": (-0.2, 0.0)}, r"randomization\.com_y: .*outside the trunk"),
        ({"com_z": (0.0, 0.08)}, r"randomization\.com_z: .*outside the trunk"),
    ],
)
def test_physically_meaningless_ranges_are_refused(override: dict, match: str) -> None:
    with pytest.raises(DmpcError, match=match) as exc:
        Go2Env(randomization=override)
    assert "\n" not in str(exc.value)


def test_paper_ranges_are_accepted() -> None:
    cfg = RandomizationConfig(enabled=True)
    assert cfg.friction_model == "isaac_average" and cfg.friction == (0.0, 2.0)
    assert (cfg.com_x, cfg.com_y, cfg.com_z) == ((-0.2, 0.2), (-0.1, 0.1), (-0.05, 0.05))
    RandomizationConfig(added_mass=(-6.9, 3.0))  # still leaves 0.021 kg


def test_trunk_envelope_matches_the_model() -> None:
    """TRUNK_ENVELOPE is the bounding box (trunk frame) of the trunk, head and hip geoms at zero joint angles."""
    env = Go2Env()
    m, d = env.model, env.data
    d.qpos[:] = 0.0
    d.qpos[3] = 1.0
    mujoco.mj_kinematics(m, d)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in range(m.ngeom):
        name = m.body(int(m.geom_bodyid[g])).name
        if name == "trunk" or name.endswith("_hip"):
            c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)
            pts = d.geom_xpos[g] + (c + corners * h) @ d.geom_xmat[g].reshape(3, 3).T
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    np.testing.assert_allclose(lo, C.TRUNK_ENVELOPE[0], atol=1e-4)
    np.testing.assert_allclose(hi, C.TRUNK_ENVELOPE[1], atol=1e-4)
    np.testing.assert_allclose(m.body_ipos[env._trunk], C.TRUNK_COM)
    assert m.body_mass[env._trunk] == pytest.approx(C.TRUNK_MASS)


def test_cli_refuses_a_bad_friction_model_in_one_line(tmp_path: Path) -> None:
    for env_arg, key in (("randomization.friction_model=physx", "randomization.friction_model"),
                         ("randomization.com_y=[-0.3,0.1]", "randomization.com_y")):
        out = subprocess.run([sys.executable, "-m", "dmpc", "collect", "--out", str(tmp_path / "x.h5"), "--episodes",
                              "1", "--no-progress", "--env", env_arg], capture_output=True, text=True, timeout=120)
        assert out.returncode == 2, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and key in out.stderr and "Traceback" not in out.stderr


# -- fall criteria -----------------------------------------------------------------------------------


def _stage(env: Go2Env, z: float, quat: tuple[float, float, float, float]) -> dict:
    env.reset(seed=0)
    env.data.qpos[2] = z
    env.data.qpos[3:7] = quat
    env.data.qvel[:] = 0.0
    mujoco.mj_forward(env.model, env.data)
    return env.step(np.zeros(12))[-1]


def test_base_contact_on_a_staged_trunk_landing() -> None:
    """Upside down with the trunk's top resting on the floor: the ground carries the robot through the
    trunk body, so base_contact fires with about the robot's weight."""
    env = Go2Env(fall_criterion="base_contact")
    info = _stage(env, C.TRUNK_ENVELOPE[1][2] - 0.055, (0.0, 1.0, 0.0, 0.0))  # rolled by pi, top of the trunk down
    terminated = False
    for _ in range(5):  # not terminated yet if the first step found no contact; it must come within a few
        if info["base_contact"]:
            break
        *_, terminated, _, info = env.step(np.zeros(12))
    assert info["base_contact"] and info["fall_base_contact"] and info["fall_strict"]
    weight = C.TOTAL_MASS * 9.81
    assert 0.3 * weight < info["base_contact_force"] < 3.0 * weight


def test_base_contact_force_at_rest_is_the_weight() -> None:
    env = Go2Env(fall_criterion="strict", terminate_on_contact=False, min_base_height=0.0, max_tilt=np.pi)
    info = _stage(env, 0.06, (0.0, 1.0, 0.0, 0.0))
    forces = []
    for _ in range(50):
        *_, terminated, _, info = env.step(np.zeros(12))
        assert not terminated or info["fall_strict"]
        forces.append(info["base_contact_force"])
    # legs up: the ground carries the robot through the trunk body (and a little through the rear hips)
    weight = C.TOTAL_MASS * 9.81
    assert 0.8 * weight < np.mean(forces[-10:]) < 1.01 * weight
    assert info["base_contact"]


def test_strict_fall_without_base_contact() -> None:
    """Tilted 1.2 rad high in the air: a strict fall (tilt > 1 rad) but no base contact and roll < 3 rad."""
    quat = (np.cos(0.6), np.sin(0.6), 0.0, 0.0)
    strict_env = Go2Env()
    info = _stage(strict_env, 1.0, quat)
    assert info["fall_strict"] and not info["base_contact"] and not info["fall_base_contact"]
    assert strict_env._needs_reset  # the strict criterion (the default) terminated the episode
    loose = Go2Env(fall_criterion="base_contact")
    info = _stage(loose, 1.0, quat)
    assert info["fall_strict"] and not loose._needs_reset  # goes on after a strict fall


def test_upside_down_in_the_air_is_a_base_contact_fall() -> None:
    env = Go2Env(fall_criterion="base_contact")
    info = _stage(env, 1.5, (0.0, 1.0, 0.0, 0.0))
    assert not info["base_contact"] and info["fall_base_contact"] and env._needs_reset


def test_thigh_contact_is_strict_only() -> None:
    """A thigh pressed onto the floor (robot lying on its side, trunk clear): strict yes, base contact no."""
    env = Go2Env(fall_criterion="base_contact")
    env.reset(seed=0)
    m, d = env.model, env.data
    d.qpos[3:7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # rolled 90 deg onto its left side
    d.qpos[7:19] = 0.0
    d.qpos[7 + 3] = 0.0  # FL hip straight: the left thigh lies along the body side
    mujoco.mj_kinematics(m, d)
    thigh = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "FL_thigh")
    # lower the robot so the left thigh's lowest point just penetrates the floor; trunk stays above it
    lowest_thigh = d.geom_xpos[thigh][2] - 0.0175
    d.qpos[2] -= lowest_thigh + 0.002
    mujoco.mj_forward(m, d)
    info = env.step(np.zeros(12))[-1]
    assert info["fall_strict"]
    assert not info["base_contact"] and not info["fall_base_contact"]


def test_nominal_stand_is_no_fall_either_way() -> None:
    env = Go2Env(fall_criterion="base_contact")
    env.reset(seed=0)
    for _ in range(50):
        info = env.step(np.zeros(12))[-1]
        assert not info["fall_strict"] and not info["fall_base_contact"] and not info["base_contact"]
        assert info["base_contact_force"] == 0.0
    assert info["base_mass"] == pytest.approx(C.TRUNK_MASS)


def test_bad_fall_criterion_lists_the_choices() -> None:
    with pytest.raises(DmpcError, match="fall_criterion: .*'strict' or 'base_contact'"):
        Go2Env(fall_criterion="tilt")


def test_run_metrics_count_falls_both_ways() -> None:
    """The run summary's Go2 metrics: a nominal stand, a strict-only fall (tilted in the air) and a fall
    under both criteria (upside down) -> 1/3 of episodes without a strict fall, 2/3 without a base-contact one."""
    from dmpc.robots.go2.metrics import Go2Metrics

    metrics = Go2Metrics(0.02)
    stand = Go2Env(fall_criterion="base_contact")
    metrics.start(0, stand.reset(seed=0)[1])
    for _ in range(5):
        row = metrics.step(0, stand.step(np.zeros(12))[-1])
        assert row[-2:] == [0, 0]
    for key, (z, quat) in enumerate([(1.0, (np.cos(0.6), np.sin(0.6), 0.0, 0.0)), (1.5, (0.0, 1.0, 0.0, 0.0))], 1):
        env = Go2Env(fall_criterion="base_contact")
        metrics.start(key, env.reset(seed=0)[1])
        info = _stage(env, z, quat)
        assert metrics.step(key, info)[-2:] == [1, 0]  # strict fall; no trunk contact in the air
    summary = metrics.summary()
    assert summary["no_fall_strict"] == pytest.approx(1 / 3)
    assert summary["no_fall_base_contact"] == pytest.approx(2 / 3)
    assert set(summary) >= set(Go2Metrics.labels)
