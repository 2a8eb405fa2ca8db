"""Collection throughput of ``dmpc collect``: env steps/s and episodes/min with 1 and 2 workers.

    python benchmarks/bench_collect.py                          # Go2, 8 episodes x 5 s, workers 1 and 2
    python benchmarks/bench_collect.py --episodes 16 --seconds 10 --workers 1 2 --start-method spawn
    python benchmarks/bench_collect.py --json results.json
    python benchmarks/bench_collect.py --randomize 1 --workers 2 --no-baseline     # under the paper's DR

Each row is one real :func:`dmpc.apps.collect.collect` run into a fresh file in a temp directory
(worker start, env construction, the demonstrator, pickling episodes back to the main process and
the fsynced HDF5 writes all included; the progress bar is off). ``baseline`` runs the same specs
through ``Go2Recipe.run`` in this process (env + demonstrator + recording arrays, no file, no
workers): the upper bound of one worker. The table title shows the 1-minute load average: on a
shared machine, other processes take CPUs from the workers. Steps are
50 Hz control steps (4 physics substeps each). Episodes that fall end early, so steps/s is the
fairer number; both are reported. ``CPU s`` adds this process's and its workers' CPU time, so
``steps/CPU-s`` is the cost of a step independent of how busy the machine is; on an idle machine,
2 workers should approach twice the 1-worker steps/s.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from dmpc.apps.collect import CollectOptions, _start_method, collect, get_recipe, run_episode


def cpu_seconds() -> float:
    """CPU time of this process plus its finished children (workers), user + system."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def baseline(seconds: float, episodes: int, seed: int, randomize: float = 0.0) -> dict[str, Any]:
    """Env + demonstrator steps/s in-process (arrays recorded, nothing written), the same specs."""
    recipe = get_recipe("go2")
    opts = CollectOptions.build(recipe, out="unused.h5", episodes=episodes, seconds=seconds, seed=seed,
                                randomize=randomize)
    steps, t0, c0 = 0, time.perf_counter(), cpu_seconds()
    for i in range(episodes):
        steps += run_episode(recipe, opts, recipe.spec(opts, i), None).length
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    return {"mode": "baseline (run_episode, no file)", "workers": 1, "episodes": episodes, "steps": steps,
            "seconds": dt, "cpu_s": cpu, "steps_per_s": steps / dt, "episodes_per_min": 60 * episodes / dt}


def run(episodes: int, seconds: float, workers: int, seed: int, start_method: str, tmp: Path,
        randomize: float = 0.0) -> dict[str, Any]:
    path = tmp / f"bench_w{workers}.h5"
    t0, c0 = time.perf_counter(), cpu_seconds()
    res = collect(path, episodes, seconds=seconds, workers=workers, seed=seed, progress=False,
                  start_method=start_method, randomize=randomize)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    mode = f"collect ({_start_method(start_method)} workers)" if workers > 1 else "collect (in-process)"
    return {"mode": mode, "workers": workers,
            "episodes": res.written, "steps": res.steps, "seconds": wall, "cpu_s": cpu, "steps_per_s": res.steps / wall,
            "episodes_per_min": 60 * res.written / wall, "falls": res.falls,
            "file_mb": path.stat().st_size / 2**20}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start-method", default="auto", choices=["auto", "fork", "spawn", "forkserver"])
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--randomize", type=float, default=0.0, help="fraction of episodes under domain randomization")
    p.add_argument("--json", type=Path, help="also write the rows here")
    args = p.parse_args(argv)

    rows = [] if args.no_baseline else [baseline(args.seconds, args.episodes, args.seed, args.randomize)]
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            rows.append(run(args.episodes, args.seconds, w, args.seed, args.start_method, Path(tmp), args.randomize))

    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"dmpc collect, Go2: {args.episodes} episodes x {args.seconds:g} s, randomize "
                        f"{args.randomize:g}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    for col in ("mode", "workers", "episodes", "steps", "wall s", "steps/s", "episodes/min", "CPU s", "steps/CPU-s",
                "falls", "file MB"):
        table.add_column(col, justify="left" if col == "mode" else "right")
    for r in rows:
        table.add_row(r["mode"], str(r["workers"]), str(r["episodes"]), str(r["steps"]), f"{r['seconds']:.2f}",
                      f"{r['steps_per_s']:,.0f}", f"{r['episodes_per_min']:.1f}", f"{r['cpu_s']:.1f}",
                      f"{r['steps'] / max(r['cpu_s'], 1e-9):,.0f}", str(r.get("falls", "-")),
                      f"{r['file_mb']:.1f}" if "file_mb" in r else "-")
    Console(width=150).print(table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
