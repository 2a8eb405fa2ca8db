"""Plot base height over time from `dmpc run` results folders (steps.csv), e.g. the height transition.

    dmpc run tasks/height_transition.yaml run.seconds=10 --out runs/bench/height_transition
    python benchmarks/plot_height_trace.py runs/bench/height_transition runs/bench/targets/walk --target 0.18
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="results folders holding steps.csv")
    p.add_argument("--target", type=float, default=None, help="draw the target height (m)")
    p.add_argument("--out", type=Path, default=None, help="PNG path (default: <first run>/height.png)")
    args = p.parse_args()
    fig, ax = plt.subplots(figsize=(6, 3))
    for run in args.runs:
        rows = [r for r in csv.DictReader((run / "steps.csv").open()) if r["episode"] == "0"]
        t = [float(r["time"]) for r in rows]
        h = [float(r["base_height"]) for r in rows]
        ax.plot(t, h, label=run.name)
        after = [x for x, s in zip(h, t, strict=True) if s > 3.0]
        if after:
            print(f"{run}: mean base height after 3 s = {sum(after) / len(after):.3f} m")
    if args.target is not None:
        ax.axhline(args.target, color="k", ls="--", lw=1, label=f"target {args.target:g} m")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("base height (m)")
    ax.legend(fontsize=8)
    out = args.out or args.runs[0] / "height.png"
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(f"plot: {out}")


if __name__ == "__main__":
    main()
