"""`dmpc run TASK [key=value ...] [-m]`: closed-loop Diffusion-MPC episodes, one run or a Hydra sweep.

Single run: compose + validate the task, load the checkpoint, run the episodes with a live view,
write ``summary.json`` and ``steps.csv`` to the results folder, print the summary.

Sweep (``-m``): every combination of the sweep overrides is composed and validated first (a bad
value fails before any job starts); then Hydra's multirun launches the jobs, through the basic
launcher, or ``hydra/launcher=joblib`` (local, parallel), ``hydra/launcher=submitit_slurm`` or any
other installed launcher. Jobs write into ``<sweep dir>/<override dirname>``; a job whose folder
already holds a ``summary.json`` is skipped, so re-running an interrupted sweep resumes it. At the
end a comparison table (``comparison.csv``) and a plot (``comparison.png``) cover every run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from dmpc.cli import command, console
from dmpc.errors import DmpcError

SUMMARY_KEYS = ("stability", "velocity_error", "energy_per_meter", "mean_power", "violation_planned_max",
                "violation_executed_max", "plan_latency_ms_p50", "plan_latency_ms_p99", "control_rate_hz_planner")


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
    from dmpc.task import load_task

    if args.multirun:
        return _sweep(args)
    task = load_task(args.task, args.overrides, allow_env=args.allow_env)
    out = args.out or _default_out(task.spec.name, task.spec.run.output_dir)
    summary = run_one(task, out, args.overrides, live=args.live and task.spec.run.live and sys.stdout.isatty(),
                      video=args.video or task.spec.run.video)
    print_summary(summary, out)
    return 0


def _default_out(name: str, configured: str | None) -> Path:
    if configured:
        return Path(configured)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path("runs") / name / stamp
    i = 1
    while out.exists():  # two runs started in the same second get their own folders
        out = Path("runs") / name / f"{stamp}-{i}"
        i += 1
    return out


def run_one(task: Any, out: Path, overrides: list[str], *, live: bool = False, video: bool = False) -> Any:
    """Load the planner for ``task`` and run its episodes into ``out``; returns the EpisodeSummary."""
    from dmpc import robots
    from dmpc.apps.evaluate import run_episodes
    from dmpc.apps.planner import build_planner, load_task_checkpoint

    loaded = load_task_checkpoint(task, task.spec.planner.device)
    planner = build_planner(task, loaded)
    try:
        robots.config_class(task.spec.robot).coerce(task.spec.env)
    except DmpcError as exc:
        raise DmpcError(f"env: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    (out / "task.json").write_text(json.dumps(task.config, indent=2))

    def factory(env_cfg: dict[str, Any]) -> Any:
        return robots.make(task.spec.robot, env_cfg)

    if live:
        from dmpc.cli.live import LiveView

        with LiveView(task.spec.name, task.spec.run.episodes) as view:
            summary = run_episodes(task, planner, out, env_factory=factory, overrides=overrides, on_tick=view.update)
    else:
        summary = run_episodes(task, planner, out, env_factory=factory, overrides=overrides)
    if video:
        _render_video(task, planner, out)
    return summary


def _render_video(task: Any, planner: Any, out: Path) -> None:
    from dmpc import robots
    from dmpc.mpc.runtime import MPCController
    from dmpc.robots.go2.render import render_episode

    controller = MPCController.from_spec(planner.sampler, planner.layout, task.spec.planner, seed=task.spec.seed)
    import numpy as np
    import torch

    def policy(obs: Any, info: dict[str, Any]) -> Any:
        state = torch.as_tensor(np.asarray(info["state"])[None], dtype=torch.float32, device=planner.device)
        if controller.tick == 0:
            controller.reset(state)
        return controller.act(state)[0].cpu().numpy()

    env = robots.make(task.spec.robot, task.spec.env)
    try:
        render_episode(env, policy, min(task.spec.run.seconds, 10.0), out / "episode0.mp4")
    finally:
        controller.close()
        env.close()


def print_summary(summary: Any, out: Path) -> None:
    from rich.table import Table

    s = summary
    table = Table(title=f"dmpc run: {s.task} ({s.episodes} episodes x {s.seconds:g} s)", show_header=False)
    table.add_column("measure", style="bold")
    table.add_column("value")

    def fmt(v: float | None, spec: str = ".3f") -> str:
        return "n/a" if v is None else format(v, spec)

    table.add_row("stability (no fall)", f"{s.stability:.0%} ({s.episodes - s.falls}/{s.episodes})")
    table.add_row("velocity error E_v", fmt(s.velocity_error, ".1%"))
    table.add_row("energy per meter (J/m)", fmt(s.energy_per_meter, ".1f"))
    table.add_row("mean mechanical power (W)", fmt(s.mean_power, ".1f"))
    for name, v in s.reward_terms_planned.items():
        ex = s.reward_terms_executed.get(name)
        table.add_row(f"reward {name} (planned / executed)", f"{v:.4g} / {fmt(ex, '.4g')}")
    table.add_row("constraint violation max (planned / executed)",
                  f"{s.violation_planned_max:.2e} / {s.violation_executed_max:.2e}")
    table.add_row("plan latency p50 / p99 (ms)", f"{s.plan_latency_ms_p50:.1f} / {s.plan_latency_ms_p99:.1f}")
    if s.plan_latency_warm_ms_p50 is not None and s.plan_latency_warm_ms_p99 is not None:
        table.add_row("  warm-started plans only (ms)",
                      f"{s.plan_latency_warm_ms_p50:.1f} / {s.plan_latency_warm_ms_p99:.1f}")
    table.add_row("control rate sustained at p99 (Hz)", f"{s.control_rate_hz_planner:.1f}")
    table.add_row("plans (cold) / non-finite", f"{s.plans} ({s.cold_plans}) / {s.nonfinite_plans}")
    table.add_row("results", str(out))
    console().print(table)


# -- sweeps ----------------------------------------------------------------------------------
def sweep_combinations(overrides: list[str]) -> tuple[list[list[str]], list[str]]:
    """Every combination of the sweep overrides, in the order Hydra's basic sweeper launches them
    (job ``i`` gets combination ``i``), and the keys that are swept."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        from dmpc.config import hydra_message

        raise DmpcError(f"overrides: {hydra_message(exc)}") from None
    task_overrides = [o for o in parsed if not o.get_key_element().startswith("hydra")]
    swept = [o.get_key_element() for o in task_overrides if o.is_sweep_override()]
    batches = BasicSweeper.split_arguments(task_overrides, None)
    return [list(c) for batch in batches for c in batch], swept


def _label(combo: list[str], swept: list[str]) -> str:
    """A run's name in tables: its values of the swept keys."""
    keys = tuple(swept)
    parts = [c for c in combo if c.lstrip("+~").split("=", 1)[0] in keys]
    return ",".join(parts) or "default"


def task_digest(config: dict[str, Any]) -> str:
    """A short hash of a resolved task: a sweep job is done only for the task it was run with."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def job_done(folder: Path, digest: str) -> bool:
    """True when ``folder`` holds a readable summary.json of a run of the task with ``digest``."""
    stamp, summary = folder / "task.sha256", folder / "summary.json"
    if not (stamp.is_file() and summary.is_file()) or stamp.read_text().strip() != digest:
        return False
    try:
        json.loads(summary.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False
    return True


def _sweep(args: argparse.Namespace) -> int:
    """Compose and validate every combination, then let Hydra's launcher run one job per combination.

    Hydra never sees the task file: its primary config is a file dmpc writes, holding only the job
    index that selects a combination from ``sweep.json``; each job composes its task through the
    same checked path as a single run (:func:`dmpc.task.load_task`).
    """
    from dmpc.config import check_task_file, split_overrides
    from dmpc.task import load_task

    task_overrides, hydra_overrides = split_overrides(args.overrides)
    combos, swept = sweep_combinations(task_overrides)
    tasks = [load_task(args.task, combo, allow_env=args.allow_env) for combo in combos]  # fail before any job
    path = check_task_file(args.task)
    digest = hashlib.sha256(json.dumps(sorted(args.overrides)).encode()).hexdigest()[:8]
    sweep_dir = (args.out or Path("runs") / tasks[0].spec.name / f"sweep-{digest}").resolve()
    digests = [task_digest(t.config) for t in tasks]
    done = [i for i in range(len(combos)) if job_done(sweep_dir / _job_dirname(i), digests[i])]
    if done:
        print(f"dmpc run: resuming sweep in {sweep_dir}: {len(done)} of {len(combos)} runs already done")
    from dmpc.io.files import atomic_write_text, ensure_dir

    ensure_dir(sweep_dir)
    plan = {"task_file": str(path), "combos": combos, "digests": digests, "allow_env": bool(args.allow_env)}
    atomic_write_text(sweep_dir / "sweep.json", json.dumps(plan, indent=2))
    _launch_hydra(sweep_dir, len(combos), hydra_overrides)
    rows = collect_sweep(sweep_dir, [_label(c, swept) for c in combos], digests)
    print_comparison(rows, sweep_dir)
    missing = [r for r in rows if r["status"] != "done"]
    return 1 if missing else 0


def _job_dirname(index: int) -> str:
    """The folder of sweep job ``index`` (Hydra's job number), inside the sweep folder."""
    return str(index)


def _launch_hydra(sweep_dir: Path, n_jobs: int, hydra_overrides: list[str]) -> None:
    """Run Hydra's multirun over the job indices 0..n_jobs-1; each job calls :func:`_hydra_job`."""
    import tempfile

    import hydra

    with tempfile.TemporaryDirectory(prefix="dmpc-sweep-") as conf_dir:
        (Path(conf_dir) / "dmpc_sweep.yaml").write_text(f"_dmpc_sweep: {json.dumps(str(sweep_dir))}\n_dmpc_job: 0\n")
        argv = [
            "dmpc-run", "--config-path", conf_dir, "--config-name", "dmpc_sweep", "--multirun",
            f"hydra.sweep.dir={sweep_dir}", "hydra.sweep.subdir=${hydra:job.num}", "hydra.job.chdir=false",
            "hydra/job_logging=disabled", "hydra/hydra_logging=disabled", "hydra.output_subdir=null",
            "_dmpc_job=" + ",".join(str(i) for i in range(n_jobs)), *hydra_overrides,
        ]
        main = hydra.main(version_base="1.3", config_path=None, config_name=None)(_hydra_job)
        old = sys.argv
        sys.argv = argv
        try:
            main()
        finally:
            sys.argv = old


def _hydra_job(cfg: Any) -> float | None:
    """One sweep job (runs in the launcher's process): its combination -> load_task -> run, unless done."""
    from dmpc.io.files import atomic_write_text
    from dmpc.task import load_task

    sweep_dir = Path(str(cfg._dmpc_sweep))
    index = int(cfg._dmpc_job)
    plan = json.loads((sweep_dir / "sweep.json").read_text())
    combo, digest = plan["combos"][index], plan["digests"][index]
    out = sweep_dir / _job_dirname(index)
    if job_done(out, digest):
        print(f"skip [{out.name}] (done before) {' '.join(combo)}")
        return None
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "error.txt"):
        (out / stale).unlink(missing_ok=True)
    try:
        task = load_task(plan["task_file"], combo, allow_env=bool(plan.get("allow_env")))
        if task_digest(task.config) != digest:
            raise DmpcError(f"{Path(plan['task_file']).name} changed while the sweep ran; run it again")
        atomic_write_text(out / "task.sha256", digest + "\n")
        summary = run_one(task, out, combo, live=False, video=task.spec.run.video)
    except DmpcError as exc:
        atomic_write_text(out / "error.txt", str(exc) + "\n")
        print(f"dmpc run: {out.name}: error: {exc}", file=sys.stderr)
        return None
    ev = "n/a" if summary.velocity_error is None else f"{summary.velocity_error:.1%}"
    print(f"done [{out.name}] {' '.join(combo)}: stability {summary.stability:.0%}, E_v {ev}")
    return summary.stability


def collect_sweep(sweep_dir: Path, labels: list[str], digests: list[str]) -> list[dict[str, Any]]:
    """One row per sweep job (in job order): its label, status and the summary's key measures."""
    rows = []
    for index, label in enumerate(labels):
        folder = sweep_dir / _job_dirname(index)
        row: dict[str, Any] = {"run": label, "folder": str(folder)}
        summary = folder / "summary.json"
        if job_done(folder, digests[index]):
            data = json.loads(summary.read_text())
            row["status"] = "done"
            row.update({k: data.get(k) for k in SUMMARY_KEYS})
            row.update({f"reward:{k}": v for k, v in data.get("reward_terms_executed", {}).items()})
        else:
            err = folder / "error.txt"
            row["status"] = "error: " + err.read_text().strip() if err.is_file() else "missing"
        rows.append(row)
    return rows


def print_comparison(rows: list[dict[str, Any]], sweep_dir: Path) -> None:
    import csv

    from rich.table import Table

    keys = ["run", "status", *SUMMARY_KEYS, "folder"]
    extra = sorted({k for r in rows for k in r if k.startswith("reward:")})
    keys += extra
    with (sweep_dir / "comparison.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in keys})
    table = Table(title=f"sweep: {sweep_dir}")
    shown = ["run", "status", "stability", "velocity_error", "energy_per_meter", "plan_latency_ms_p99", *extra]
    for k in shown:
        table.add_column(k.replace("reward:", ""))
    for r in rows:
        table.add_row(*[_cell(r.get(k)) for k in shown])
    console().print(table)
    _plot(rows, sweep_dir / "comparison.png")


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["status"] == "done"]
    if not done:
        return
    metrics = [m for m in ("stability", "velocity_error", "energy_per_meter", "plan_latency_ms_p99")
               if any(r.get(m) is not None for r in done)]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3.2), squeeze=False)
    labels = [r["run"] for r in done]
    for ax, m in zip(axes[0], metrics, strict=True):
        ax.bar(range(len(done)), [r.get(m) or 0.0 for r in done], color="tab:blue")
        ax.set_title(m)
        ax.set_xticks(range(len(done)), labels, rotation=60, ha="right", fontsize=7)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
