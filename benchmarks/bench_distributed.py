"""Data-parallel `dmpc train` under torchrun: equivalence with one process, and steps/s for 1 vs 2 processes.

    python benchmarks/bench_distributed.py                        # Go2 layout, paper UNet, H=11, B=64, 40 steps
    python benchmarks/bench_distributed.py --batch-size 256 --steps 60 --dataset data/go2.h5
    python benchmarks/bench_distributed.py --json results.json
    python benchmarks/bench_distributed.py --device auto          # two GPUs: one per rank, NCCL

Every row is a fresh launch of this file as a worker (``python bench_distributed.py --worker`` for one
process, ``python -m torch.distributed.run --standalone --nproc_per_node=2 bench_distributed.py --worker``
for two) calling :func:`dmpc.apps.train.train` with the same config and seed; a callback stamps every
optimizer step, and steps/s is taken over the steps after ``--warmup`` up to the one before the last
(the last step validates and saves). Each process runs 1 torch thread unless the row says otherwise.

1. Equivalence: 2 processes with the global batch B (B/2 windows per rank) against 1 process with
   batch B, same seed: every rank draws the same minibatch, so the runs differ only by the order of
   the float summation in the averaged gradient. Printed: the max abs and max relative difference of
   the per-step training loss (log_every=1) and the max abs difference of the final raw and EMA
   weights, against the tolerance the test suite uses (tests/test_distributed.py).
2. Throughput: steps/s and windows/s; ``vs 1p`` is the ratio to the 1-process, 1-thread row of the
   same invocation. On a 2-core machine two processes have at most two cores between them, also
   used by the gloo all_reduce; a 1-process run with 2 threads is shown as the other way to use
   them. The table title gives the 1-minute load average before and after: the machine may be
   shared with other work, which takes cores from the rows unevenly.

Without ``--dataset`` a synthetic Go2-layout dataset (smooth random signals, 60 columns) is written
to a temp folder; nothing is written into the checkout.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()
#: the suite's bound on the final weights' max abs difference (tests/test_distributed.py, WEIGHT_ATOL)
WEIGHT_ATOL = 1e-5
#: the suite's bound on the relative difference of a logged loss (LOSS_RTOL)
LOSS_RTOL = 1e-5


def synthetic_dataset(path: Path, episodes: int, length: int, seed: int) -> None:
    """Go2-layout episodes of smooth random signals (sums of sinusoids), 50 Hz."""
    from dmpc.io.dataset import DatasetWriter, Episode
    from dmpc.robots.go2 import layout

    lay = layout()
    rng = np.random.default_rng(seed)
    t = np.arange(length + 1)[:, None] * 0.02
    with DatasetWriter(path, lay, {"control_dt": 0.02}, mode="create") as writer:
        for _ in range(episodes):
            freq, phase = rng.uniform(0.5, 3.0, (2, lay.dim)), rng.uniform(0, 2 * np.pi, (2, lay.dim))
            x = (np.sin(2 * np.pi * freq[0] * t + phase[0]) + 0.5 * np.sin(2 * np.pi * freq[1] * t + phase[1]))
            x = x.astype(np.float32)
            state, action = x[:, lay.indices("state")], x[:length, lay.indices("action")]
            zeros = np.zeros(length, dtype=np.float32)
            writer.add_episode(Episode(observations=state, actions=action, rewards=zeros, terminations=zeros,
                                       truncations=zeros, state=state, action=action))


def worker(spec_path: str) -> None:
    """One process of a row (rank 0 writes the step stamps next to the run folder)."""
    import torch

    from dmpc.apps.distributed import is_main_process
    from dmpc.apps.train import TrainConfig, train

    spec = json.loads(Path(spec_path).read_text())
    torch.set_num_threads(int(spec["threads"]))
    stamps: list[float] = []
    train(TrainConfig(**spec["train"]), progress=False, callback=lambda step, loss: stamps.append(time.perf_counter()))
    if is_main_process():
        Path(spec["stamps"]).write_text(json.dumps(stamps))


def launch(name: str, procs: int, threads: int, train_cfg: dict[str, Any], tmp: Path, warmup: int) -> dict[str, Any]:
    """One row: a fresh launch; returns its steps/s, loss curve and final state."""
    from safetensors.torch import load_file

    spec = {"train": {**train_cfg, "out": str(tmp / name)}, "threads": threads, "stamps": str(tmp / f"{name}.json")}
    (tmp / f"{name}.spec.json").write_text(json.dumps(spec))
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(var, None)
    head = [sys.executable] if procs == 1 else [sys.executable, "-m", "torch.distributed.run", "--standalone",
                                                f"--nproc_per_node={procs}"]
    res = subprocess.run([*head, str(HERE), "--worker", str(tmp / f"{name}.spec.json")], env=env,
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"row {name} failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
    stamps = json.loads(Path(spec["stamps"]).read_text())
    steps = len(stamps)
    lo, hi = warmup - 1, steps - 2  # stamps[i] is the end of step i + 1; the last step validates and saves
    rate = (hi - lo) / (stamps[hi] - stamps[lo])
    log = [json.loads(line) for line in (tmp / name / "train_log.jsonl").read_text().splitlines()]
    state = load_file(str(tmp / name / "train_state.safetensors"))
    return {"name": name, "procs": procs, "threads": threads, "batch": train_cfg["batch_size"],
            "per_rank": train_cfg["batch_size"] // procs, "steps_per_s": rate,
            "windows_per_s": rate * train_cfg["batch_size"], "loss": [h["loss"] for h in log], "state": state}


def max_abs(a: dict[str, Any], b: dict[str, Any], prefix: str) -> float:
    keys = [k for k in a if k.startswith(prefix)]
    assert keys and keys == [k for k in b if k.startswith(prefix)]
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in keys)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--dataset", help="an HDF5 episode file; default: a synthetic Go2-layout one")
    ap.add_argument("--batch-size", type=int, default=64, help="global batch B of the equivalence pair")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=5, help="steps left out of the rate")
    ap.add_argument("--horizon", type=int, default=11)
    ap.add_argument("--model-kwargs", default="{}", help="JSON; default: the paper-size UNet")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="'cpu' (gloo), or 'auto' / 'cuda': one GPU per rank (NCCL)")
    ap.add_argument("--json", help="write the rows (no tensors) here")
    args = ap.parse_args()
    if args.worker:
        worker(args.worker)
        return
    if args.batch_size % 2 or not 1 <= args.warmup < args.steps - 2:
        raise SystemExit("--batch-size must be even and 1 <= --warmup < --steps - 2")
    with tempfile.TemporaryDirectory(prefix="dmpc-bench-ddp-") as tmp_name:
        tmp = Path(tmp_name)
        dataset = args.dataset
        if dataset is None:
            dataset = str(tmp / "go2_synthetic.h5")
            synthetic_dataset(Path(dataset), episodes=32, length=200, seed=args.seed)
        cfg = {"dataset": str(Path(dataset).resolve()), "horizon": args.horizon, "steps": args.steps,
               "batch_size": args.batch_size, "warmup_steps": 5, "log_every": 1, "val_every": 10 ** 9,
               "save_every": 10 ** 9, "seed": args.seed, "device": args.device,
               "model_kwargs": json.loads(args.model_kwargs)}
        load0 = os.getloadavg()[0]
        rows = [launch("1p_1t", 1, 1, cfg, tmp, args.warmup),
                launch("2p_1t", 2, 1, cfg, tmp, args.warmup),
                launch("1p_2t", 1, 2, cfg, tmp, args.warmup),
                launch("2p_1t_2B", 2, 1, {**cfg, "batch_size": 2 * args.batch_size}, tmp, args.warmup)]
        load1 = os.getloadavg()[0]
    one, two = rows[0], rows[1]
    d_loss = [abs(a - b) for a, b in zip(one["loss"], two["loss"], strict=True)]
    r_loss = [abs(a - b) / max(abs(a), 1e-12) for a, b in zip(one["loss"], two["loss"], strict=True)]
    d_model, d_ema = max_abs(one["state"], two["state"], "model."), max_abs(one["state"], two["state"], "ema.")
    print(f"\nEquivalence: 2 processes x B/{2} = {args.batch_size // 2} vs 1 process x B = {args.batch_size}, "
          f"seed {args.seed}, {args.steps} steps, H={args.horizon}, device {args.device}\n")
    print("| quantity | max abs diff | max rel diff | tolerance (tests) |\n|---|---|---|---|")
    print(f"| training loss, per step ({len(d_loss)} steps) | {max(d_loss):.2e} | {max(r_loss):.2e} | "
          f"rel {LOSS_RTOL:.0e} |")
    print(f"| final raw weights | {d_model:.2e} | - | abs {WEIGHT_ATOL:.0e} |")
    print(f"| final EMA weights | {d_ema:.2e} | - | abs {WEIGHT_ATOL:.0e} |")
    ok = max(r_loss) < LOSS_RTOL and max(d_model, d_ema) < WEIGHT_ATOL
    print(f"\nwithin tolerance: {'yes' if ok else 'NO'}")
    print(f"\nThroughput (`dmpc train`, device {args.device}, {os.cpu_count()} CPU cores, load average "
          f"{load0:.2f} before, {load1:.2f} after; shared machine: other work may take cores)\n")
    print("| processes | threads / process | global batch | per rank | steps/s | windows/s | steps/s vs 1p |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['procs']} | {r['threads']} | {r['batch']} | {r['per_rank']} | {r['steps_per_s']:.2f} | "
              f"{r['windows_per_s']:.0f} | {r['steps_per_s'] / one['steps_per_s']:.2f} |")
    if args.json:
        keep = [{k: v for k, v in r.items() if k != "state"} for r in rows]
        Path(args.json).write_text(json.dumps({"rows": keep, "loss_max_abs": max(d_loss), "loss_max_rel": max(r_loss),
                                               "weights_max_abs": d_model, "ema_max_abs": d_ema,
                                               "load": [load0, load1]}, indent=1))
    if not (math.isfinite(d_model) and ok):
        sys.exit(1)


if __name__ == "__main__":
    main()
