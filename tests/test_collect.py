"""`dmpc collect` core: parallel collection, resume, interrupts and kills, refusals, the Go2 recipe.

Most tests use a stand-in gymnasium env (the MuJoCo puck of ``tests/puck.py``, on two slide joints)
through :class:`~dmpc.robots.recipes.ScriptedRecipe`; the Go2 tests run the real robot and demonstrator.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium
import mujoco
import numpy as np
import pytest
from puck import puck_xml

from dmpc.apps.collect import CollectOptions, collect
from dmpc.cli.collect import add_collect_arguments, options_from_args
from dmpc.errors import DmpcError
from dmpc.io.dataset import Dataset
from dmpc.layout import Field, Layout
from dmpc.robots.go2.recipe import Go2Recipe
from dmpc.robots.recipes import ScriptedRecipe as GymRecipe

TESTS = Path(__file__).resolve().parent

PUCK_XML = puck_xml(damping=0.5, gear=1.0)
PUCK_LAYOUT = Layout((Field("pos", 2), Field("vel", 2), Field("force", 2, "action", ("x", "y"))))


class PuckEnv(gymnasium.Env):
    """2-D puck: obs = info['state'] = [x, y, vx, vy]; 50 Hz control, 2 physics substeps."""

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(PUCK_XML)
        self.data = mujoco.MjData(self.model)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.dt = 0.02

    def _out(self, action: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        state = np.concatenate([self.data.qpos, self.data.qvel])
        info = {"state": state, "action": action, "speed": float(np.linalg.norm(self.data.qvel))}
        return state.astype(np.float32), info

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.np_random.uniform(-1.0, 1.0, 2)
        mujoco.mj_forward(self.model, self.data)
        return self._out(np.zeros(2))

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.data.ctrl[:] = a
        mujoco.mj_step(self.model, self.data, nstep=2)
        obs, info = self._out(a)
        return obs, -float(np.linalg.norm(self.data.qpos)), False, False, info


def make_puck(spec: dict[str, Any]) -> PuckEnv:
    return PuckEnv()


def make_pd_policy(env: PuckEnv, spec: dict[str, Any]) -> Any:
    rng = np.random.default_rng(spec["env_seed"] + 1)

    def policy(obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return -2.0 * obs[:2] - 0.5 * obs[2:] + 0.1 * rng.normal(size=2)

    return policy


def make_failing_policy(env: PuckEnv, spec: dict[str, Any]) -> Any:
    if spec["index"] == 2:
        raise DmpcError("policy: spec 2 asks for the impossible")
    return make_pd_policy(env, spec)


def puck_recipe() -> GymRecipe:
    return GymRecipe(make_puck, make_pd_policy, PUCK_LAYOUT, dt=0.02, name="puck", label_keys=("speed",),
                     env_config={"xml": "puck", "substeps": 2})


def run(path: Path, episodes: int, **kw: Any) -> Any:
    kw.setdefault("seconds", 1.0)
    kw.setdefault("progress", False)
    return collect(path, episodes, recipe=puck_recipe(), **kw)


def all_rows(ds: Dataset) -> list[np.ndarray]:
    return [ds.episode(i)["rows"] for i in range(len(ds))]


# ----------------------------------------------------------------------------------------------


def test_short_parallel_collection_is_readable(tmp_path: Path) -> None:
    path = tmp_path / "puck.h5"
    result = run(path, 3, workers=2, seed=7)
    assert (result.episodes, result.written, result.skipped, result.steps) == (3, 3, 0, 150)
    ds = Dataset(path)
    assert len(ds) == 3 and ds.layout == PUCK_LAYOUT and ds.spec_indices == [0, 1, 2]
    assert ds.env_config == {"control_dt": 0.02, "xml": "puck", "substeps": 2}
    assert ds.meta["collect"]["seed"] == 7 and ds.meta["collect"]["recipe"] == "puck"
    ep = ds.episode(0)
    assert ep["observations"].shape == (51, 4) and ep["state"].shape == (51, 4)
    assert ep["actions"].shape == (50, 2) and ep["action"].shape == (50, 2) and ep["rewards"].shape == (50,)
    assert ep["labels"]["speed"].shape == (51,)
    assert ep["truncations"][-1] and not ep["terminations"].any()
    np.testing.assert_allclose(ep["action"], np.clip(ep["actions"], -1, 1), rtol=1e-6)
    assert ds.windows(10).shape == (3 * 41, 10, 6)
    # the same specs in one process give the same data
    run(tmp_path / "inline.h5", 3, workers=1, seed=7)
    for a, b in zip(all_rows(ds), all_rows(Dataset(tmp_path / "inline.h5")), strict=True):
        np.testing.assert_array_equal(a, b)


def test_resume_continues_and_keeps_what_is_there(tmp_path: Path) -> None:
    path = tmp_path / "puck.h5"
    run(path, 2, seed=3)
    first = all_rows(Dataset(path))
    result = run(path, 4, seed=3, workers=2, resume=True)
    assert (result.written, result.skipped, result.episodes) == (2, 2, 4)
    ds = Dataset(path)
    assert ds.spec_indices == [0, 1, 2, 3]
    for a, b in zip(first, all_rows(ds)[:2], strict=True):
        np.testing.assert_array_equal(a, b)
    run(tmp_path / "fresh.h5", 4, seed=3)
    for a, b in zip(all_rows(ds), all_rows(Dataset(tmp_path / "fresh.h5")), strict=True):
        np.testing.assert_array_equal(a, b)  # resumed == collected in one go
    again = run(path, 3, seed=3, resume=True)  # already complete: nothing to do
    assert (again.written, again.episodes) == (0, 4)


def test_resume_drops_a_half_written_episode(tmp_path: Path) -> None:
    import h5py

    path = tmp_path / "puck.h5"
    run(path, 2)
    with h5py.File(path, "a") as f:
        f["episodes"].create_group("ep_000002").create_dataset("state", data=np.zeros((3, 4)))
    assert len(Dataset(path)) == 2
    result = run(path, 3, resume=True)
    assert (result.dropped, result.written, result.episodes) == (1, 1, 3)
    assert Dataset(path).spec_indices == [0, 1, 2]


def test_bad_input(tmp_path: Path) -> None:
    path = tmp_path / "puck.h5"
    with pytest.raises(DmpcError, match="'episodes': must be a positive integer, got 0"):
        run(path, 0)
    with pytest.raises(DmpcError, match="'vx': inverted range"):  # a knob of the Go2 recipe
        collect(path, 1, vx=(1.0, -1.0), progress=False)
    with pytest.raises(DmpcError, match="'vx': unknown; valid: .*workers"):  # the puck recipe has none
        run(path, 1, vx=(0.0, 1.0))
    with pytest.raises(DmpcError, match="'seconds'"):
        run(path, 1, seconds=-1.0)
    with pytest.raises(DmpcError, match="'colour': unknown"):
        run(path, 1, colour="red")
    with pytest.raises(DmpcError, match="unknown robot 'go3'"):
        collect(path, 1, robot="go3", progress=False)
    assert not path.exists()
    run(path, 1, seed=1)
    with pytest.raises(DmpcError, match=r"puck\.h5: already exists .* --resume"):
        run(path, 2, seed=1)
    with pytest.raises(DmpcError, match=r"puck\.h5: cannot resume with seed=2; .* seed=1"):
        run(path, 2, seed=2, resume=True)
    with pytest.raises(DmpcError, match=r"puck\.h5: holds a dataset with another layout"):
        collect(path, 2, seconds=1.0, seed=1, resume=True, progress=False)  # the Go2 layout
    assert len(Dataset(path)) == 1


@pytest.mark.parametrize("workers", [1, 2])
def test_an_episode_error_stops_the_run_and_keeps_earlier_episodes(tmp_path: Path, workers: int) -> None:
    recipe = GymRecipe(make_puck, make_failing_policy, PUCK_LAYOUT, dt=0.02, name="puck")
    path = tmp_path / "puck.h5"
    with pytest.raises(DmpcError, match="spec 2 asks for the impossible"):
        collect(path, 6, seconds=0.5, workers=workers, recipe=recipe, progress=False)
    ds = Dataset(path)
    if workers == 1:
        assert ds.spec_indices == [0, 1]
    else:  # spec 2 starts once 0 or 1 is done; the episode still running elsewhere is dropped
        assert len(ds) >= 1 and 2 not in ds.spec_indices


def test_cli_arguments_map_onto_options(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    parser.set_defaults(command="collect")  # what dmpc/cli.py's subparsers store; --command must not clobber it
    add_collect_arguments(parser)
    args = parser.parse_args([
        "--out", str(tmp_path / "x.h5"), "-n", "5", "-j", "2", "--vx=-0.5,1", "--randomize", "--command", "0.5,0,0",
        "--env", "terrain=rough", "--env", "randomization.latency=[0,0.01]", "--no-progress",
    ])
    opts = options_from_args(args)
    assert isinstance(opts, CollectOptions)
    assert (opts.episodes, opts.workers, opts.vx, opts.randomize, opts.command) == (5, 2, (-0.5, 1.0), 1.0,
                                                                                   (0.5, 0.0, 0.0))
    assert opts.env == {"terrain": "rough", "randomization": {"latency": [0, 0.01]}} and not opts.progress
    assert opts.seconds == 20.0 and opts.base_height == (0.18, 0.30) and args.command == "collect"
    with pytest.raises(DmpcError, match="'step_height': inverted range"):
        options_from_args(parser.parse_args(["--out", "x.h5", "-n", "1", "--step-height", "0.1,0.05"]))


# ----------------------------------------------------------------------------------------------
# interrupts and kills (a real collector process)

CHILD = """
import sys
sys.path.insert(0, {tests!r})
import test_collect as t
t.run(__import__("pathlib").Path({path!r}), {episodes}, workers={workers}, seconds={seconds})
"""


def start_child(path: Path, episodes: int, workers: int, seconds: float = 1.0) -> subprocess.Popen:
    code = CHILD.format(tests=str(TESTS), path=str(path), episodes=episodes, workers=workers, seconds=seconds)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_episodes(path: Path, n: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """Until the collector's file holds ``n`` complete episodes. The timeout is generous: under a full
    parallel test run the child's imports and its two workers share 2 cores with 3 other test processes;
    a failure says what the reader last saw and what the child printed."""
    deadline, last = time.monotonic() + timeout, "no file yet"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"collector exited early (rc {proc.returncode}): {proc.communicate()}")
        try:
            if path.exists():
                found = len(Dataset(path))
                if found >= n:
                    return
                last = f"{found} episodes"
        except DmpcError as exc:
            last = str(exc)  # caught the file mid-creation
        time.sleep(0.05)
    proc.kill()
    _, err = proc.communicate()
    raise AssertionError(f"no {n} episodes after {timeout} s (last read: {last}); child stderr: {err[-2000:]}")


def check_readable(path: Path, workers: int = 1) -> Dataset:
    """The file reads back; its episodes are the specs in order, but for those still running at an interrupt.

    An interrupt also writes the episodes that finished ahead of their turn. Each worker runs one spec
    at a time, and the worker that finished the highest written spec is running a later one, so at
    most ``workers - 1`` specs below the highest are missing (the ones the other workers were running).
    """
    ds = Dataset(path)
    assert len(ds) >= 2
    assert ds.spec_indices == sorted(set(ds.spec_indices))
    missing = set(range(max(ds.spec_indices) + 1)) - set(ds.spec_indices)
    assert len(missing) <= workers - 1, f"specs {sorted(missing)} missing with {workers} worker(s)"
    for i in range(len(ds)):
        ep = ds.episode(i)
        assert ep["state"].shape == (51, 4) and ep["action"].shape == (50, 2)
    assert ds.windows(50).shape == (len(ds), 50, 6)
    return ds


def test_sigkill_leaves_a_readable_dataset_that_resumes(tmp_path: Path) -> None:
    path = tmp_path / "killed.h5"
    proc = start_child(path, episodes=100000, workers=2)
    wait_for_episodes(path, 3, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    ds = check_readable(path)
    n = len(ds)
    result = run(path, n + 2, resume=True)
    assert result.episodes == n + 2 and result.written == 2
    fresh = tmp_path / "fresh.h5"
    run(fresh, n + 2)
    for a, b in zip(all_rows(Dataset(path)), all_rows(Dataset(fresh)), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_closes_the_file(tmp_path: Path, sig: int) -> None:
    path = tmp_path / "interrupted.h5"
    workers = 2 if sig == signal.SIGINT else 1
    proc = start_child(path, episodes=100000, workers=workers)
    wait_for_episodes(path, 2, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode != 0 and "KeyboardInterrupt: collect interrupted" in err, err[-2000:]
    check_readable(path, workers)
    import h5py

    with h5py.File(path, "r") as f:  # normal locking: the writer released the file
        assert all(bool(g.attrs["complete"]) for g in f["episodes"].values())


# ----------------------------------------------------------------------------------------------
# Go2


def test_go2_specs_are_diverse_and_prefix_stable() -> None:
    recipe = Go2Recipe()
    opts = CollectOptions.build(out="x.h5", episodes=400, seconds=20.0, seed=5, randomize=0.3)
    recipe.validate(opts)
    specs = [recipe.spec(opts, i) for i in range(400)]
    assert specs[:50] == [recipe.spec(CollectOptions.build(out="y.h5", episodes=50, seconds=20.0, seed=5,
                                                             randomize=0.3), i) for i in range(50)]
    modes = [s["command"]["mode"] for s in specs]
    assert 0.3 < modes.count("schedule") / 400 < 0.5
    assert 0.1 < sum(s["push"] is not None for s in specs) / 400 < 0.3
    assert 0.2 < sum(s["randomize"] for s in specs) / 400 < 0.4
    cmds = np.array([s["command"]["value"] for s in specs if s["command"]["mode"] == "fixed"])
    assert cmds[:, 0].min() < -0.7 and cmds[:, 0].max() > 0.7 and np.abs(cmds[:, 1]).max() <= 0.5
    assert np.abs(cmds[:, 2]).max() <= 1.0
    for s in specs:
        if s["command"]["mode"] == "schedule":
            assert sum(seg[0] for seg in s["command"]["schedule"]) >= 20.0
    heights = [s["demo"]["base_height"] for s in specs]
    assert 0.18 <= min(heights) < 0.2 and 0.28 < max(heights) <= 0.30
    assert len({s["env_seed"] for s in specs}) == 400
    with pytest.raises(DmpcError, match="'vx': range \\[-2.0, 1.0\\] leaves the demonstrator's range"):
        recipe.validate(CollectOptions.build(out="x.h5", episodes=1, vx=(-2.0, 1.0)))
    with pytest.raises(DmpcError, match="'base_height'"):
        recipe.validate(CollectOptions.build(out="x.h5", episodes=1, base_height=(0.1, 0.3)))
    with pytest.raises(DmpcError, match="terrain"):
        recipe.validate(CollectOptions.build(out="x.h5", episodes=1, env={"terrain": "lava"}))


def test_go2_collection(tmp_path: Path) -> None:
    from dmpc.robots.go2.constants import layout

    path = tmp_path / "go2.h5"
    result = collect(path, 3, seconds=1.0, workers=2, seed=0, randomize=1.0, progress=False)
    assert result.episodes == 3
    ds = Dataset(path)
    assert ds.layout == layout() and ds.layout.dim == 60
    assert ds.env_config["episode_length_s"] == 1.0
    for i in range(3):
        ep = ds.episode(i)
        t = ep["length"]
        assert 1 <= t <= 50 and t == 50 or ep["terminated"]
        assert ep["observations"].shape == (t + 1, 45) and ep["state"].shape == (t + 1, 48)
        assert ep["actions"].shape == (t, 12) and ep["action"].shape == (t, 12) and ep["commands"].shape == (t, 3)
        labels = ep["labels"]
        assert labels["foot_pos"].shape == (t + 1, 4, 3) and labels["foot_contact"].dtype == bool
        assert labels["joint_torque"].shape == (t + 1, 12) and labels["mech_power"].shape == (t + 1,)
        assert labels["base_height"].shape == (t + 1,) and labels["base_lin_vel"].shape == (t + 1, 3)
        # the state's command block is the command the action was chosen for
        np.testing.assert_allclose(ep["state"][:t, ds.layout.slice("command")], ep["commands"], atol=1e-6)
        np.testing.assert_allclose(ep["state"][1:, ds.layout.slice("prev_action")], ep["action"], atol=1e-5)
        params = ep["params"]
        assert params["randomized"] and set(params["domain"]) >= {"added_mass", "com_offset", "friction",
                                                                  "motor_strength", "latency_s"}
        assert 1.0 <= params["domain"]["added_mass"] <= 3.0
        assert params["demonstrator"]["base_height"] == ep["spec"]["demo"]["base_height"]
    assert ds.windows(8).shape[1:] == (8, 60)
    assert ds.labels("mech_power", 8, offset=1).shape[0] == ds.num_windows(8)


def test_go2_observed_states_are_the_delayed_rows_a_planner_sees(tmp_path: Path) -> None:
    """--states observed records info['observed_state']: the measured blocks 2 steps old at 40 ms latency."""
    from dmpc.robots.go2.constants import layout

    lay = layout()
    run = dict(seconds=0.5, workers=1, seed=4, env={"latency_s": 0.04}, progress=False)
    collect(tmp_path / "true.h5", 1, **run)
    collect(tmp_path / "seen.h5", 1, states="observed", **run)
    true, seen = Dataset(tmp_path / "true.h5").episode(0), Dataset(tmp_path / "seen.h5").episode(0)
    np.testing.assert_array_equal(true["action"], seen["action"])  # the same episode, recorded two ways
    assert Dataset(tmp_path / "seen.h5").meta["collect"]["states"] == "observed"
    assert "states" not in Dataset(tmp_path / "true.h5").meta["collect"]  # the default: older files resume as before
    with pytest.raises(DmpcError, match="states"):  # a file is not continued with the other kind of rows
        collect(tmp_path / "seen.h5", 2, resume=True, **run)
    lag = 2
    for name in ("base_lin_vel", "base_ang_vel", "gravity", "q", "qdot"):
        cols = lay.slice(name)
        np.testing.assert_allclose(seen["state"][lag:, cols], true["state"][:-lag, cols], atol=1e-6, err_msg=name)
        assert not np.allclose(seen["state"][lag:, cols], true["state"][lag:, cols]), name
    for name in ("command", "prev_action"):  # not measured: current in both
        np.testing.assert_array_equal(seen["state"][:, lay.slice(name)], true["state"][:, lay.slice(name)])
    with pytest.raises(DmpcError, match="states"):
        CollectOptions.build(out="x.h5", episodes=1, states="future")


def test_go2_collect_notes_privileged_randomized_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Randomized episodes with the privileged demonstrator run, with a one-line note pointing at --privileged 0."""
    from dmpc.cli import main

    recipe = Go2Recipe()
    assert recipe.notes(CollectOptions.build(recipe, out="x.h5", episodes=1, randomize=0.5, privileged=0.0)) == []
    assert recipe.notes(CollectOptions.build(recipe, out="x.h5", episodes=1, randomize=0.0)) == []
    base = ["collect", "-n", "1", "--seconds", "0.1", "--workers", "1", "--no-progress", "--randomize", "1"]
    assert main([*base, "--out", str(tmp_path / "p.h5")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "note: --randomize 1 with --privileged 1" in err and "--privileged 0" in err
    assert len(Dataset(tmp_path / "p.h5")) == 1  # a note, not a refusal
    assert main([*base, "--privileged", "0", "--out", str(tmp_path / "np.h5")]) == 0
    assert "note:" not in capsys.readouterr().err


def test_go2_push_and_schedule_reach_the_env(tmp_path: Path) -> None:
    path = tmp_path / "go2.h5"
    collect(path, 1, seconds=2.5, workers=1, seed=1, push_fraction=1.0, schedule_fraction=1.0,
            segment_seconds=(1.0, 1.0), push_speed=(0.8, 0.8), progress=False)
    ep = Dataset(path).episode(0)
    spec = ep["spec"]
    assert spec["command"]["mode"] == "schedule" and spec["push"]["speed"] == 0.8
    # the commands follow the schedule's 1 s segments (50 steps each)
    for k, seg in enumerate(spec["command"]["schedule"][:2]):
        np.testing.assert_allclose(ep["commands"][50 * k + 10], seg[1:], atol=1e-6)
    # a push is a 0.8 m/s kick of the base velocity at the scheduled time
    t_push = spec["push"]["times_s"][0]
    step = int(round(t_push / 0.02))
    if ep["length"] > step + 1:
        v = ep["labels"]["base_lin_vel"][:, :2]
        jump = np.linalg.norm(v[step + 1] - v[step])
        typical = np.median(np.linalg.norm(np.diff(v, axis=0), axis=1))
        assert jump > 0.4 and jump > 5 * typical


def test_go2_privileged_fraction_decides_what_the_demonstrator_reads(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import dmpc.robots.go2.demonstrator as D

    recipe = Go2Recipe()
    base = dict(out="x.h5", episodes=200, seconds=10.0, seed=3, randomize=1.0)
    full = [recipe.spec(CollectOptions.build(**base), i) for i in range(200)]
    assert all("privileged" not in s for s in full)  # the default draws nothing: older specs are unchanged
    half = [recipe.spec(CollectOptions.build(**base, privileged=0.5), i) for i in range(200)]
    assert 0.35 < sum(s["privileged"] for s in half) / 200 < 0.65
    assert [{k: v for k, v in s.items() if k != "privileged"} for s in half] == full  # drawn last, nothing shifts
    with pytest.raises(DmpcError, match="privileged"):
        CollectOptions.build(out="x.h5", episodes=1, privileged=1.5)

    seen: list[set[str]] = []
    act = D.Demonstrator.act

    def spy(self: D.Demonstrator, obs: Any, info: dict[str, Any]) -> Any:
        seen.append(set(info))
        return act(self, obs, info)

    monkeypatch.setattr(D.Demonstrator, "act", spy)
    for frac, path in ((1.0, tmp_path / "priv.h5"), (0.0, tmp_path / "nominal.h5")):
        seen.clear()
        collect(path, 1, seconds=0.2, workers=1, seed=0, randomize=1.0, privileged=frac, progress=False)
        keys = set().union(*seen)
        privileged_keys = set(D.PRIVILEGED_KEYS)
        assert (keys >= privileged_keys) if frac == 1.0 else not (keys & privileged_keys), keys
        assert keys >= {"base_lin_vel", "base_height"}
        assert Dataset(path).episode(0)["params"]["privileged"] is (frac == 1.0)
    # the unprivileged demonstrator really drives the nominal robot from the delayed observation
    info = {"domain": {"added_mass": 2.0}, "state": np.zeros(48), "foot_contact": np.ones(4, bool), "base_height": 0.3}
    assert D.unprivileged(info) == {"base_height": 0.3}
