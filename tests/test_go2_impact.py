"""The pendulum-impact balancing test: a real MuJoCo pendulum that strikes the Go2's trunk."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from dmpc.errors import DmpcError
from dmpc.robots.go2.env import Go2Env, ImpactConfig, pendulum_fall_time


def _strike(angle: float, side: str, seconds: float = 3.0, **kw: float) -> tuple[Go2Env, list[dict]]:
    env = Go2Env(impact={"angle_deg": angle, "side": side, "time_s": 1.5, **kw}, episode_length_s=seconds)
    env.reset(seed=0)
    infos = []
    for _ in range(int(seconds / env.config.control_dt)):
        *_, terminated, truncated, info = env.step(np.zeros(12))  # PD holds the nominal stand
        infos.append(info)
        if terminated or truncated:
            break
    return env, infos


@pytest.mark.parametrize("angle", [60.0, 90.0])
@pytest.mark.parametrize("side", ["left", "right"])
def test_strike_speed_matches_energy_conservation(angle: float, side: str) -> None:
    env, infos = _strike(angle, side)
    imp = env.config.impact
    # 1/2 m v^2 = m g L (1 - cos theta)
    expected = math.sqrt(2 * 9.81 * imp.length * (1 - math.cos(math.radians(angle))))
    assert imp.strike_speed == pytest.approx(expected)
    struck = [k for k, i in enumerate(infos) if i["impact_struck"]]
    assert struck, "the pendulum missed the trunk"
    first = struck[0]
    assert infos[first]["impact_strike_speed"] == pytest.approx(expected, rel=0.005)
    assert abs(infos[first]["time"] - imp.time_s) <= 0.03  # the strike comes at its lowest point, on time
    # the blow pushes the trunk away from the struck side (body-frame y: left is +)
    vy = [i["base_lin_vel"][1] for i in infos[first : first + 10]]
    push = min(vy) if side == "left" else max(vy)
    assert abs(push) > 0.3 and np.sign(push) == (-1.0 if side == "left" else 1.0)
    assert all(not i["impact_released"] for i in infos if i["time"] < imp.release_s - 0.02)


def test_harder_release_pushes_harder() -> None:
    peak = {}
    for angle in (60.0, 90.0):
        _, infos = _strike(angle, "left")
        peak[angle] = -min(i["base_lin_vel"][1] for i in infos)
    assert peak[90.0] > 1.2 * peak[60.0]


def test_pendulum_is_a_real_body_and_the_robot_state_is_unchanged() -> None:
    env = Go2Env(impact={"angle_deg": 60.0})
    m = env.model
    bob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "impact_bob")
    assert m.body_mass[bob] == pytest.approx(3.8)
    assert m.nq == 20 and m.nv == 19  # the robot's 19 / 18 plus the pendulum hinge
    _, info = env.reset(seed=0)
    assert info["state"].shape == (48,) and not info["impact_released"]
    assert math.isnan(info["impact_strike_speed"])
    # the bob collides with the robot only, and is no ground for the height ray or the fall tests
    geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "impact_bob")
    assert m.geom_group[geom] != 0 and m.geom_contype[geom] == 0 and m.geom_conaffinity[geom] == 1


def test_one_strike_per_episode_and_reset_rearms() -> None:
    env, infos = _strike(90.0, "right", seconds=4.0)
    geom = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "impact_bob")
    assert infos[-1]["impact_struck"] and env.model.geom_conaffinity[geom] == 0  # switched off after collide_s
    _, info = env.reset(seed=1)
    assert env.model.geom_conaffinity[geom] == 1 and not info["impact_struck"]


def test_fall_time_is_the_pendulum_quarter_period() -> None:
    assert pendulum_fall_time(1e-4, 1.2) == pytest.approx(0.5 * math.pi * math.sqrt(1.2 / 9.81), rel=1e-6)
    assert pendulum_fall_time(90.0, 1.0) == pytest.approx(1.8541 * math.sqrt(1.0 / 9.81), rel=1e-4)  # K(1/sqrt 2)
    assert ImpactConfig(angle_deg=60, time_s=2.0).release_s == pytest.approx(2.0 - pendulum_fall_time(60, 1.2))


@pytest.mark.parametrize(
    ("impact", "match"),
    [
        ({"mass": -1.0}, r"impact\.mass"),
        ({"mass": 0.0}, r"impact\.mass"),
        ({"angle_deg": 0.0}, r"impact\.angle_deg"),
        ({"angle_deg": 180.0}, r"impact\.angle_deg"),
        ({"angle_deg": -30.0}, r"impact\.angle_deg"),
        ({"length": -1.2}, r"impact\.length"),
        ({"side": "top"}, r"impact\.side"),
        ({"time_s": 0.2}, r"impact\.time_s: .*release"),
        ({"angel_deg": 60}, r"impact\.angel_deg: unknown key"),
    ],
)
def test_bad_impact_is_one_line_naming_the_key(impact: dict, match: str) -> None:
    with pytest.raises(DmpcError, match=match) as exc:
        Go2Env(impact=impact)
    assert "\n" not in str(exc.value)


def _strike_impulse(angle: float, side: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Integrate the bob-robot contact forces over the first touch, substep by substep.

    Returns (the impulse on the robot, the bob's momentum change over the touch, the bob's speed before
    it), world frame."""
    env = Go2Env(impact={"angle_deg": angle, "side": side, "time_s": 1.5}, episode_length_s=3.0)
    env.reset(seed=0)
    m, d = env.model, env.data
    bob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "impact_bob")
    geom = env._imp_geom
    rec: dict = {"impulse": np.zeros(3), "v0": None, "v1": None, "before": None, "touching": False}

    def bob_velocity() -> np.ndarray:
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, bob, vel, 0)  # at the bob's CoM, world frame
        return vel[3:]

    before, after = env._impact_before_substep, env._impact_after_substep

    def before_hook() -> None:
        before()
        rec["before"] = bob_velocity()

    def after_hook() -> None:
        after()
        if rec["v1"] is not None:
            return
        touching, f6 = False, np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            if geom in (c.geom1, c.geom2):
                mujoco.mj_contactForce(m, d, i, f6)
                f = c.frame.reshape(3, 3).T @ f6[:3]  # contact frame -> world: the force geom1 exerts on geom2
                rec["impulse"] += (f if c.geom1 == geom else -f) * m.opt.timestep
                touching = True
        if touching and not rec["touching"]:
            rec["touching"], rec["v0"] = True, rec["before"]
        elif rec["touching"] and not touching:
            rec["v1"] = bob_velocity()

    env._impact_before_substep, env._impact_after_substep = before_hook, after_hook  # type: ignore[method-assign]
    for _ in range(int(3.0 / env.config.control_dt)):
        *_, terminated, truncated, _ = env.step(np.zeros(12))
        if rec["v1"] is not None or terminated or truncated:
            break
    assert rec["v0"] is not None and rec["v1"] is not None, "the bob never touched, or never let go"
    return rec["impulse"], env.config.impact.mass * (rec["v1"] - rec["v0"]), float(np.linalg.norm(rec["v0"]))


@pytest.mark.parametrize(("angle", "side"), [(60.0, "left"), (90.0, "right")])
def test_the_strike_delivers_a_real_impulse(angle: float, side: str) -> None:
    """The contact forces on the robot, integrated over the touch, equal the lateral momentum the bob
    loses (Newton's third law through MuJoCo's solver) and are most of m v: a blow, not a graze."""
    impulse, dp_bob, v0 = _strike_impulse(angle, side)
    mass = ImpactConfig().mass
    assert v0 == pytest.approx(math.sqrt(2 * 9.81 * 1.2 * (1 - math.cos(math.radians(angle)))), rel=0.01)
    # the hinge swings the bob in the world y-z plane at the strike (the robot faces +x); y is the blow
    assert impulse[1] == pytest.approx(-dp_bob[1], rel=0.02)
    assert abs(impulse[1]) > 0.8 * mass * v0
    assert np.sign(impulse[1]) == (-1.0 if side == "left" else 1.0)  # away from the struck side
