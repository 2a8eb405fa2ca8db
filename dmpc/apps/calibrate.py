"""Calibrate a reward weight the way the paper sets its Table I weights: the strongest setting that keeps
velocity tracking within a fraction of the no-planning baseline's.

    result = calibrate("tasks/energy.yaml", "rewards.energy.weight", [0.005, 0.01, 0.02, 0.05], keep=0.97)
    result.chosen          # "rewards.energy.weight=0.02" (or None when no value keeps tracking)

1. The reference: the task under ``planner=baseline`` (one candidate, no guidance, no projection),
   run once; its tracking measures (``tracking_lin_exp``, ``tracking_yaw_exp``: mean exp(-err^2 /
   0.25), the robot's metrics) are the bar.
2. A sweep (the Hydra multirun machinery of :mod:`dmpc.apps.sweep`, resumable) over the values.
3. The chosen value: the one of largest magnitude whose every tracking measure is at least
   ``keep`` times the reference's. Written as an override file (``calibrated.yaml``) beside the table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dmpc.apps import sweep
from dmpc.apps.evaluate import run_one
from dmpc.errors import DmpcError
from dmpc.io.files import atomic_write_text, ensure_dir
from dmpc.task import load_task

TRACKING = ("tracking_lin_exp", "tracking_yaw_exp")


@dataclass
class CalibrationResult:
    """The reference's tracking, one row per value, and the value chosen (None: none kept tracking)."""

    param: str
    keep: float
    reference: dict[str, float]
    rows: list[dict[str, Any]] = field(default_factory=list)
    chosen: str | None = None
    folder: Path | None = None
    measures: tuple[str, ...] = TRACKING


def _tracking(summary: dict[str, Any], measures: tuple[str, ...]) -> dict[str, float]:
    out = {k: summary.get(k) for k in measures}
    if any(v is None for v in out.values()):
        missing = [k for k, v in out.items() if v is None]
        raise DmpcError(f"--measures: the run's summary has no {', '.join(missing)} (the robot's metrics name "
                        f"what it measures; dmpc layout and docs/add-a-robot.md)")
    return {k: float(v) for k, v in out.items()}  # type: ignore[arg-type]


def calibrate(task_file: str | Path, param: str, values: list[float], *, keep: float = 0.97,
              overrides: list[str] | None = None, out: Path | None = None,
              reference: list[str] | None = None, measures: tuple[str, ...] = TRACKING) -> CalibrationResult:
    """Sweep ``param`` over ``values`` and choose the strongest that keeps tracking (see the module doc).

    ``measures`` are the summary's tracking measures (higher is better) that must each stay at least
    ``keep`` times the reference's.
    """
    if not 0.0 < keep <= 1.0:
        raise DmpcError(f"--keep-tracking: a fraction in (0, 1], got {keep}")
    if not values:
        raise DmpcError("--range: give at least one value")
    base = list(overrides or [])
    task = load_task(task_file, base)
    folder = ensure_dir(out or Path("runs") / task.spec.name / f"calibrate-{param.replace('.', '_')}")
    ref_overrides = [*base, *(reference or ["planner=baseline"])]
    ref_task = load_task(task_file, ref_overrides)
    ref_dir, digest = folder / "reference", sweep.task_digest(ref_task.config)
    if not sweep.job_done(ref_dir, digest):  # resumable like the sweep: done once per resolved task
        run_one(ref_task, ref_dir, ref_overrides)
        atomic_write_text(ref_dir / "task.sha256", digest + "\n")
    ref_tracking = _tracking(json.loads((ref_dir / "summary.json").read_text()), measures)
    plan = sweep.plan_sweep(task_file, [*base, f"{param}=" + ",".join(repr(float(v)) for v in values)],
                            folder / "sweep")
    sweep.launch(Path(plan["sweep_dir"]), len(plan["combos"]), plan["hydra_overrides"])
    rows = sweep.collect_sweep(Path(plan["sweep_dir"]), plan["labels"], plan["digests"])
    result = CalibrationResult(param=param, keep=keep, reference=ref_tracking, folder=folder, measures=measures)
    best: tuple[float, str] | None = None
    for value, row in zip(values, rows, strict=True):
        entry: dict[str, Any] = {"value": float(value), "status": row["status"]}
        if row["status"] == "done":
            summary = json.loads((Path(row["folder"]) / "summary.json").read_text())
            tr = _tracking(summary, measures)
            ratios = {k: tr[k] / ref_tracking[k] if ref_tracking[k] > 0 else float("inf") for k in measures}
            entry.update({**tr, **{f"{k}_ratio": r for k, r in ratios.items()},
                          "keeps": all(r >= keep for r in ratios.values()),
                          "executed": summary.get("reward_terms_executed", {})})
            if entry["keeps"] and (best is None or abs(value) > best[0]):
                best = (abs(value), f"{param}={float(value)!r}")
        result.rows.append(entry)
    result.chosen = None if best is None else best[1]
    atomic_write_text(folder / "calibration.json", json.dumps({
        "param": param, "keep": keep, "reference": ref_tracking, "rows": result.rows, "chosen": result.chosen,
        "overrides": base}, indent=2, default=str))
    if result.chosen is not None:
        atomic_write_text(folder / "calibrated.yaml", f"# dmpc calibrate: strongest {param} keeping tracking >= "
                                                      f"{keep:g} x the no-planning baseline\n"
                                                      f"overrides:\n  - {result.chosen}\n")
    return result


def default_param(task_file: str | Path, overrides: list[str]) -> tuple[str, float]:
    """The weight of the task's first reward term that is not velocity tracking, and its value."""
    task = load_task(task_file, overrides)
    for name, r in task.spec.rewards.items():
        if "tracking" not in r.term:
            return f"rewards.{name}.weight", r.weight
    raise DmpcError(f"--param: {Path(task_file).name} has no reward term besides tracking; name one with --param")


def best_found(result: CalibrationResult) -> str:
    """A line saying which value came closest when none kept tracking."""
    done = [r for r in result.rows if r.get("status") == "done"]
    if not done:
        return "no value ran to the end"
    worst = min(done, key=lambda r: -min(r[f"{k}_ratio"] for k in result.measures))
    ratio = min(worst[f"{k}_ratio"] for k in result.measures)
    return f"the best was {result.param}={worst['value']!r}, tracking {ratio:.3f} x the baseline's"
