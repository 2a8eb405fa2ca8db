"""Sweeps, what `dmpc run TASK -m a=1,2 b=x,y` does: one closed-loop run per combination, compared.

    combos, swept = sweep_combinations(["rewards.energy.weight=0,0.01"])
    rows = run_sweep(task_file, overrides, sweep_dir)        # every job, then one row per job

Every combination is composed and validated first (a bad value fails before any job starts). Then
Hydra's multirun launches the jobs, through its basic launcher, ``hydra/launcher=joblib`` (local,
parallel), ``hydra/launcher=submitit_slurm`` or any other installed launcher. Hydra never sees the
task file: its primary config is a file written here holding only the job index, and each job
composes its combination through :func:`dmpc.task.load_task` like a single run.

Jobs write into ``<sweep dir>/<job number>/``. A job is done when its folder holds a readable
``summary.json`` of the same resolved task (``task.sha256``), so re-running an interrupted sweep
resumes it, and editing the task re-runs what it changed. A failed job leaves ``error.txt``.
At the end ``comparison.csv`` and ``comparison.png`` cover every run; each reward term's *effect*
is its change against the first run (the reference), planned and executed side by side.
"""

from __future__ import annotations

import csv
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from dmpc.apps.evaluate import run_one
from dmpc.config import check_task_file, hydra_message, split_overrides
from dmpc.errors import DmpcError
from dmpc.io.files import atomic_write_text, disk_errors, ensure_dir
from dmpc.task import load_task

SUMMARY_KEYS = ("stability", "velocity_error", "energy_per_meter", "mean_power", "violation_planned_max",
                "violation_executed_max", "plan_latency_ms_p50", "plan_latency_ms_p99", "control_rate_hz_planner")
PLAN_FILE = "sweep.json"


def sweep_combinations(overrides: list[str]) -> tuple[list[list[str]], list[str]]:
    """Every combination of the sweep overrides, in the order Hydra's basic sweeper launches them
    (job ``i`` gets combination ``i``), and the keys that are swept."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        raise DmpcError(f"overrides: {hydra_message(exc)}") from None
    task_overrides = [o for o in parsed if not o.get_key_element().startswith("hydra")]
    swept = [o.get_key_element() for o in task_overrides if o.is_sweep_override()]
    batches = BasicSweeper.split_arguments(task_overrides, None)
    return [list(c) for batch in batches for c in batch], swept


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


def label(combo: list[str], swept: list[str]) -> str:
    """A run's name in tables: its whole ``key=value`` of every swept key."""
    keys = tuple(swept)
    parts = [c for c in combo if c.lstrip("+~").split("=", 1)[0] in keys]
    return ",".join(parts) or "default"


def default_sweep_dir(name: str, overrides: list[str]) -> Path:
    digest = hashlib.sha256(json.dumps(sorted(overrides)).encode()).hexdigest()[:8]
    return (Path("runs") / name / f"sweep-{digest}").resolve()


def plan_sweep(task_file: str | Path, overrides: list[str], sweep_dir: Path | None,
               allow_env: bool = False) -> dict[str, Any]:
    """Compose and validate every combination; write ``sweep.json`` into the sweep folder; the plan."""
    task_overrides, hydra_overrides = split_overrides(overrides)
    combos, swept = sweep_combinations(task_overrides)
    tasks = [load_task(task_file, combo, allow_env=allow_env) for combo in combos]  # fail before any job
    folder = sweep_dir.resolve() if sweep_dir is not None else default_sweep_dir(tasks[0].spec.name, overrides)
    plan = {"task_file": str(check_task_file(task_file)), "combos": combos,
            "labels": [label(c, swept) for c in combos], "digests": [task_digest(t.config) for t in tasks],
            "allow_env": bool(allow_env), "hydra_overrides": hydra_overrides, "sweep_dir": str(folder)}
    ensure_dir(folder)
    atomic_write_text(folder / PLAN_FILE, json.dumps(plan, indent=2))
    return plan


def done_jobs(plan: dict[str, Any]) -> list[int]:
    folder = Path(plan["sweep_dir"])
    return [i for i, d in enumerate(plan["digests"]) if job_done(folder / str(i), d)]


def launch(sweep_dir: Path, n_jobs: int, hydra_overrides: list[str]) -> None:
    """Run Hydra's multirun over the job indices 0..n_jobs-1; each job calls :func:`hydra_job`."""
    import hydra

    with tempfile.TemporaryDirectory(prefix="dmpc-sweep-") as conf_dir:
        (Path(conf_dir) / "dmpc_sweep.yaml").write_text(f"_dmpc_sweep: {json.dumps(str(sweep_dir))}\n_dmpc_job: 0\n")
        argv = [
            "dmpc-run", "--config-path", conf_dir, "--config-name", "dmpc_sweep", "--multirun",
            f"hydra.sweep.dir={sweep_dir}", "hydra.sweep.subdir=${hydra:job.num}", "hydra.job.chdir=false",
            "hydra/job_logging=disabled", "hydra/hydra_logging=disabled", "hydra.output_subdir=null",
            "_dmpc_job=" + ",".join(str(i) for i in range(n_jobs)), *hydra_overrides,
        ]
        main = hydra.main(version_base="1.3", config_path=None, config_name=None)(hydra_job)
        old = sys.argv
        sys.argv = argv
        try:
            main()
        finally:
            sys.argv = old


def hydra_job(cfg: Any) -> float | None:
    """One sweep job (runs in the launcher's process): its combination -> load_task -> run, unless done."""
    sweep_dir = Path(str(cfg._dmpc_sweep))
    index = int(cfg._dmpc_job)
    plan = json.loads((sweep_dir / PLAN_FILE).read_text())
    combo, digest = plan["combos"][index], plan["digests"][index]
    out = sweep_dir / str(index)
    if job_done(out, digest):
        print(f"skip [{out.name}] (done before) {' '.join(combo)}")
        return None
    ensure_dir(out)
    with disk_errors(out):
        for stale in ("summary.json", "error.txt"):
            (out / stale).unlink(missing_ok=True)
    try:
        task = load_task(plan["task_file"], combo, allow_env=bool(plan.get("allow_env")))
        if task_digest(task.config) != digest:
            raise DmpcError(f"{Path(plan['task_file']).name} changed while the sweep ran; run it again")
        atomic_write_text(out / "task.sha256", digest + "\n")
        summary = run_one(task, out, combo, video=task.spec.run.video)
    except DmpcError as exc:
        atomic_write_text(out / "error.txt", str(exc) + "\n")
        print(f"dmpc run: {out.name}: error: {exc}", file=sys.stderr)
        return None
    ev = summary.measure("velocity_error")
    print(f"done [{out.name}] {' '.join(combo)}: stability {summary.stability:.0%}, "
          f"E_v {'n/a' if ev is None else f'{ev:.1%}'}")
    return summary.stability


def collect_sweep(sweep_dir: Path, labels: list[str], digests: list[str]) -> list[dict[str, Any]]:
    """One row per sweep job (in job order): its label, status, key measures and per-term values.

    ``planned:T`` / ``executed:T`` are term T's mean planned and executed values; ``effect_planned:T``
    / ``effect_executed:T`` their change against the first run that finished (the reference).
    """
    rows = []
    for index, name in enumerate(labels):
        folder = sweep_dir / str(index)
        row: dict[str, Any] = {"run": name, "folder": str(folder)}
        if job_done(folder, digests[index]):
            data = json.loads((folder / "summary.json").read_text())
            row["status"] = "done"
            row.update({k: data.get(k) for k in SUMMARY_KEYS})
            row.update({f"planned:{k}": v for k, v in data.get("reward_terms_planned", {}).items()})
            row.update({f"executed:{k}": v for k, v in data.get("reward_terms_executed", {}).items()})
        else:
            err = folder / "error.txt"
            row["status"] = "error: " + err.read_text().strip() if err.is_file() else "missing"
        rows.append(row)
    ref = next((r for r in rows if r["status"] == "done"), None)
    if ref is not None:
        for r in rows:
            for k in [k for k in r if k.startswith(("planned:", "executed:"))]:
                base = ref.get(k)
                if isinstance(base, (int, float)) and isinstance(r[k], (int, float)):
                    r[f"effect_{k}"] = r[k] - base
    return rows


def write_comparison(rows: list[dict[str, Any]], sweep_dir: Path) -> list[str]:
    """``comparison.csv`` and ``comparison.png`` of the rows; returns the CSV's columns."""
    keys = ["run", "status", *SUMMARY_KEYS, "folder"]
    keys += sorted({k for r in rows for k in r if ":" in k})
    text_rows = [{k: r.get(k) for k in keys} for r in rows]
    path = sweep_dir / "comparison.csv"
    with disk_errors(path), path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(text_rows)
    _plot(rows, sweep_dir / "comparison.png")
    return keys


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Bars per run: stability, E_v, energy, latency, and each term's planned and executed value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    done = [r for r in rows if r["status"] == "done"]
    if not done:
        return
    metrics = [m for m in ("stability", "velocity_error", "energy_per_meter", "plan_latency_ms_p99")
               if any(r.get(m) is not None for r in done)]
    terms = sorted({k.split(":", 1)[1] for r in done for k in r if k.startswith("planned:")})
    panels = len(metrics) + len(terms)
    fig, axes = plt.subplots(1, panels, figsize=(3.2 * panels, 3.4), squeeze=False)
    x = np.arange(len(done))
    labels = [r["run"] for r in done]
    for ax, m in zip(axes[0], metrics, strict=False):
        ax.bar(x, [r.get(m) or 0.0 for r in done], color="tab:blue")
        ax.set_title(m)
    for ax, t in zip(axes[0][len(metrics):], terms, strict=True):
        ax.bar(x - 0.2, [r.get(f"planned:{t}") or 0.0 for r in done], 0.4, label="planned")
        ax.bar(x + 0.2, [r.get(f"executed:{t}") or 0.0 for r in done], 0.4, label="executed")
        ax.set_title(f"reward {t}")
        ax.legend(fontsize=6)
    for ax in axes[0]:
        ax.set_xticks(x, labels, rotation=60, ha="right", fontsize=7)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
