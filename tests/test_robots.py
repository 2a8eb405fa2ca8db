"""Every registered robot (MuJoCo Playground style): create, reset, step, shapes, no NaN, its entry's pieces."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dmpc import robots
from dmpc.errors import DmpcError

ROBOTS = robots.names()


def test_the_builtin_robots_are_registered() -> None:
    assert {"go2", "point_mass"} <= set(ROBOTS)


@pytest.mark.parametrize("robot", ROBOTS)
def test_create_reset_step_shapes_no_nan(robot: str) -> None:
    env = robots.make(robot)
    layout = robots.layout(robot)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    assert np.asarray(info["state"]).shape == (layout.state_dim,)
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = np.asarray(env.action_space.sample(), dtype=np.float64) * 0.1 + rng.normal(0, 0.01, layout.action_dim)
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(info["state"])) and np.isfinite(reward)
        assert np.asarray(info["action"]).shape == (layout.action_dim,)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
    env.close()


@pytest.mark.parametrize("robot", ROBOTS)
def test_gymnasium_env_checker_passes(robot: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advisory warnings (unbounded obs box, unnormalized actions)
        check_env(robots.make(robot))


@pytest.mark.parametrize("robot", ROBOTS)
def test_config_validates_and_names_the_bad_key(robot: str) -> None:
    cfg_cls = robots.config_class(robot)
    assert robots.control_dt(robot) > 0
    cfg_cls.coerce({})
    with pytest.raises(DmpcError, match="no_such_key"):
        cfg_cls.coerce({"no_such_key": 1})


@pytest.mark.parametrize("robot", ROBOTS)
def test_recipe_specs_are_prefix_stable_and_an_episode_runs(robot: str, tmp_path) -> None:
    from dmpc.apps.collect import CollectOptions, get_recipe, run_episode

    if robots.get(robot).recipe is None:
        pytest.skip(f"{robot} has no demonstrator")
    recipe = get_recipe(robot)
    opts = CollectOptions.build(recipe, out=tmp_path / "x.h5", episodes=3, seconds=0.2, robot=robot)
    recipe.validate(opts)
    assert [recipe.spec(opts, i) for i in range(2)] == [recipe.spec(opts, i) for i in range(2)]
    ep = run_episode(recipe, opts, recipe.spec(opts, 0), None)
    layout = recipe.layout()
    assert ep.state.shape[1] == layout.state_dim and ep.action.shape[1] == layout.action_dim
    assert np.all(np.isfinite(ep.state)) and ep.length >= 1


@pytest.mark.parametrize("robot", ROBOTS)
def test_metrics_measure_a_step(robot: str) -> None:
    from dmpc.apps.evaluate import robot_metrics

    metrics = robot_metrics(robot, robots.control_dt(robot))
    env = robots.make(robot)
    _, info = env.reset(seed=0)
    metrics.start(0, info)
    _, _, _, _, info = env.step(np.zeros(robots.layout(robot).action_dim))
    assert len(metrics.step(0, info)) == len(metrics.columns)
    assert set(metrics.summary()) >= set(getattr(metrics, "labels", {}))


def test_an_unknown_robot_lists_the_valid_ones() -> None:
    with pytest.raises(DmpcError, match="unknown robot 'go3'.*valid: .*go2"):
        robots.get("go3")


def test_a_missing_piece_says_who_needs_it() -> None:
    with pytest.raises(DmpcError, match="robot 'point_mass' has no finetune return .dmpc finetune needs one"):
        robots.piece("point_mass", "finetune_return", "dmpc finetune")


@pytest.mark.parametrize("robot", ["go2", "point_mass"])
def test_every_builtin_field_says_its_units_and_frame(robot: str) -> None:
    docs = robots.field_docs(robot)
    assert set(docs) == set(robots.layout(robot).names)
    assert all(d.units and d.frame and d.description for d in docs.values())


def test_dmpc_layout_prints_fields_units_and_frames() -> None:
    from conftest import run_cli

    res = run_cli("layout", "--robot", "go2")
    assert res.returncode == 0, res.stderr
    assert "base_lin_vel" in res.stdout and "body" in res.stdout and "m/s" in res.stdout and "W = 60" in res.stdout
    bad = run_cli("layout", "--robot", "go3")
    assert bad.returncode == 2 and "unknown robot 'go3'" in bad.stderr and len(bad.stderr.splitlines()) == 1
