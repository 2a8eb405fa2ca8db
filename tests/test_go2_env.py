"""Go2 env tests, parametrized over the robot registry (MuJoCo Playground style)."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dmpc.robots
from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C
from dmpc.robots.go2 import randomization as R
from dmpc.robots.go2.env import Go2Config, Go2Env, Go2VecEnv, PushConfig
from dmpc.robots.go2.randomization import FRICTION_FLOOR, RandomizationConfig

ROBOTS = ["go2"]  # Go2-specific checks; tests/test_robots.py runs the generic ones over every robot


def _steps(env: Go2Env, n: int, action: np.ndarray | None = None) -> list[tuple]:
    out = []
    a = np.zeros(12, dtype=np.float32) if action is None else action
    for _ in range(n):
        out.append(env.step(a))
    return out


# -- generic, per registered robot -----------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_create_reset_step_shapes(robot: str) -> None:
    env = dmpc.robots.make(robot)
    layout = dmpc.robots.layout(robot)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
    assert info["state"].shape == (layout.state_dim,)
    assert info["action"].shape == (layout.action_dim,)
    rng = np.random.default_rng(0)
    for _ in range(25):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0.1 + rng.normal(0, 0.01, 12))
        assert obs.shape == env.observation_space.shape
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(info["state"])) and np.isfinite(reward)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
    assert not terminated


@pytest.mark.parametrize("robot", ROBOTS)
def test_check_env_passes(robot: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advisory warnings (unbounded obs box, unnormalized actions)
        check_env(dmpc.robots.make(robot))
        check_env(dmpc.robots.make(robot, randomization={"enabled": True}))


@pytest.mark.parametrize("robot", ROBOTS)
def test_layout_matches_info_state(robot: str) -> None:
    env = dmpc.robots.make(robot)
    layout = dmpc.robots.layout(robot)
    obs, info = env.reset(seed=1)
    obs, *_, info = env.step(np.full(12, 0.3, dtype=np.float32))
    state = info["state"]
    assert layout.state_dim == state.shape[0] and layout.action_dim == info["action"].shape[0]
    assert layout.dim == state.shape[0] + info["action"].shape[0]
    # zero latency: the observed blocks equal the state's
    np.testing.assert_allclose(obs[0:3], state[layout.slice("base_ang_vel")], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(obs[3:6], state[layout.slice("gravity")], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(obs[6:9], state[layout.slice("command")], atol=1e-6)
    np.testing.assert_allclose(obs[9:21], state[layout.slice("q")], atol=1e-5)
    np.testing.assert_allclose(obs[21:33], state[layout.slice("qdot")], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(obs[33:45], state[layout.slice("prev_action")], atol=1e-6)
    np.testing.assert_allclose(state[layout.slice("prev_action")], info["action"])
    np.testing.assert_allclose(state[layout.slice("base_lin_vel")], info["base_lin_vel"])
    if "observed_state" in info:  # what a planner conditions on: without latency, the state itself
        np.testing.assert_array_equal(info["observed_state"], state)


@pytest.mark.parametrize("robot", ROBOTS)
def test_vec_env_shapes_and_autoreset(robot: str) -> None:
    vec = dmpc.robots.make_vec(robot, 3, episode_length_s=0.1)
    obs, infos = vec.reset(seed=0)
    assert obs.shape == (3, C.OBS_DIM) and infos["state"].shape == (3, C.STATE_DIM)
    for _ in range(5):
        obs, rew, term, trunc, infos = vec.step(np.zeros((3, 12)))
    assert trunc.all() and not term.any() and infos["_final"].all()
    assert rew.shape == (3,) and infos["foot_pos"].shape == (3, 4, 3)
    assert np.all(infos["time"] == 0.0)  # already reset for the next episode
    with pytest.raises(DmpcError, match="actions"):
        vec.step(np.zeros((2, 12)))


def _assert_same(a: object, b: object, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
        return
    if isinstance(a, tuple):
        for j, (u, v) in enumerate(zip(a, b, strict=True)):
            _assert_same(u, v, f"{path}[{j}]")
        return
    x, y = np.asarray(a), np.asarray(b)
    assert x.dtype == y.dtype and x.shape == y.shape, (path, x.dtype, y.dtype, x.shape, y.shape)
    assert x.tobytes() == y.tobytes(), (path, x, y)  # bit for bit, signed zeros included


@pytest.mark.parametrize("cfg", [
    {"randomization": {"enabled": True}, "command": {"mode": "random"}, "push": {"times_s": [0.3], "speed": 0.8}},
    {"min_base_height": 0.0, "max_tilt": 3.14, "terminate_on_contact": False, "terrain": "rough"},
    {"impact": {"angle_deg": 60.0, "time_s": 0.6}, "fall_criterion": "base_contact"},
], ids=["dr-push-latency", "flailing-base-contact", "impact"])
def test_vec_env_equals_each_env_stepped_alone(cfg: dict) -> None:
    """Go2VecEnv steps its envs as one batch (step_envs): every output, info key and the autoreset equal
    those of the same envs stepped one by one, bit for bit -- through randomization, latency, pushes,
    falls, trunk contacts (their force) and the pendulum."""
    n, seed = 4, 3
    cfg = dict(cfg, episode_length_s=1.2)
    vec = Go2VecEnv(n, cfg, seed=seed)
    alone = [Go2Env(cfg) for _ in range(n)]
    obs, infos = vec.reset()
    for i, env in enumerate(alone):
        o, info = env.reset(seed=seed + i)
        _assert_same(obs[i], o)
        first = {k: {kk: vv[i] for kk, vv in v.items()} if k == "domain" else v[i] for k, v in infos.items()}
        _assert_same(first, info)
    rng = np.random.default_rng(0)
    contacts = resets = 0
    for t in range(80):
        actions = (0.2 if t % 40 < 25 else 4.0) * rng.standard_normal((n, 12))
        obs, rew, term, trunc, infos = vec.step(actions)
        for i, env in enumerate(alone):
            o, r, te, tr, info = env.step(actions[i])
            contacts += info["base_contact_force"] > 0
            if te or tr:
                _assert_same(infos["final_obs"][i], o)
                _assert_same(infos["final_state"][i], info["state"])
                o, info = env.reset()
                resets += 1
            _assert_same((obs[i], rew[i], term[i], trunc[i]), (o, np.float64(r), np.bool_(te), np.bool_(tr)))
            row = {k: {kk: vv[i] for kk, vv in v.items()} if k == "domain" else v[i]
                   for k, v in infos.items() if k not in ("final_obs", "final_state", "_final")}
            _assert_same(row, info, f"step {t} env {i}")
    assert resets > 0  # the autoreset path ran
    if cfg.get("terminate_on_contact") is False:
        assert contacts > 0  # and the trunk-contact force


def test_vec_env_domain_follows_an_env_reset_on_its_own() -> None:
    """Go2VecEnv keeps the stacked domain parameters between resets; an env reset directly (not by the
    autoreset) still reports its new episode's parameters in the next step's info."""
    vec = Go2VecEnv(3, {"randomization": {"enabled": True}}, seed=0)
    vec.reset()
    vec.step(np.zeros((3, 12)))
    vec.envs[1].reset(seed=99)
    *_, infos = vec.step(np.zeros((3, 12)))
    for k, v in vec.envs[1].params.as_dict().items():
        assert np.array_equal(infos["domain"][k][1], v), k
    assert infos["base_mass"][1] == vec.envs[1].model.body_mass[vec.envs[1]._trunk]


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_env_steps_its_own_physics(how: str) -> None:
    """A deep-copied or unpickled Go2Env continues the original's episode exactly and independently (the
    batched step keeps views of MjData's arrays; a copy must take them from its own data)."""
    import copy
    import pickle

    env = Go2Env(randomization={"enabled": True})
    env.reset(seed=0)
    _steps(env, 5)
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    action = np.full(12, 0.5)
    ours = [env.step(action)[0] for _ in range(10)]
    theirs = [twin.step(action)[0] for _ in range(10)]
    assert all(a.tobytes() == b.tobytes() for a, b in zip(ours, theirs, strict=True))
    assert env.data.time == twin.data.time and env.data is not twin.data


# -- Go2 specifics ---------------------------------------------------------------------------------


def test_model_matches_published_figures() -> None:
    env = Go2Env()
    m = env.model
    assert m.nq == 19 and m.nv == 18 and m.nu == 12
    assert abs(float(m.body_mass.sum()) - C.TOTAL_MASS) < 1e-6
    names = [m.joint(i).name for i in range(1, m.njnt)]
    assert tuple(names) == C.JOINT_NAMES
    np.testing.assert_allclose(m.jnt_range[1:], C.JOINT_RANGES)
    obs, info = env.reset(seed=0)
    for _ in range(50):
        obs, _, terminated, _, info = env.step(np.zeros(12))
    assert not terminated
    assert 0.27 <= info["base_height"] <= 0.30  # nominal stand under Kp = 40
    assert info["foot_contact"].all()
    assert np.all(np.abs(info["joint_torque"]) <= C.TORQUE_LIMITS + 1e-9)


def test_info_privileged_values() -> None:
    env = Go2Env()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.full(12, 0.5))
    assert info["foot_pos"].shape == (4, 3) and info["foot_contact"].dtype == bool
    assert info["mech_power"] >= 0.0 and info["joint_torque"].shape == (12,)
    np.testing.assert_allclose(info["command"], Go2Config().command.value)
    np.testing.assert_allclose(info["time"], 0.02)


def test_fall_terminates_upside_down() -> None:
    env = Go2Env()
    env.reset(seed=0)
    env.data.qpos[2] = 0.35
    env.data.qpos[3:7] = (0.0, 1.0, 0.0, 0.0)  # rolled by pi
    _, reward, terminated, truncated, _ = env.step(np.zeros(12))
    assert terminated and not truncated and reward == 0.0
    with pytest.raises(DmpcError, match="reset"):
        env.step(np.zeros(12))


def test_huge_push_knocks_it_over() -> None:
    env = Go2Env(push={"times_s": [0.1], "speed": 6.0, "direction": [0.0, 1.0]})
    env.reset(seed=0)
    terminated = False
    for _ in range(150):
        *_, terminated, _, _ = env.step(np.zeros(12))
        if terminated:
            break
    assert terminated


def test_push_changes_lateral_velocity_at_given_time() -> None:
    kw = {"command": {"value": (0.0, 0.0, 0.0)}}
    base, pushed = Go2Env(**kw), Go2Env(**kw, push={"times_s": [0.5], "speed": 1.0, "direction": [0, 1]})
    base.reset(seed=0)
    pushed.reset(seed=0)
    dvy, dvx = {}, {}
    for _ in range(30):
        i0 = base.step(np.zeros(12))[-1]
        i1 = pushed.step(np.zeros(12))[-1]
        t = round(i1["time"], 3)
        dvy[t] = i1["base_lin_vel"][1] - i0["base_lin_vel"][1]
        dvx[t] = i1["base_lin_vel"][0] - i0["base_lin_vel"][0]
    assert all(abs(dvy[t]) < 1e-9 for t in dvy if t <= 0.5)  # identical up to the push time
    # the step starting at t = 0.5 s carries the +1 m/s leftward push (minus contact losses)
    assert dvy[0.52] > 0.6 and abs(dvx[0.52]) < 0.2
    assert dvy[0.6] > 0.2  # and it persists for a while


def test_push_config_validation() -> None:
    with pytest.raises(DmpcError, match="push.direction"):
        PushConfig(direction=(0.0, 0.0))
    with pytest.raises(DmpcError, match="push.speed"):
        Go2Env(push={"speed": -1.0})


def test_scheduled_command_switches_at_the_right_time() -> None:
    sched = [(0.5, 0.3, 0.0, 0.0), (0.5, 0.0, 0.2, 0.0), (1.0, -0.3, 0.0, 0.5)]
    env = Go2Env(command={"mode": "schedule", "schedule": sched})
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs[6:9], [0.3, 0.0, 0.0])
    seen = {}
    for _ in range(60):
        obs, *_, info = env.step(np.zeros(12))
        seen[round(info["time"], 2)] = obs[6:9].copy()
    np.testing.assert_allclose(seen[0.48], [0.3, 0.0, 0.0])
    np.testing.assert_allclose(seen[0.5], [0.0, 0.2, 0.0], atol=1e-7)
    np.testing.assert_allclose(seen[0.98], [0.0, 0.2, 0.0], atol=1e-7)
    np.testing.assert_allclose(seen[1.0], [-0.3, 0.0, 0.5], atol=1e-7)
    np.testing.assert_allclose(seen[1.2], [-0.3, 0.0, 0.5], atol=1e-7)  # last segment is held


def test_random_and_fixed_commands() -> None:
    env = Go2Env(command={"mode": "random", "vx": (0.2, 0.4), "vy": (0.0, 0.0), "yaw": (-0.1, 0.1)})
    cmds = np.array([env.reset(seed=s)[0][6:9] for s in range(20)])
    assert np.all((cmds[:, 0] >= 0.2) & (cmds[:, 0] <= 0.4)) and np.all(cmds[:, 1] == 0.0)
    assert np.ptp(cmds[:, 0]) > 0.05
    obs, _ = env.reset(seed=0, options={"command": (0.1, 0.2, 0.3)})
    np.testing.assert_allclose(obs[6:9], [0.1, 0.2, 0.3], atol=1e-7)
    env.set_command(-0.5)
    obs, *_ = env.step(np.zeros(12))
    np.testing.assert_allclose(obs[6:9], [-0.5, 0.0, 0.0])
    with pytest.raises(DmpcError, match="command.mode"):
        Go2Env(command={"mode": "sometimes"})
    with pytest.raises(DmpcError, match="reset options"):
        env.reset(options={"comand": (0, 0, 0)})


def test_latency_buffer_delays_observation() -> None:
    # 20 ms latency = 4 substeps of 5 ms = exactly one control step
    env = Go2Env(latency_s=0.02)
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    prev = info
    for _ in range(10):
        obs, *_, info = env.step(rng.normal(0.0, 0.5, 12))
        np.testing.assert_allclose(obs[9:21], prev["state"][12:24], atol=1e-6)  # q one step late
        np.testing.assert_allclose(obs[21:33], prev["state"][24:36], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(obs[6:9], info["state"][9:12])  # command is not delayed
        np.testing.assert_allclose(obs[33:45], info["state"][36:48], atol=1e-6)  # nor the previous action
        assert np.abs(obs[9:21] - info["state"][12:24]).max() > 1e-5  # and it really differs from now
        # the planner's view: every measured block one control step late, command and previous action now
        seen = info["observed_state"]
        np.testing.assert_allclose(seen[:9], prev["state"][:9], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(seen[12:36], prev["state"][12:36], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(seen[9:12], info["state"][9:12])
        np.testing.assert_array_equal(seen[36:48], info["state"][36:48])
        np.testing.assert_allclose(seen[3:9], obs[0:6], rtol=1e-5, atol=1e-5)  # the observation's blocks
        np.testing.assert_allclose(seen[12:24], obs[9:21], atol=1e-6)
        prev = info


def test_randomization_samples_lie_in_ranges() -> None:
    cfg = RandomizationConfig(enabled=True)
    rng = np.random.default_rng(0)
    draws = [R.sample(cfg, rng) for _ in range(300)]
    mass = np.array([d.added_mass for d in draws])
    com = np.array([d.com_offset for d in draws])
    fric = np.array([d.friction for d in draws])
    init = np.array([d.init_joint_scale for d in draws])
    strength = np.array([d.motor_strength for d in draws])
    lat = np.array([d.latency_s for d in draws])
    assert mass.min() >= 1.0 and mass.max() <= 3.0
    assert np.all(np.abs(com) <= np.array([0.2, 0.1, 0.05]))
    contact = np.array([d.contact_friction for d in draws])
    assert fric.min() >= 0.0 and fric.max() <= 2.0 and fric.min() < FRICTION_FLOOR  # isaac_average: no floor
    np.testing.assert_allclose(contact, (fric + 1.0) / 2.0)
    assert init.min() >= 0.5 and init.max() <= 1.5 and init.shape == (300, 12)
    assert strength.min() >= 0.9 and strength.max() <= 1.1
    assert lat.min() >= 0.005 and lat.max() <= 0.045
    for arr in (mass, com[:, 0], fric, lat):  # really random, not constant
        assert np.ptp(arr) > 0.3 * (arr.max() - arr.min() + 1e-12)
    off = R.sample(RandomizationConfig(enabled=False), rng)
    assert off.added_mass == 0.0 and off.friction == 1.0 and off.contact_friction == 1.0 and off.latency_s == 0.0


def test_randomization_is_applied_to_the_model() -> None:
    env = Go2Env(randomization={"enabled": True})
    trunk = env._trunk
    for seed in range(3):
        _, info = env.reset(seed=seed)
        p = env.params
        m = env.model
        assert abs(m.body_mass[trunk] - (6.921 + p.added_mass)) < 1e-9
        np.testing.assert_allclose(m.body_ipos[trunk], env._nominal_model.body_ipos + p.com_offset)
        robot = m.geom_group == 1
        assert np.all(m.geom_friction[robot, 0] == p.contact_friction)
        assert np.all(m.geom_friction[m.geom_group == 0, 0] == 1.0)  # the ground's material
        expected_q = np.clip(C.NOMINAL_Q * p.init_joint_scale, C.JOINT_LOWER, C.JOINT_UPPER)
        np.testing.assert_allclose(info["state"][12:24], expected_q, atol=1e-9)
        assert env._delay == round(p.latency_s / env.config.sim_dt)
        assert info["domain"]["friction"] == p.friction


def test_inverted_or_empty_ranges_are_refused() -> None:
    for key in ("added_mass", "com_x", "com_y", "com_z", "friction", "init_joint_scale", "motor_strength", "latency"):
        with pytest.raises(DmpcError, match=f"randomization.{key}"):
            RandomizationConfig(**{key: (0.9, 0.1)})
        with pytest.raises(DmpcError, match=f"randomization.{key}"):
            Go2Env(randomization={key: []})
    with pytest.raises(DmpcError, match="randomization.latency"):
        Go2Env(randomization={"latency": (0.02, 0.01)})
    with pytest.raises(DmpcError, match="command.vx"):
        Go2Env(command={"vx": (1.0, -1.0)})
    with pytest.raises(DmpcError, match="randomization.frictoin: unknown key"):
        Go2Env(randomization={"frictoin": (0.0, 1.0)})
    with pytest.raises(DmpcError, match="kpp: unknown key"):
        Go2Config(kpp=3)
    with pytest.raises(DmpcError, match="sim_dt"):
        Go2Config(sim_dt=0.003)


def test_friction_guard() -> None:
    eff = {"enabled": True, "friction_model": "effective"}
    cfg = RandomizationConfig(**eff, friction=(0.0, 0.0 + FRICTION_FLOOR))
    rng = np.random.default_rng(0)
    assert all(R.sample(cfg, rng).friction == FRICTION_FLOOR for _ in range(20))
    cfg = RandomizationConfig(**eff, friction=(0.0, 0.2))
    assert min(R.sample(cfg, rng).friction for _ in range(200)) >= FRICTION_FLOOR
    with pytest.raises(DmpcError, match="randomization.friction.*floor"):
        RandomizationConfig(friction_model="effective", friction=(0.0, 0.01))
    RandomizationConfig(friction=(0.0, 0.01))  # isaac_average: the robot material may be 0 (contact 0.5)
    with pytest.raises(DmpcError, match="friction"):
        Go2Config(friction=0.0)


@pytest.mark.parametrize("terrain", ["slope", "rough"])
def test_terrains_build_and_measure_height_above_ground(terrain: str) -> None:
    env = Go2Env(terrain=terrain)
    _, info = env.reset(seed=0)
    assert env.model.ngeom > Go2Env().model.ngeom
    assert 0.25 < info["base_height"] < 0.35
    env.data.qpos[0] = 3.5 if terrain == "slope" else 5.0  # over the ramp / the bumps
    above = env._ground_height(np.array([env.data.qpos[0], 0.0, 2.0]))
    assert above > (0.2 if terrain == "slope" else 0.0)


def test_gymnasium_registration() -> None:
    import dmpc.robots.go2  # noqa: F401

    env = gymnasium.make("dmpc/Go2-v0", terrain="slope")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (45,)
    assert env.unwrapped.config.terrain == "slope"
    env.close()


def test_the_gym_id_is_registered_when_gymnasium_is_imported_after_the_robot() -> None:
    """In a fresh interpreter: the Go2 package first, gymnasium second (it once registered only the other way)."""
    import os
    import subprocess
    import sys

    code = ("import sys\nimport dmpc.robots.go2\nassert 'gymnasium' in sys.modules\n"
            "import gymnasium\nprint('dmpc/Go2-v0' in gymnasium.registry, 'mujoco' in sys.modules)\n")
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "False"]  # registered, and no MuJoCo imported for it


def test_a_planner_in_the_loop_sees_the_delayed_state() -> None:
    """Under latency the closed loop hands a policy ``info["observed_state"]``, and records both views."""
    from dmpc.apps.rollout import rollout

    class Recorder:
        def __init__(self) -> None:
            self.given: list[np.ndarray] = []
            self.rng = np.random.default_rng(0)

        def reset(self, states: np.ndarray, observations: list, infos: list) -> None:
            self.given.append(states.copy())

        def act(self, states: np.ndarray, observations: list, infos: list) -> np.ndarray:
            self.given.append(states.copy())
            return self.rng.normal(0.0, 0.5, (len(states), 12))

    env = Go2Env(latency_s=0.02)  # one control step late
    policy = Recorder()
    ep = rollout([env], policy, 6, seeds=[0], state_dim=48).episodes[0]
    seen, true = np.stack(ep.seen), np.stack(ep.states)
    np.testing.assert_array_equal(np.stack(policy.given)[1:, 0], seen[: len(policy.given) - 1])
    np.testing.assert_allclose(seen[2:, 12:24], true[1:-1, 12:24], atol=1e-12)  # q one step late
    assert np.abs(seen[2:, 12:24] - true[2:, 12:24]).max() > 1e-5


def test_the_closed_loop_batches_the_envs_of_a_tick_with_the_same_result() -> None:
    """dmpc.apps.rollout steps Go2 envs through Go2Env.step_many (one batch per tick): the recorded
    episodes equal a rollout of the same envs behind a wrapper without step_many, byte for byte, also
    when envs fall at different ticks; a subclass that overrides step is stepped through its step."""
    from dmpc.apps.rollout import rollout

    class Noise:
        def __init__(self) -> None:
            self.rng = np.random.default_rng(1)

        def reset(self, states: np.ndarray, observations: list, infos: list) -> None:
            return None

        def act(self, states: np.ndarray, observations: list, infos: list) -> np.ndarray:
            return self.rng.normal(0.0, 1.5, (len(states), 12))  # some envs fall, at different ticks

    class OneByOne:  # no step_many: the rollout steps it alone
        def __init__(self, env: Go2Env) -> None:
            self.env = env

        def step(self, action: np.ndarray) -> tuple:
            return self.env.step(action)

        def __getattr__(self, name: str) -> object:
            return getattr(self.env, name)

    cfg = {"randomization": {"enabled": True}, "episode_length_s": 2.0}
    runs = [rollout(envs, Noise(), 100, seeds=[0, 1, 2, 3], state_dim=48, label_keys=("foot_contact",))
            for envs in ([Go2Env(cfg) for _ in range(4)], [OneByOne(Go2Env(cfg)) for _ in range(4)])]
    lengths = [ep.length for ep in runs[0].episodes]
    assert len(set(lengths)) > 1 and runs[0].falls > 0  # envs left the batch at different ticks
    for a, b in zip(runs[0].episodes, runs[1].episodes, strict=True):
        assert a.length == b.length and a.terminated == b.terminated
        for name in ("states", "seen", "actions", "applied", "observations", "commands"):
            assert np.stack(getattr(a, name)).tobytes() == np.stack(getattr(b, name)).tobytes(), name
        assert np.array(a.rewards).tobytes() == np.array(b.rewards).tobytes()
        assert np.stack(a.labels["foot_contact"]).tobytes() == np.stack(b.labels["foot_contact"]).tobytes()

    class Doubled(Go2Env):
        def step(self, action: np.ndarray) -> tuple:
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, 2.0 * reward, terminated, truncated, info

    plain, doubled = (rollout([cls() for _ in range(2)], Noise(), 5, seeds=[0, 1]) for cls in (Go2Env, Doubled))
    for a, b in zip(plain.episodes, doubled.episodes, strict=True):
        assert np.allclose(2.0 * np.array(a.rewards), b.rewards)
