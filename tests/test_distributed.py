"""Data-parallel runs with two gloo processes on CPU (torchrun): the 1-process result, rank-0-only writes, resume.

Two torchrun launches, shared by the tests below (module fixture):

1. a worker script, 2 processes: ``train`` (a dataset file, 20 steps) to A; ``train_reward_model`` to R;
   ``finetune`` (one iteration, 2 envs) to F; then ``train`` to B, where rank 1 dies (``os._exit``) at
   step 15, after the save at step 10 (rank 0 then loses its peer and stops);
2. the CLI, 2 processes: ``torchrun -m dmpc train --resume`` on B.

Each run is compared with the same config in one process (in-process, here): a 2-process run with
batch B computes B/2 per rank and must equal the 1-process batch-B run up to float summation order.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
import torch
from conftest import REPO, run_cli
from safetensors.torch import load_file

from dmpc.apps import distributed
from dmpc.apps.train import TrainConfig, train
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import load_checkpoint

TESTS = Path(__file__).resolve().parent

#: the 2-process run vs the 1-process run: max |diff| of any weight (weights are O(1); the float32 rounding of a
#: gradient summed in another order, carried by AdamW: benchmarks/bench_distributed.py measured 4.1e-7 after 40
#: steps of the paper-size UNet)
WEIGHT_ATOL = 1e-5
#: the finetuning update (4 AdamW steps, lr 1e-3, top-4 of 16 weighted): Adam divides by sqrt(v), so a parameter
#: whose gradient is at rounding level can take a different step of up to lr; measured 1.04e-5, bound at 2.5% of
#: lr * steps (the most any weight can move)
FT_WEIGHT_ATOL = 0.025 * 1e-3 * 4
#: the per-log-interval training loss (a mean over 10 steps), relative
LOSS_RTOL = 1e-5

TRAIN = {"horizon": 7, "steps": 20, "batch_size": 32, "lr": 2e-3, "warmup_steps": 5, "log_every": 5,
         "val_every": 10, "save_every": 10, "val_fraction": 0.34, "device": "cpu",
         "model_kwargs": {"channels": 8, "channel_mults": [1, 2], "groups": 4, "emb_dim": 8}}
REWARD = {"label": "mech_energy", "horizon": 5, "diffusion_steps": 5, "steps": 20, "batch_size": 16,
          "val_fraction": 0.34, "progress": False, "device": "cpu",
          "channels": 16, "depth": 1, "kernel_size": 3, "emb_dim": 8}
PLANNER = ["planner.horizon=4", "planner.replan_margin=1", "planner.steps=3", "planner.cache_skip=1",
           "planner.n_candidates=2"]
FINETUNE = {"task": str(REPO / "tasks" / "walk.yaml"), "overrides": PLANNER, "iterations": 1, "envs": 2,
            "rollout_seconds": 0.6, "steps_per_iteration": 4, "batch_size": 16, "top_k": 4, "lr": 1e-3,
            "ema_decay": 0.9, "device": "cpu", "progress": False}

WORKER = textwrap.dedent('''
    import json, os, sys
    from dmpc.apps.finetune import finetune
    from dmpc.apps.train import TrainConfig, train
    from dmpc.apps.train_reward import RewardModelConfig, train_reward_model
    from dmpc.errors import DmpcError

    work, spec = sys.argv[1], json.loads(sys.argv[2])
    train(TrainConfig(dataset=f"{work}/demo.h5", out=f"{work}/A", **spec["train"]), progress=False)
    train_reward_model(RewardModelConfig(dataset=f"{work}/labels.h5", out=f"{work}/R", **spec["reward"]))
    finetune({"checkpoint": f"{work}/prior", "out": f"{work}/F", **spec["finetune"]})

    def die(step, loss):
        if step == 15 and os.environ["RANK"] == "1":
            os._exit(9)  # a hard kill: no save on the way out

    try:
        train(TrainConfig(dataset=f"{work}/demo.h5", out=f"{work}/B", **spec["train"]), progress=False,
              callback=die)
    except DmpcError as exc:  # rank 0: its peer is gone
        print(f"rank 0: {exc}", file=sys.stderr)
        sys.exit(3)
''')


def _torchrun(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", distributed.BACKEND_VAR):
        env.pop(var, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args]
    with subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as proc:  # its own group: a hang takes the workers down too
        try:
            out, err = proc.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
            pytest.fail(f"torchrun {' '.join(args[:3])} hung for 240 s:\n{err[-3000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The two launches; returns the work folder, their outputs and the killed run's copy before resuming."""
    from test_finetune import TINY_MLP, K, _go2_windows
    from test_reward_models import go2_like_dataset
    from test_train import _write_dataset

    from dmpc.apps.train import train_on_windows
    from dmpc.robots.go2 import layout

    work = tmp_path_factory.mktemp("ddp")
    _write_dataset(work / "demo.h5")
    go2_like_dataset(work / "labels.h5")
    train_on_windows(_go2_windows(2, 12), layout(), TrainConfig(
        out=str(work / "prior"), horizon=4, steps=2, batch_size=8, warmup_steps=0, diffusion_steps=K, model="mlp",
        model_kwargs=TINY_MLP, device="cpu", val_fraction=0.0, save_every=2, log_every=2))
    (work / "worker.py").write_text(WORKER)
    spec = json.dumps({"train": TRAIN, "reward": REWARD, "finetune": FINETUNE})
    first = _torchrun(str(work / "worker.py"), str(work), spec, cwd=work)
    killed = work / "B_at_kill"
    if (work / "B").is_dir():
        shutil.copytree(work / "B", killed)
    flags = [f"--{k.replace('_', '-')}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in TRAIN.items()]
    second = _torchrun("-m", "dmpc", "train", "--dataset", str(work / "demo.h5"), "--out", "B", "--resume", *flags,
                       cwd=work)
    return {"work": work, "first": first, "second": second, "killed": killed}


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].is_floating_point())


def _cfg(work: Path, out: str, **kw: Any) -> TrainConfig:
    return TrainConfig(dataset=str(work / "demo.h5"), out=str(work / out), **{**TRAIN, **kw})


def test_two_process_train_equals_one_process_batch_b(runs: dict[str, Any]) -> None:
    work, first = runs["work"], runs["first"]
    assert first.stderr.count("dmpc train: data-parallel over 2 processes (backend gloo, device cpu)") == 2, \
        first.stderr  # once per train call (A and B), from rank 0 only
    assert (work / "A" / "checkpoint.json").is_file(), first.stderr[-3000:]
    # exactly the run's files, written once (rank 0), no temporary leftovers
    assert sorted(p.name for p in (work / "A").iterdir()) == ["checkpoint.json", "checkpoint.safetensors",
                                                              "train_log.jsonl", "train_state.safetensors"]
    two = load_checkpoint(work / "A", "cpu")
    assert two.step == 20
    one_path = train(_cfg(work, "one"), progress=False)
    one = load_checkpoint(one_path, "cpu")
    diff = _max_diff(one.wrapper.model.state_dict(), two.wrapper.model.state_dict())
    assert diff < WEIGHT_ATOL, diff
    raw = (load_file(str(work / "A" / "train_state.safetensors")), load_file(str(one_path / "train_state.safetensors")))
    assert _max_diff({k: v for k, v in raw[0].items() if k.startswith("model.")},
                     {k: v for k, v in raw[1].items() if k.startswith("model.")}) < WEIGHT_ATOL
    assert torch.equal(raw[0]["rng.train"], raw[1]["rng.train"])  # the same draws, in the same order
    log2 = [json.loads(line) for line in (work / "A" / "train_log.jsonl").read_text().splitlines()]
    log1 = [json.loads(line) for line in (one_path / "train_log.jsonl").read_text().splitlines()]
    assert [h["step"] for h in log2] == [h["step"] for h in log1] == [5, 10, 15, 20]
    for a, b in zip(log1, log2, strict=True):
        assert b["loss"] == pytest.approx(a["loss"], rel=LOSS_RTOL)
        assert b.get("val_loss", 0.0) == pytest.approx(a.get("val_loss", 0.0), rel=LOSS_RTOL)


def test_a_killed_run_resumes_under_torchrun_to_the_uninterrupted_run(runs: dict[str, Any]) -> None:
    work, first, second = runs["work"], runs["first"], runs["second"]
    assert first.returncode != 0 and "lost contact with the other processes" in first.stderr, first.stderr[-3000:]
    assert load_checkpoint(runs["killed"], "cpu").step == 10  # the last save before the kill
    assert second.returncode == 0, second.stderr[-3000:]
    assert second.stdout.count("checkpoint: B") == 1  # rank 0 reports, rank 1 is quiet
    assert second.stderr.count("dmpc train: data-parallel over 2 processes (backend gloo, device cpu)") == 1
    a = load_file(str(work / "A" / "train_state.safetensors"))
    b = load_file(str(work / "B" / "train_state.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit for bit
    log = lambda run: (work / run / "train_log.jsonl").read_text()  # noqa: E731
    assert log("A") == log("B")


def test_a_two_process_run_resumes_in_one_process(runs: dict[str, Any], tmp_path: Path) -> None:
    """The global batch and its draws do not depend on the world size, so neither does the saved state."""
    work = runs["work"]
    out = tmp_path / "one"
    shutil.copytree(runs["killed"], out)
    train(TrainConfig(dataset=str(work / "demo.h5"), out=str(out), resume=True, **TRAIN), progress=False)
    a, b = load_file(str(work / "A" / "train_state.safetensors")), load_file(str(out / "train_state.safetensors"))
    assert _max_diff({k: v for k, v in a.items() if k.startswith("model.")},
                     {k: v for k, v in b.items() if k.startswith("model.")}) < WEIGHT_ATOL


def test_two_process_reward_model_equals_one_process(runs: dict[str, Any]) -> None:
    from dmpc.apps.train_reward import RewardModelConfig, train_reward_model

    work = runs["work"]
    assert sorted(p.name for p in (work / "R").iterdir()) == ["reward_model.json", "reward_model.safetensors"]
    one = train_reward_model(RewardModelConfig(dataset=str(work / "labels.h5"), out=str(work / "R1"), **REWARD))
    a, b = load_file(str(one / "reward_model.safetensors")), load_file(str(work / "R" / "reward_model.safetensors"))
    assert _max_diff(a, b) < WEIGHT_ATOL
    ha = json.loads((one / "reward_model.json").read_text())["training"]["history"]
    hb = json.loads((work / "R" / "reward_model.json").read_text())["training"]["history"]
    assert [h["loss"] for h in hb] == pytest.approx([h["loss"] for h in ha], rel=LOSS_RTOL)


def test_two_process_finetune_shares_rollouts_and_its_update_equals_one_process(runs: dict[str, Any]) -> None:
    from dmpc.apps import finetune as ft
    from dmpc.apps.progress import ProgressView

    work = runs["work"]
    assert sorted(p.name for p in (work / "F").iterdir()) == ["checkpoint.json", "checkpoint.safetensors",
                                                              "finetune_state.safetensors", "returns.json",
                                                              "returns.png"]
    state = load_file(str(work / "F" / "finetune_state.safetensors"))
    history = json.loads((work / "F" / "returns.json").read_text())
    assert len(history) == 1 and history[0]["episodes"] == 2  # one env per rank, both in the buffer
    assert int(state["buffer.seg_len"].sum()) == history[0]["env_steps"] == state["buffer.rows"].shape[0]
    # the update on that buffer, in one process: the same weights up to float summation order
    run = ft._Finetune(ft.FinetuneConfig(checkpoint=str(work / "prior"), out=str(work / "F1"), **FINETUNE))
    try:
        run.buffer.load_tensors(state)
        run._train(*run._weighted(run._in_range(run.buffer.windows(run.returns_spec, run.layout))), ProgressView(False))
        one = {f"model.{k}": v for k, v in run.model.state_dict().items()}
    finally:
        run.close()
    prior = load_checkpoint(work / "prior", "cpu", weights="ema").wrapper.model.state_dict()
    assert _max_diff(one, {k: v for k, v in state.items() if k.startswith("model.")}) < FT_WEIGHT_ATOL
    assert _max_diff(one, {f"model.{k}": v for k, v in prior.items()}) > 10 * FT_WEIGHT_ATOL  # it did train


# -- bad input under torchrun's environment (refused before any process group is joined) ----------
@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    from test_train import _write_dataset

    _write_dataset(tmp_path / "d.h5", n_episodes=3, length=9)  # 2 windows of 8 steps per episode
    return tmp_path / "d.h5"


def _launched(monkeypatch: pytest.MonkeyPatch, world: int, rank: int = 0) -> None:
    monkeypatch.setenv("WORLD_SIZE", str(world))
    monkeypatch.setenv("RANK", str(rank))
    monkeypatch.setenv("LOCAL_RANK", str(rank))


def _train_args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--dataset", str(dataset), "--out", str(out), "--horizon", "7", "--steps", "2",
            "--model-kwargs", json.dumps(TRAIN["model_kwargs"]), "--device", "cpu", "--val-fraction", "0", *extra]


@pytest.mark.parametrize(("world", "extra", "backend", "message"), [
    (8, ["--batch-size", "8"], None, "world size 8 is larger than the 6 training windows; launch at most 6 processes"),
    (4, ["--batch-size", "30"], None, "batch_size: 30 is not divisible by the world size 4 (every rank computes an "
                                    "equal shard of each minibatch)"),
    (2, ["--batch-size", "8"], "nccl", "DMPC_DIST_BACKEND: backend 'nccl' is not available in this torch build "
                                       "(available: gloo)"),
    (2, ["--batch-size", "8"], "mpi", "DMPC_DIST_BACKEND: unknown backend 'mpi'; valid: auto, gloo, nccl"),
])
def test_bad_launch_is_one_line_exit_2_and_leaves_the_old_run(
        world: int, extra: list[str], backend: str | None, message: str, dataset: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run"
    assert run_cli(*_train_args(dataset, out, "--batch-size", "6")).returncode == 0  # an earlier run in out
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _launched(monkeypatch, world)
    if backend is not None:
        monkeypatch.setenv(distributed.BACKEND_VAR, backend)
    res = run_cli(*_train_args(dataset, out, "--overwrite", *extra))
    assert res.returncode == 2 and res.stderr == f"dmpc train: error: {message}\n", res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing written, nothing removed
    _launched(monkeypatch, world, rank=1)  # the other ranks exit with the same code, silently
    res = run_cli(*_train_args(dataset, out, "--overwrite", *extra))
    assert res.returncode == 2 and res.stderr == "" and res.stdout == ""


def test_bad_launch_of_train_reward_finetune_and_train_policy(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from test_reward_models import go2_like_dataset

    go2_like_dataset(tmp_path / "labels.h5")
    _launched(monkeypatch, 3)
    res = run_cli("train-reward", "--dataset", str(tmp_path / "labels.h5"), "--out", str(tmp_path / "rm"),
                  "--label", "mech_energy", "--horizon", "5", "--batch-size", "16", "--no-progress")
    assert res.returncode == 2 and res.stderr == ("dmpc train-reward: error: batch_size: 16 is not divisible by "
                                                  "the world size 3 (every rank computes an equal shard of each "
                                                  "minibatch)\n"), res.stderr
    assert not (tmp_path / "rm").exists()
    res = run_cli("finetune", "--checkpoint", "unused", "--out", str(tmp_path / "ft"), "--envs", "2",
                  "--batch-size", "12", "--top-k", "4", "--no-progress")
    assert res.returncode == 2 and res.stderr == ("dmpc finetune: error: world size 3 is larger than the 2 envs "
                                                  "(each process rolls out at least one); launch at most 2 "
                                                  "processes\n"), res.stderr
    assert not (tmp_path / "ft").exists()
    # train-policy is one process only: refused rather than run as 3 copies writing the same files
    res = run_cli("train-policy", "--dataset", str(tmp_path / "labels.h5"), "--out", str(tmp_path / "dp"))
    assert res.returncode == 2 and res.stderr == ("dmpc train-policy: error: train-policy is not data-parallel: "
                                                  "launched with world size 3; run it as one process (dmpc train, "
                                                  "train-reward and finetune run under torchrun)\n"), res.stderr
    assert not (tmp_path / "dp").exists()
    _launched(monkeypatch, 3, rank=1)
    res = run_cli("train-policy", "--dataset", str(tmp_path / "labels.h5"), "--out", str(tmp_path / "dp"))
    assert res.returncode == 2 and res.stderr == "" and not (tmp_path / "dp").exists()


def test_rank_arithmetic(monkeypatch: pytest.MonkeyPatch) -> None:
    ranks = [distributed.Dist(rank=r, world_size=3) for r in range(3)]
    assert [d.shard(12) for d in ranks] == [slice(0, 4), slice(4, 8), slice(8, 12)]
    assert [list(d.split(7)) for d in ranks] == [[0, 1, 2], [3, 4], [5, 6]]
    one = distributed.Dist()
    assert one.shard(5) == slice(0, 5) and list(one.split(4)) == [0, 1, 2, 3] and not one.active
    assert distributed.context("cpu") == one  # outside torchrun: one plain process
    _launched(monkeypatch, 2, rank=2)
    with pytest.raises(DmpcError, match="RANK / WORLD_SIZE: rank 2 of world size 2 is not a valid pair"):
        distributed.context("cpu")
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(DmpcError, match="WORLD_SIZE: expected an integer"):
        distributed.context("cpu")
