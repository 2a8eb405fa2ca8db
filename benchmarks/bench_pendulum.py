"""The paper's pendulum-impact balancing test, planned vs not: success rate per release angle.

    python benchmarks/bench_pendulum.py --trials 50          # 60 and 90 deg, 50 trials each per column
    python benchmarks/bench_pendulum.py --trials 10 --angles 60 --columns plan,no-plan
    python benchmarks/bench_pendulum.py --override checkpoint=go2_walk_2880   # another prior, every column

A 3.8 kg bob on a 1.2 m pendulum (a real MuJoCo body, ``env.impact``) is released so that it strikes
the trunk at its lowest point at ``--strike`` s while the robot walks the balance task (0.5 m/s
forward, the task's pushes removed). Half the trials are struck from the left, half from the right.
A trial fails, as in the paper, when the robot falls or stays below 0.2 m/s for more than 2 s after
the strike. Columns: ``plan`` (the balance task with the default planner), ``plan-paper`` (the same
with the paper's guidance update, which docs/runtime.md advises for push recovery) and ``no-plan``
(planner=baseline: the prior's own sample, 1 candidate, no guidance or projection). Each cell is run
through `dmpc run`'s machinery (lockstep clock, batched envs); results land in runs/bench/pendulum/.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections import defaultdict
from pathlib import Path

from dmpc.apps.evaluate import run_one
from dmpc.errors import DmpcError
from dmpc.task import load_task

COLUMNS = {"plan": [], "plan-paper": ["planner.guidance_mode=paper"], "no-plan": ["planner=baseline"]}
TASK = "tasks/balance.yaml"


def trials(steps_csv: Path, strike: float, stall_s: float = 2.0, slow: float = 0.2) -> list[tuple[bool, bool]]:
    """(fell, stalled) per episode of a run's steps.csv."""
    rows: dict[int, list[dict[str, str]]] = defaultdict(list)
    with steps_csv.open() as f:
        for r in csv.DictReader(f):
            rows[int(r["episode"])].append(r)
    out = []
    for ep in sorted(rows):
        fell = any(r["fallen"] == "1" or r["fall_strict"] == "1" for r in rows[ep])
        slow_since, stalled = None, False
        for r in rows[ep]:
            t = float(r["time"])
            if t <= strike:
                continue
            if (float(r["vx"]) ** 2 + float(r["vy"]) ** 2) ** 0.5 < slow:
                slow_since = t if slow_since is None else slow_since
                stalled = stalled or t - slow_since > stall_s
            else:
                slow_since = None
        out.append((fell, stalled))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=50, help="trials per angle and column (half from each side)")
    p.add_argument("--angles", default="60,90", help="release angles in degrees")
    p.add_argument("--columns", default=",".join(COLUMNS), help=f"a subset of {', '.join(COLUMNS)}")
    p.add_argument("--strike", type=float, default=3.0, help="strike time (s after reset)")
    p.add_argument("--after", type=float, default=3.0, help="seconds simulated after the strike")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/bench/pendulum")
    p.add_argument("--override", nargs="*", default=[], help="extra task overrides for every cell (key=value), "
                   "e.g. checkpoint=go2_walk_2880")
    args = p.parse_args()
    cols = [c.strip() for c in args.columns.split(",")]
    bad = [c for c in cols if c not in COLUMNS]
    if bad:
        p.error(f"--columns: unknown column '{bad[0]}'; choices: {', '.join(COLUMNS)}")
    angles = [float(a) for a in args.angles.split(",")]
    half = max(1, args.trials // 2)
    for col in cols:  # a bad override is reported before the first cell runs
        load_task(TASK, [*COLUMNS[col], *args.override])
    results: dict[tuple[float, str], list[tuple[bool, bool]]] = {}
    t0 = time.perf_counter()
    for angle in angles:
        for col in cols:
            res: list[tuple[bool, bool]] = []
            for k, side in enumerate(("left", "right")):
                ov = [*COLUMNS[col], *args.override, "env.push.times_s=[]", f"env.impact.angle_deg={angle}",
                      f"env.impact.side={side}", f"env.impact.time_s={args.strike}",
                      f"run.seconds={args.strike + args.after}", f"run.episodes={half}", f"run.num_envs={half}",
                      "run.live=false", f"seed={args.seed + k}"]
                out = Path(args.out) / f"{angle:g}deg_{col}_{side}"
                t = time.perf_counter()
                run_one(load_task(TASK, ov), out, ov)
                res += trials(out / "steps.csv", args.strike)
                print(f"{angle:g} deg {col:10s} {side:5s}: {sum(not f and not s for f, s in res[-half:])}/{half} ok "
                      f"({time.perf_counter() - t:.0f} s)", flush=True)
            results[(angle, col)] = res
    lines = [f"Pendulum impact, {2 * half} trials per cell (half per side), strike at {args.strike} s, "
             f"{args.after} s after; {time.perf_counter() - t0:.0f} s in all.", "",
             "| release | " + " | ".join(f"{c}: success (falls / stalls)" for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for angle in angles:
        cells = []
        for col in cols:
            res = results[(angle, col)]
            ok = sum(not f and not s for f, s in res)
            cells.append(f"{ok / len(res):.2f} ({sum(f for f, _ in res)} / {sum(s and not f for f, s in res)})")
        lines.append(f"| {angle:g} deg | " + " | ".join(cells) + " |")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    try:
        main()
    except DmpcError as exc:  # a bad override: one line, as the CLI does
        print(f"bench_pendulum: error: {exc}", file=sys.stderr)
        sys.exit(2)
