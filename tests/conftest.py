"""Shared fixtures and helpers: the repo root, and `dmpc` run in-process.

The suite writes nothing into the checkout: no bytecode caches (here and in subprocesses), no
pytest cache (``-p no:cacheprovider`` in pyproject), every output under ``tmp_path``.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

sys.dont_write_bytecode = True
os.environ["PYTHONDONTWRITEBYTECODE"] = "1"

REPO = Path(__file__).resolve().parent.parent


#: The test files that take longest, heaviest first (seconds on one worker, 2026-12-17, `python -m pytest
#: --durations=0` summed per file: fuzz 59, recorded_plan 43, distributed 33, bad_input 26, collect 23,
#: run 17, finetune 15, train 12, sampler 12, calibrate 11; the other 40 files 2-10 s each, 363 s in all).
#: They are handed to the workers first (``--no-loadscope-reorder`` keeps this order; xdist's default
#: puts files with many tests first, which left the 2-test fuzz file running alone at the end), so that
#: the two workers finish together: 4 min 05 s -> see README for the run after this change.
HEAVY_FIRST = ("test_fuzz.py", "test_recorded_plan.py", "test_distributed.py", "test_bad_input.py",
               "test_collect.py", "test_run.py", "test_finetune.py", "test_train.py", "test_sampler.py",
               "test_calibrate.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The heaviest files first (HEAVY_FIRST), the rest in collection order; a file's tests keep their order."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Every test on one intra-op thread: tiny models and small projections run fastest (and most
    reproducibly) that way, above all on a busy 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@dataclass
class CliResult:
    """What one in-process `dmpc` call printed and returned (the shape of subprocess.CompletedProcess)."""

    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str, cwd: Path | None = None) -> CliResult:
    """Run `dmpc ARGS` in this process (no 6-10 s interpreter + torch start per call); cwd is restored."""
    from dmpc.cli import main

    out, err = io.StringIO(), io.StringIO()
    old = Path.cwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse errors
                code = int(exc.code) if isinstance(exc.code, int) else 2
    finally:
        os.chdir(old)
    return CliResult(code, out.getvalue(), err.getvalue())


def load_benchmark(name: str) -> Any:
    """``benchmarks/<name>.py`` imported as a module (the benchmarks are scripts, not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def point_mass_prior(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny point-mass prior (40 steps of a small U-Net on scripted episodes), H = 11."""
    import torch

    from dmpc.apps.train import TrainConfig, train_on_windows
    from dmpc.robots.point_mass import generate_dataset, point_mass_layout

    out = tmp_path_factory.mktemp("pm") / "ckpt"
    windows = generate_dataset(num_episodes=32, length=24, window=12, stride=4, seed=0)
    cfg = TrainConfig(out=str(out), horizon=11, steps=40, batch_size=64, warmup_steps=2, save_every=40,
                      val_every=40, log_every=20, model="unet",
                      model_kwargs={"channels": 8, "channel_mults": [1, 2], "groups": 4, "emb_dim": 8})
    train_on_windows(windows.to(torch.float32), point_mass_layout(), cfg, dt=0.1)
    return out
