"""`dmpc run TASK [key=value ...] [-m]`: closed-loop Diffusion-MPC episodes, one run or a Hydra sweep.

Single run (:func:`dmpc.apps.evaluate.run_one`): compose + validate the task, load the checkpoint,
run the episodes with a live view, write ``summary.json`` and ``steps.csv`` to the results folder,
print the summary. Sweep (``-m``, :mod:`dmpc.apps.sweep`): one run per combination of the sweep
values, then a comparison table (``comparison.csv``) and plot (``comparison.png``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from dmpc.cli import command, console


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("task", help="task YAML file")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value (a,b,c sweeps with -m)")
    p.add_argument("-m", "--multirun", action="store_true", help="sweep: one run per combination of values")
    p.add_argument("--out", type=Path, help="results folder (single run) or sweep folder (-m)")
    p.add_argument("--no-live", dest="live", action="store_false", help="no live view; print the summary only")
    p.add_argument("--video", action="store_true", help="also render a clip of the first episode")
    p.add_argument("--allow-env", action="store_true",
                   help="let the task read environment variables (${oc.env:NAME}); refused otherwise")


@command("run", "run a task in closed loop (or sweep it with -m) and summarize", _args)
def _run(args: argparse.Namespace) -> int:
    from dmpc.apps.evaluate import run_one
    from dmpc.task import load_task

    if args.multirun:
        return _sweep(args)
    task = load_task(args.task, args.overrides, allow_env=args.allow_env)
    out = args.out or default_out(task.spec.name, task.spec.run.output_dir)
    video = args.video or task.spec.run.video
    if args.live and task.spec.run.live and sys.stdout.isatty():
        from dmpc.cli.live import LiveView

        with LiveView(task.spec.name, task.spec.run.episodes) as view:
            summary = run_one(task, out, args.overrides, on_tick=view.update, video=video)
    else:
        summary = run_one(task, out, args.overrides, video=video)
    print_summary(summary, out, task.spec.robot)
    return 0


def default_out(name: str, configured: str | None) -> Path:
    """The results folder: the task's ``run.output_dir``, else ``runs/<task>/<time>`` (never an existing one)."""
    if configured:
        return Path(configured)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path("runs") / name / stamp
    i = 1
    while out.exists():  # two runs started in the same second get their own folders
        out = Path("runs") / name / f"{stamp}-{i}"
        i += 1
    return out


def _fmt(v: float | None, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def print_summary(summary: Any, out: Path, robot: str = "go2") -> None:
    from rich.table import Table

    from dmpc.apps.evaluate import robot_metrics

    s = summary
    table = Table(title=f"dmpc run: {s.task} ({s.episodes} episodes x {s.seconds:g} s)", show_header=False)
    table.add_column("measure", style="bold")
    table.add_column("value")
    table.add_row("stability (no fall)", f"{s.stability:.0%} ({s.episodes - s.falls}/{s.episodes})")
    labels = getattr(robot_metrics(robot, 1.0), "labels", {})
    for name, value in s.measures.items():
        text, spec = labels.get(name, (name, ".4g"))
        table.add_row(text, _fmt(value, spec))
    for name, v in s.reward_terms_planned.items():
        ex = s.reward_terms_executed.get(name)
        table.add_row(f"reward {name} (planned / executed)", f"{v:.4g} / {_fmt(ex, '.4g')}")
        c = s.reward_contributions.get(name, {})
        if c:
            table.add_row(f"  weight {c['weight']:g} x value, share (planned / executed)",
                          f"{_fmt(c.get('planned_weighted'), '.4g')} ({_fmt(c.get('planned_share'), '.0%')}) / "
                          f"{_fmt(c.get('executed_weighted'), '.4g')} ({_fmt(c.get('executed_share'), '.0%')})")
    read = sorted({f for fields in s.term_fields.values() for f in fields if f in s.consistency_rms})
    for f in read:
        terms = ", ".join(t for t, fields in s.term_fields.items() if f in fields)
        table.add_row(f"plan vs executed RMS: {f} (read by {terms})", f"{s.consistency_rms[f]:.4g}")
    table.add_row("constraint violation max (planned / executed)",
                  f"{s.violation_planned_max:.2e} / {s.violation_executed_max:.2e}")
    if s.violation_executed_settled_max is not None:
        table.add_row("  executed, after the first second", f"{s.violation_executed_settled_max:.2e}")
    table.add_row("plan latency p50 / p99 (ms)", f"{s.plan_latency_ms_p50:.1f} / {s.plan_latency_ms_p99:.1f}")
    if s.plan_latency_warm_ms_p50 is not None and s.plan_latency_warm_ms_p99 is not None:
        table.add_row("  warm-started plans only (ms)",
                      f"{s.plan_latency_warm_ms_p50:.1f} / {s.plan_latency_warm_ms_p99:.1f}")
    table.add_row("control rate sustained at p99 (Hz)", f"{s.control_rate_hz_planner:.1f}")
    if s.clock == "realtime":
        table.add_row("realtime: deadline misses / stale ticks / loop overruns",
                      f"{s.deadline_misses} / {s.stale_ticks} / {s.loop_overruns}")
    table.add_row("plans (cold) / failed", f"{s.plans} ({s.cold_plans}) / {s.nonfinite_plans}")
    if s.failures:
        table.add_row("  failed plans by kind", ", ".join(f"{k} {v}" for k, v in sorted(s.failures.items())))
        table.add_row("  first failure", str(s.first_failure))
    table.add_row("results", f"{out} (latency histogram: latency.png)")
    if s.video:
        table.add_row("video", s.video)
    console().print(table)


def _sweep(args: argparse.Namespace) -> int:
    from dmpc.apps import sweep

    plan = sweep.plan_sweep(args.task, args.overrides, args.out, allow_env=args.allow_env)
    folder = Path(plan["sweep_dir"])
    done = sweep.done_jobs(plan)
    if done:
        print(f"dmpc run: resuming sweep in {folder}: {len(done)} of {len(plan['combos'])} runs already done")
    sweep.launch(folder, len(plan["combos"]), plan["hydra_overrides"])
    rows = sweep.collect_sweep(folder, plan["labels"], plan["digests"])
    print_comparison(rows, folder)
    return 1 if any(r["status"] != "done" for r in rows) else 0


def print_comparison(rows: list[dict[str, Any]], sweep_dir: Path) -> None:
    """The comparison table (also written as comparison.csv / .png): whole run names, effects labelled."""
    from rich.table import Table

    from dmpc.apps.sweep import write_comparison

    write_comparison(rows, sweep_dir)
    terms = sorted({k.split(":", 1)[1] for r in rows for k in r if k.startswith("executed:")})
    table = Table(title=f"sweep: {sweep_dir} (effect = change against the first run)")
    shown = ["run", "status", "stability", "velocity_error", "energy_per_meter", "plan_latency_ms_p99"]
    for k in shown:
        table.add_column(k, overflow="fold")
    for t in terms:
        table.add_column(f"{t} planned / executed", overflow="fold")
        table.add_column(f"{t} effect planned / executed", overflow="fold")
    for r in rows:
        cells = [_cell(r.get(k)) for k in shown]
        for t in terms:
            cells.append(f"{_cell(r.get(f'planned:{t}'))} / {_cell(r.get(f'executed:{t}'))}")
            cells.append(f"{_cell(r.get(f'effect_planned:{t}'))} / {_cell(r.get(f'effect_executed:{t}'))}")
        table.add_row(*cells)
    console().print(table)


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
