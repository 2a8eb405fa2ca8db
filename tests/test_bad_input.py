"""The bad-input catalogue: every mistake a user can make on the command line ends in one line that names
the key or file, exit code 2, no traceback -- and never a run that silently accepts it.

Each case is ``(id, argv, expected)``: the argv (``{ws}`` is the workspace folder with a copy of the
shipped tasks, snippets, hostile tasks, plugins and small files) and a substring the one error line
must contain. The cases run in-process (``dmpc.cli.main``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import REPO, run_cli

PLUGINS = {
    "p_raise_import.py": "raise RuntimeError('this plugin cannot be imported')\n",
    "p_terms.py": '''
import torch
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_constraint, register_reward


@register_reward("bad_detached")
def bad_detached(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """Rewards nothing a gradient can see: a detached value; returns (B,)."""
    return -traj.get("q").pow(2).sum((-1, -2)).detach()


@register_reward("bad_item")
def bad_item(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """A Python float spread over the batch (.item()); returns (B,)."""
    return torch.full((traj.batch,), float(traj.get("q").mean().item()))


@register_reward("bad_argmax")
def bad_argmax(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """An argmax: integers; returns (B,)."""
    return traj.get("q").sum((-1,)).argmax(-1)


@register_reward("bad_int")
def bad_int(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """An integer tensor; returns (B,)."""
    return (traj.get("q").sum((-1, -2)) * 100).to(torch.int64)


@register_reward("bad_shape")
def bad_shape(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """(B, L) instead of (B,)."""
    return traj.get("q").sum(-1)


@register_reward("bad_nan")
def bad_nan(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """NaN everywhere; returns (B,)."""
    return traj.get("q").sum((-1, -2)) * float("nan")


@register_reward("bad_raise")
def bad_raise(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """Raises when called; returns nothing."""
    raise ValueError("the plugin broke at call time")


@register_reward("bad_init")
class BadInit:
    """Raises while it is built; returns (B,)."""

    def __init__(self, ctx: BuildContext, *, scale: float = 1.0) -> None:
        raise KeyError("no such thing")

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        return traj.get("q").sum((-1, -2))


@register_constraint("bad_builder")
def bad_builder(ctx: BuildContext, *, bound: float = 1.0) -> dict:
    """Returns a dict instead of a ConstraintSet."""
    return {"bound": bound}
''',
}


def _task(ws: Path, name: str, body: str) -> None:
    (ws / "tasks" / f"{name}.yaml").write_text(body)


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ws")
    for folder in ("tasks", "rewards", "constraints"):
        shutil.copytree(REPO / folder, root / folder)
    for name, text in PLUGINS.items():
        (root / "tasks" / name).write_text(text)
    t = "defaults:\n  - walk\n  - _self_\n"
    _task(root, "malformed", "defaults:\n  - base\n  - _self_\nname: [oops\n")
    _task(root, "dup", "defaults:\n  - base\n  - _self_\nname: a\nname: b\n")
    _task(root, "tab", "defaults:\n  - base\n  - _self_\nrun:\n\tepisodes: 2\n")
    _task(root, "cyc_a", "defaults:\n  - cyc_b\n  - _self_\n")
    _task(root, "cyc_b", "defaults:\n  - cyc_a\n  - _self_\n")
    _task(root, "empty", "")
    _task(root, "no_rewards", "defaults:\n  - base\n  - _self_\nname: none\n")
    _task(root, "hydra_cb", t + "hydra:\n  callbacks:\n    x:\n      _target_: builtins.print\n")
    _task(root, "env_leak", t + "description: ${oc.env:HOME}\n")
    _task(root, "pytag", t + "name: !!python/object/apply:os.getcwd []\n")
    _task(root, "nul_plugin", t + 'plugins: ["a\\0b.py"]\n')
    _task(root, "tilde_plugin", t + "plugins: ['~nosuchuser_dmpc/x.py']\n")
    _task(root, "missing_plugin", t + "plugins: [nosuch_plugin.py]\n")
    _task(root, "missing_module", t + "plugins: [nosuch_module_dmpc]\n")
    _task(root, "raise_import", t + "plugins: [p_raise_import.py]\n")
    for term in ("bad_detached", "bad_item", "bad_argmax", "bad_int", "bad_shape", "bad_nan", "bad_raise",
                 "bad_init"):
        _task(root, term, t + f"plugins: [p_terms.py]\nrewards:\n  {term}x:\n    term: {term}\n")
    _task(root, "bad_builder", t + "plugins: [p_terms.py]\nconstraints:\n  bb:\n    type: bad_builder\n")
    _task(root, "box_inverted",
          t + "constraints:\n  jl:\n    type: box\n    params: {field: q, low: 1.0, high: -1.0}\n")
    _task(root, "neural_tilde", t + "rewards:\n  h:\n    term: neural_reward\n    params: "
                                    "{checkpoint: '~nosuchuser_dmpc/m'}\n")
    _task(root, "neural_missing", t + "rewards:\n  h:\n    term: neural_reward\n    params: {checkpoint: nowhere}\n")
    (root / "not_a_ckpt.json").write_text(json.dumps({"format": "something-else"}))
    (root / "a_file").write_text("x")
    (root / "not_hdf5.h5").write_text("this is not an HDF5 file")
    (root / "cfg_list.yaml").write_text("- 1\n- 2\n")
    (root / "data_dir").mkdir()
    no_weights = root / "no_weights"
    shutil.copytree(REPO / "dmpc" / "assets" / "go2_walk_small", no_weights)
    (no_weights / "checkpoint.safetensors").unlink()
    return root


WALK = "{ws}/tasks/walk.yaml"
NC = "--no-checkpoint"

CASES: list[tuple[str, list[str], str]] = [
    # -- task files ------------------------------------------------------------------------------------------
    ("missing-task", ["validate", "{ws}/tasks/nope.yaml"], "task file not found"),
    ("not-yaml", ["validate", "{ws}/a_file"], "must be a .yaml file"),
    ("malformed-yaml", ["validate", "{ws}/tasks/malformed.yaml"], "malformed.yaml:5:1"),
    ("duplicate-key", ["validate", "{ws}/tasks/dup.yaml"], "dup.yaml:5:1: found duplicate key"),
    ("tab", ["validate", "{ws}/tasks/tab.yaml"], "tab.yaml:5:1"),
    ("defaults-cycle", ["validate", "{ws}/tasks/cyc_a.yaml"], "cyc_a.yaml -> cyc_b.yaml -> cyc_a.yaml"),
    ("empty-task", ["validate", "{ws}/tasks/empty.yaml"], "at least one reward term"),
    ("no-rewards", ["validate", "{ws}/tasks/no_rewards.yaml"], "at least one reward term"),
    ("unknown-top-key", ["validate", WALK, "bogus=1", NC], "bogus"),
    ("unknown-nested-key", ["validate", WALK, "planner.n_candidate=3", NC], "planner.n_candidate: unknown key"),
    ("hydra-block", ["validate", "{ws}/tasks/hydra_cb.yaml"], "a task may not configure Hydra"),
    ("hydra-override", ["validate", WALK, "hydra.callbacks.x._target_=builtins.print"], "only hydra/launcher"),
    ("oc-env", ["validate", "{ws}/tasks/env_leak.yaml"], "resolver 'oc.env' is not allowed"),
    ("python-tag", ["validate", "{ws}/tasks/pytag.yaml"], "pytag.yaml"),
    ("bad-override-syntax", ["validate", WALK, "planner.n_candidates=[1,", NC], "walk.yaml"),
    # -- rewards ---------------------------------------------------------------------------------------------
    ("reward-term-unknown", ["validate", WALK, "rewards.tracking.term=nope", NC], "rewards.tracking.term"),
    ("reward-term-typo", ["validate", WALK, "rewards.tracking.term=velocity_tracking_ex", NC], "did you mean"),
    ("reward-weight-text", ["validate", WALK, "rewards.tracking.weight=abc", NC], "rewards.tracking.weight"),
    ("reward-weight-bool", ["validate", WALK, "rewards.tracking.weight=true", NC], "expected a number"),
    ("reward-weight-nan", ["validate", WALK, "rewards.tracking.weight=nan", NC], "rewards.tracking.weight"),
    ("reward-weight-inf", ["validate", WALK, "rewards.tracking.weight=inf", NC], "rewards.tracking.weight"),
    ("reward-param-unknown", ["validate", WALK, "rewards.tracking.params.bogus=1", NC],
     "rewards.tracking.params.bogus: unknown parameter"),
    ("reward-param-type", ["validate", WALK, "rewards.tracking.params.sigma=abc", NC],
     "rewards.tracking.params.sigma"),
    ("reward-element-typo", ["validate", "{ws}/tasks/joint_position_neg.yaml",
                             "rewards.rear_calf.params.elements=[RL_calff]", NC], "did you mean 'RL_calf'"),
    ("reward-field-typo", ["validate", "{ws}/tasks/joint_position_neg.yaml",
                           "rewards.rear_calf.params.field=qq", NC], "rewards.rear_calf.params"),
    ("reward-detached", ["validate", "{ws}/tasks/bad_detached.yaml"], "rewards.bad_detachedx: gives guidance no"),
    ("reward-item", ["validate", "{ws}/tasks/bad_item.yaml"], "rewards.bad_itemx: gives guidance no"),
    ("reward-argmax", ["validate", "{ws}/tasks/bad_argmax.yaml"], "rewards.bad_argmaxx"),
    ("reward-int", ["validate", "{ws}/tasks/bad_int.yaml"], "rewards.bad_intx"),
    ("reward-shape", ["validate", "{ws}/tasks/bad_shape.yaml"], "rewards.bad_shapex"),
    ("reward-nan", ["validate", "{ws}/tasks/bad_nan.yaml"], "bad_nanx"),
    ("reward-raises-at-call", ["validate", "{ws}/tasks/bad_raise.yaml"], "bad_raisex"),
    ("reward-raises-in-init", ["validate", "{ws}/tasks/bad_init.yaml"], "rewards.bad_initx.params: building"),
    ("neural-tilde", ["validate", "{ws}/tasks/neural_tilde.yaml"], "~nosuchuser_dmpc"),
    ("neural-missing", ["validate", "{ws}/tasks/neural_missing.yaml"], "reward model not found: nowhere"),
    # -- constraints -----------------------------------------------------------------------------------------
    ("constraint-type", ["validate", WALK, "constraints.joint_limits.type=nope", NC], "constraints.joint_limits.type"),
    ("constraint-param", ["validate", WALK, "constraints.joint_limits.params.bogus=1", NC],
     "constraints.joint_limits.params.bogus"),
    ("constraint-field", ["validate", WALK, "constraints.joint_limits.params.field=qq", NC],
     "constraints.joint_limits.params"),
    ("constraint-inverted", ["validate", "{ws}/tasks/box_inverted.yaml", NC], "constraints.jl"),
    ("constraint-builder-dict", ["validate", "{ws}/tasks/bad_builder.yaml", NC], "not a ConstraintSet"),
    ("constraint-enabled-text", ["validate", WALK, "constraints.joint_limits.enabled=maybe", NC],
     "constraints.joint_limits.enabled"),
    # -- planner ---------------------------------------------------------------------------------------------
    ("n-candidates-0", ["validate", WALK, "planner.n_candidates=0", NC], "planner.n_candidates"),
    ("n-candidates-neg", ["validate", WALK, "planner.n_candidates=-3", NC], "planner.n_candidates"),
    ("n-candidates-text", ["validate", WALK, "planner.n_candidates=abc", NC], "planner.n_candidates"),
    ("n-candidates-bool", ["validate", WALK, "planner.n_candidates=true", NC], "expected a number"),
    ("n-candidates-float", ["validate", WALK, "planner.n_candidates=2.5", NC], "planner.n_candidates"),
    ("n-candidates-huge", ["validate", WALK, "planner.n_candidates=1000000000"], "GiB"),
    ("steps-0", ["validate", WALK, "planner.steps=0", NC], "planner.steps"),
    ("horizon-0", ["validate", WALK, "planner.horizon=0", NC], "planner.horizon"),
    ("scheduler", ["validate", WALK, "planner.scheduler=banana", NC], "'ddpm' or 'ddim'"),
    ("guidance-scale-neg", ["validate", WALK, "planner.guidance_scale=-1", NC], "planner.guidance_scale"),
    ("guidance-scale-inf", ["validate", WALK, "planner.guidance_scale=inf", NC], "planner.guidance_scale"),
    ("guidance-text", ["validate", WALK, "planner.guidance=maybe", NC], "planner.guidance"),
    ("cache-skip", ["validate", WALK, "planner.cache_skip=10", NC], "cache_skip"),
    ("replan-margin", ["validate", WALK, "planner.replan_margin=6", NC], "replan_margin"),
    ("warm-tail", ["validate", WALK, "planner.warm_tail=banana", NC], "planner.warm_tail"),
    ("cpu-threads", ["validate", WALK, "planner.cpu_threads=0", NC], "planner.cpu_threads"),
    ("compile", ["validate", WALK, "planner.compile=fast", NC], "'auto', 'eager', 'trace' or 'compile'"),
    ("device-unknown", ["validate", WALK, "planner.device=banana"], "planner.device: unknown device"),
    ("device-no-cuda", ["validate", WALK, "planner.device=cuda:7"], "planner.device"),
    ("preset-unknown", ["validate", WALK, "planner=config_Z", NC], "config_Z"),
    # -- run settings ----------------------------------------------------------------------------------------
    ("episodes-0", ["validate", WALK, "run.episodes=0", NC], "run.episodes"),
    ("seconds-0", ["validate", WALK, "run.seconds=0", NC], "run.seconds"),
    ("seconds-neg", ["validate", WALK, "run.seconds=-1", NC], "run.seconds"),
    ("num-envs-0", ["validate", WALK, "run.num_envs=0", NC], "run.num_envs"),
    ("schedule-neg-time", ["validate", WALK, "run.weight_schedule={tracking: [[-1, 1]]}", NC], "weight_schedule"),
    ("schedule-order", ["validate", WALK, "run.weight_schedule={tracking: [[1, 1], [0.5, 2]]}", NC],
     "strictly increasing"),
    ("schedule-term", ["validate", WALK, "run.weight_schedule={nosuch: [[1, 1]]}", NC], "no such reward term"),
    ("schedule-empty", ["validate", WALK, "run.weight_schedule={tracking: []}", NC], "at least one"),
    ("schedule-nan", ["validate", WALK, "run.weight_schedule={tracking: [[1, .nan]]}", NC], "weight_schedule"),
    # -- robot and env ---------------------------------------------------------------------------------------
    ("robot-unknown", ["validate", WALK, "robot=go3", NC], "unknown robot 'go3'"),
    ("command-mode", ["validate", WALK, "env.command.mode=banana", NC], "command.mode"),
    ("terrain", ["validate", WALK, "env.terrain=lava", NC], "terrain"),
    ("env-unknown-key", ["validate", WALK, "env.bogus=1", NC], "bogus"),
    ("command-length", ["validate", WALK, "env.command.value=[1,2]", NC], "command"),
    # -- checkpoints -----------------------------------------------------------------------------------------
    ("checkpoint-missing", ["validate", WALK, "checkpoint=/nowhere/ckpt"], "checkpoint: file not found"),
    ("checkpoint-tilde", ["validate", WALK, "checkpoint=~nosuchuser_dmpc/m"], "checkpoint"),
    ("checkpoint-foreign", ["validate", WALK, "checkpoint={ws}/not_a_ckpt.json"], "not a dmpc checkpoint"),
    ("checkpoint-reward-model", ["validate", WALK, f"checkpoint={REPO}/dmpc/assets/reward_models/base_height"],
     "not a dmpc checkpoint (format 'dmpc-reward-model'"),
    ("checkpoint-no-weights", ["validate", WALK, "checkpoint={ws}/no_weights"], "file not found"),
    ("checkpoint-horizon", ["validate", WALK, "planner.horizon=7"], "trained with H = 11"),
    ("checkpoint-ddpm-steps", ["validate", WALK, "planner.steps=5", "planner.cache_skip=2"], "DDPM runs the 10"),
    ("checkpoint-ddim-steps", ["validate", WALK, "planner.scheduler=ddim", "planner.steps=20"], "at most the 10"),
    # -- plugins ---------------------------------------------------------------------------------------------
    ("plugin-missing", ["validate", "{ws}/tasks/missing_plugin.yaml"], "plugins: file not found: nosuch_plugin.py"),
    ("plugin-module-missing", ["validate", "{ws}/tasks/missing_module.yaml"], "no module named"),
    ("plugin-tilde", ["validate", "{ws}/tasks/tilde_plugin.yaml"], "~nosuchuser_dmpc"),
    ("plugin-nul", ["validate", "{ws}/tasks/nul_plugin.yaml"], "plugins"),
    ("plugin-import-error", ["validate", "{ws}/tasks/raise_import.yaml"], "failed to import"),
    ("plugins-cmd-missing", ["plugins", "--plugin", "{ws}/nosuch.py"], "plugins: file not found"),
    ("plugins-cmd-task", ["plugins", "--task", "{ws}/tasks/nope.yaml"], "task file not found"),
    # -- dmpc run --------------------------------------------------------------------------------------------
    ("run-out-is-file", ["run", WALK, "run.seconds=0.1", "--out", "{ws}/a_file", "--no-live"], "a_file"),
    ("run-out-under-file", ["run", WALK, "run.seconds=0.1", "--out", "{ws}/a_file/sub", "--no-live"], "a_file"),
    ("run-out-unwritable", ["run", WALK, "run.seconds=0.1", "--out", "/proc/dmpc_cannot", "--no-live"], "/proc"),
    ("run-sweep-bad-value", ["run", WALK, "-m", "planner.n_candidates=1,abc", "--out", "{ws}/sw"],
     "planner.n_candidates"),
    ("run-sweep-hydra", ["run", WALK, "-m", "hydra.callbacks.x._target_=print", "--out", "{ws}/sw2"],
     "only hydra/launcher"),
    ("run-unknown-flag", ["run", WALK, "--fast"], "unrecognized arguments: --fast"),
    ("run-no-task", ["run"], "required"),
    ("unknown-command", ["banana"], "invalid choice"),
    # -- dmpc train ------------------------------------------------------------------------------------------
    ("train-no-dataset", ["train", "--out", "{ws}/t1"], "dataset: required"),
    ("train-dataset-missing", ["train", "--dataset", "{ws}/nope.h5", "--out", "{ws}/t2"], "file not found"),
    ("train-dataset-dir", ["train", "--dataset", "{ws}/data_dir", "--out", "{ws}/t3"], "is a folder"),
    ("train-dataset-not-hdf5", ["train", "--dataset", "{ws}/not_hdf5.h5", "--out", "{ws}/t4"], "not_hdf5.h5"),
    ("train-steps-0", ["train", "--dataset", "{ws}/nope.h5", "--steps", "0"], "steps"),
    ("train-batch-text", ["train", "--dataset", "{ws}/nope.h5", "--batch-size", "abc"], "batch_size"),
    ("train-model", ["train", "--dataset", "{ws}/nope.h5", "--model", "nope"], "unknown model 'nope'"),
    ("train-lr-neg", ["train", "--dataset", "{ws}/nope.h5", "--lr", "-1"], "lr"),
    ("train-resume-overwrite", ["train", "--dataset", "{ws}/nope.h5", "--resume", "--overwrite"], "resume"),
    ("train-config-missing", ["train", "--config", "{ws}/nope.yaml"], "--config: file not found"),
    ("train-config-list", ["train", "--config", "{ws}/cfg_list.yaml"], "expected a mapping"),
    ("train-flag-typo", ["train", "--btach-size", "3"], "unrecognized arguments: --btach-size"),
    # -- dmpc train-reward -----------------------------------------------------------------------------------
    ("reward-label", ["train-reward", "--dataset", "{ws}/nope.h5", "--label", "height"], "unknown label 'height'"),
    ("reward-dataset-missing", ["train-reward", "--dataset", "{ws}/nope.h5"], "dataset: file not found"),
    ("reward-kernel-even", ["train-reward", "--dataset", "{ws}/nope.h5", "--kernel-size", "4"], "kernel_size"),
    ("reward-prior-missing", ["train-reward", "--dataset", "{ws}/not_hdf5.h5", "--prior", "{ws}/nowhere"], "prior"),
    # -- dmpc finetune ---------------------------------------------------------------------------------------
    ("ft-temperature", ["finetune", "--checkpoint", "c", "--temperature", "0"], "temperature"),
    ("ft-top-k", ["finetune", "--checkpoint", "c", "--top-k", "200", "--batch-size", "100"], "top_k: 200 exceeds"),
    ("ft-mix-no-dataset", ["finetune", "--checkpoint", "c", "--mix-ratio", "0.5"], "mix_ratio"),
    ("ft-scratch-nothing", ["finetune", "--from-scratch"], "from_scratch"),
    ("ft-no-checkpoint", ["finetune"], "checkpoint: required"),
    ("ft-checkpoint-missing", ["finetune", "--checkpoint", "{ws}/nowhere", "--out", "{ws}/ft1"], "checkpoint"),
    ("ft-resume-nothing", ["finetune", "--checkpoint", "c", "--resume", "--out", "{ws}/ft2"], "no saved run"),
    # -- dmpc collect ----------------------------------------------------------------------------------------
    ("collect-episodes-0", ["collect", "--out", "{ws}/c.h5", "-n", "0"], "'episodes'"),
    ("collect-vx-inverted", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--vx", "1,-1"], "'vx': inverted range"),
    ("collect-vx-range", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--vx=-2,1"], "demonstrator's range"),
    ("collect-robot", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--robot", "go3"], "unknown robot 'go3'"),
    ("collect-terrain", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--env", "terrain=lava"], "terrain"),
    ("collect-seconds", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--seconds", "-1"], "'seconds'"),
    ("collect-command-count", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--command", "1,2"], "--command"),
    ("collect-out-is-not-hdf5", ["collect", "--out", "{ws}/not_hdf5.h5", "-n", "1"], "not_hdf5.h5"),
    ("collect-plugin-missing", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--plugin", "{ws}/nope.py"],
     "plugins: file not found"),
    ("collect-env-section", ["collect", "--out", "{ws}/c.h5", "-n", "1", "--env", "terrain=flat", "--env",
                             "terrain.x=1"], "--env terrain.x"),
    # -- dmpc layout -----------------------------------------------------------------------------------------
    ("layout-robot", ["layout", "--robot", "go3"], "unknown robot 'go3'"),
    ("layout-plugin", ["layout", "--plugin", "{ws}/nope.py"], "plugins: file not found"),
]


@pytest.mark.parametrize(("case", "argv", "expected"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2(ws: Path, case: str, argv: list[str], expected: str) -> None:
    args = [a.replace("{ws}", str(ws)) for a in argv]
    res = run_cli(*args, cwd=ws)
    lines = [line for line in res.stderr.strip().splitlines() if line.strip()]
    assert res.returncode == 2, (case, res.returncode, res.stderr[-2000:], res.stdout[-500:])
    assert "Traceback" not in res.stderr, res.stderr
    assert len(lines) == 1, res.stderr
    assert expected in lines[0], lines[0]


def test_the_catalogue_is_large() -> None:
    assert len(CASES) >= 100 and len({c[0] for c in CASES}) == len(CASES)
