"""The paper's Table I: six objectives x (Diffusion Policy, candidates, reward planning, constraints), executed.

    python benchmarks/bench_table1.py --policy go2_walk_policy       # the protocol: 64 envs x 1,000 steps
    python benchmarks/bench_table1.py --envs 8 --steps 250 --only "Joint Vel"   # a quick look at one row

Each cell runs `dmpc run`'s machinery (lockstep clock, batched envs, fixed seeds) on the objective's
shipped task and reports the objective's penalty as the robot EXECUTED it: minus the mean of the
objective's reward term over windows of executed steps (summary ``reward_terms_executed``). As in the
paper, each row is scaled on its own: a cell's number is its penalty divided by the largest penalty
in the row (raw penalties are in the second table). Beside the paper's six rows, "Balancing (calm)" is
the balancing objective planned by tasks/balance_calm.yaml (a joint-velocity term beside the balance
term) and scored by the same balance term. Columns:

  DP             the Diffusion Policy baseline (--policy; skipped without one): actions only, so no
                 reward guidance and no state constraints
  Cn R✗ C✗       n candidates ranked by the task reward, no guidance, no projection; C1 R✗ C✗ is the
                 prior's own sample, i.e. no planning (planner=baseline is the same run), and the
                 tracking reference of the paper's 97 % rule
  Cn R✓ C✗       the same with reward guidance
  C1 R✗ C✓       one candidate, projection on the task's constraint set
  C10 R✓ C✓      the full planner

Beside every cell the tracking kept, exp-kernel linear / yaw tracking over the C1 R✗ C✗ run's
(``tracking_lin_exp``, ``tracking_yaw_exp``), is in the third table: the paper keeps both >= 97 %.
``--noise`` adds the C1 R✗ C✗ cell again with other seeds, the scale of what "beyond noise" means.
Results land in runs/bench/table1/<row>/<column>/; the tables are printed and written to
runs/bench/table1/table.md (and, with --docs, to docs/table1.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from dmpc.apps.evaluate import run_one
from dmpc.errors import DmpcError
from dmpc.task import load_task

# (row, task, overrides that isolate the objective, the objective's reward key)
ROWS: list[tuple[str, str, list[str], str]] = [
    ("Joint Vel", "tasks/joint_regularization.yaml", ["rewards.joint_acc.weight=0"], "joint_vel"),
    ("Joint Acc", "tasks/joint_regularization.yaml", ["rewards.joint_vel.weight=0"], "joint_acc"),
    ("Joint Pos (N)", "tasks/joint_position_neg.yaml", [], "rear_calf"),
    ("Joint Pos (P)", "tasks/joint_position_pos.yaml", [], "rear_calf"),
    ("Balancing", "tasks/balance.yaml", [], "balance"),
    ("Balancing (calm)", "tasks/balance_calm.yaml", [], "balance"),  # + joint velocity: less rocking
    ("Energy", "tasks/energy.yaml", [], "energy"),
]


REFERENCE = "C1 R✗ C✗"


def cell(n: int, guidance: bool, projection: bool) -> list[str]:
    return [f"planner.n_candidates={n}", f"planner.guidance={str(guidance).lower()}",
            f"planner.projection={str(projection).lower()}"]


def columns(policy: str | None) -> list[tuple[str, list[str]]]:
    cols: list[tuple[str, list[str]]] = []
    if policy:
        cols.append(("DP", ["planner=diffusion_policy", f"planner.policy_checkpoint={policy}"]))
    cols += [(f"C{n} R✗ C✗", cell(n, False, False)) for n in (1, 10, 100)]  # C1 R✗ C✗ first: the reference
    cols += [(f"C{n} R✓ C✗", cell(n, True, False)) for n in (1, 10, 100)]
    cols += [("C1 R✗ C✓", cell(1, False, True)), ("C10 R✓ C✓", cell(10, True, True))]
    return cols


def run_cell(task_file: str, overrides: list[str], out: Path) -> dict[str, Any]:
    """The cell's summary: run now, or reused from ``out`` when a finished run there had these overrides
    and the same resolved task (an interrupted table resumes; a cell of another size, seed or weight in
    the same folder, or one run before its task file was edited, is re-run)."""
    task = load_task(task_file, overrides)
    summary, stored = out / "summary.json", out / "task.json"
    if summary.is_file():
        done = json.loads(summary.read_text())
        same_task = stored.is_file() and json.loads(stored.read_text()) == json.loads(json.dumps(task.config))
        if done.get("overrides") == overrides and same_task:
            return done
        why = "another task config" if done.get("overrides") == overrides else \
            f"other overrides ({' '.join(done.get('overrides') or [])})"
        print(f"{out}: holds a run with {why}; running again", flush=True)
        shutil.rmtree(out)
    run_one(task, out, overrides)
    return json.loads(summary.read_text())


def slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text.replace("✓", "on").replace("✗", "off")).strip("_")


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=64, help="batched envs per cell (the paper: 1,000)")
    p.add_argument("--steps", type=int, default=1000, help="control steps per env (the paper: 3,000)")
    p.add_argument("--policy", default=None, help="a Diffusion Policy checkpoint (dmpc train-policy) for the DP column")
    p.add_argument("--only", default=None, help="only the rows whose name contains this")
    p.add_argument("--columns", default=None, help="only the columns whose name contains one of these (comma list)")
    p.add_argument("--noise", action="store_true", help="add C1 R✗ C✗ with other seeds (the noise scale)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--override", nargs="*", default=[], help="extra task overrides for every cell (key=value), "
                   "e.g. a calibrated weight: rewards.energy.weight=1.0")
    p.add_argument("--out", default="runs/bench/table1")
    p.add_argument("--docs", action="store_true", help="also write docs/table1.md")
    args = p.parse_args()

    cols = columns(args.policy)
    if args.noise:
        cols.append(("C1 R✗ C✗ other seeds", [*cell(1, False, False), f"seed={args.seed + 1000}"]))
    if args.columns:
        wanted = [w.strip() for w in args.columns.split(",")]
        cols = [c for c in cols if c[0] == REFERENCE or any(w in c[0] for w in wanted)]
    cols.sort(key=lambda c: c[0] != REFERENCE)  # the reference runs first
    root = Path(args.out)
    seconds = args.steps * 0.02
    raw: dict[str, dict[str, float | None]] = {}
    kept: dict[str, dict[str, str]] = {}
    t0 = time.perf_counter()
    for row, task_file, row_ov, key in ROWS:
        if args.only and args.only not in row:
            continue
        raw[row], kept[row] = {}, {}
        ref: dict[str, Any] | None = None
        for col, col_ov in cols:
            ov = [*row_ov, *col_ov, *args.override, f"run.episodes={args.envs}", f"run.num_envs={args.envs}",
                  f"run.seconds={seconds}", "run.live=false"]
            if not any(o.startswith("seed=") for o in ov):
                ov.append(f"seed={args.seed}")
            t = time.perf_counter()
            data = run_cell(task_file, ov, root / slug(row) / slug(col))
            value = data["reward_terms_executed"].get(key)
            raw[row][col] = None if value is None else -float(value)
            if col == REFERENCE:
                ref = data
            assert ref is not None
            lin = data["tracking_lin_exp"] / ref["tracking_lin_exp"]
            yaw = data["tracking_yaw_exp"] / ref["tracking_yaw_exp"]
            upright = f" ({data['stability']:.0%} up)" if data["stability"] < 1 else ""
            kept[row][col] = f"{lin:.0%} / {yaw:.0%}{upright}"
            print(f"{row:16s} {col:22s} penalty {raw[row][col]!s:>22s}  tracking kept {kept[row][col]:>18s}  "
                  f"{time.perf_counter() - t:6.0f} s", flush=True)
    names = [c for c, _ in cols]
    scaled, unscaled, tracking = [], [], []
    for row, values in raw.items():
        top = max((v for v in values.values() if v is not None), default=None)
        best = min((v for c, v in values.items() if v is not None and "other seeds" not in c), default=None)

        def show(v: float | None, top: float | None = top, best: float | None = best) -> str:
            if v is None or not top:
                return "-"
            text = f"{v / top:.3f}"
            return f"**{text}**" if v == best else text

        scaled.append([row, *(show(values.get(c)) for c in names)])
        unscaled.append([row, *("-" if values.get(c) is None else f"{values[c]:.4g}" for c in names)])
        tracking.append([row, *(kept[row].get(c, "-") for c in names)])
    lines = [f"Table I as executed: {args.envs} envs x {args.steps} steps per cell, seed {args.seed}, lockstep; "
             f"{time.perf_counter() - t0:.0f} s in all on this machine.", "",
             "Penalty, each row scaled by its largest value (smaller is better; bold: the best planner cell):", "",
             *table(["objective", *names], scaled), "", "Raw penalties (minus the executed reward term):", "",
             *table(["objective", *names], unscaled), "",
             f"Tracking kept vs {REFERENCE}, no planning (exp-kernel linear / yaw; upright when below 100 %):", "",
             *table(["objective", *names], tracking)]
    root.mkdir(parents=True, exist_ok=True)
    (root / "table.md").write_text("\n".join(lines) + "\n")
    if args.docs:
        command = f"python benchmarks/bench_table1.py --envs {args.envs} --steps {args.steps}"
        command += f" --policy {args.policy}" if args.policy else ""
        body = "\n".join(lines)
        Path("docs/table1.md").write_text(f"# Table I, as executed\n\nCommand: `{command}`\n\n{body}\n")
    print("\n".join(lines))


if __name__ == "__main__":
    try:
        main()
    except DmpcError as exc:  # a bad task file or override: one line, as the CLI does (finished cells stay on disk)
        print(f"bench_table1: error: {exc}", file=sys.stderr)
        sys.exit(2)
