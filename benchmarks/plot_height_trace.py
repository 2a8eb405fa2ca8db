"""Plot base height over time from `dmpc run` results folders (steps.csv), e.g. the height transition.

    dmpc run tasks/height_transition.yaml run.episodes=4 run.num_envs=4 --out runs/bench/height_transition
    python benchmarks/plot_height_trace.py runs/bench/height_transition --target 0.18 --switch 4

Every episode of a run is drawn (thin), with the mean over episodes (thick); the table printed gives
the mean height over time windows, before and after ``--switch``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="results folders holding steps.csv")
    p.add_argument("--target", type=float, default=None, help="draw the target height (m)")
    p.add_argument("--switch", type=float, default=None, help="draw the time (s) the target changes")
    p.add_argument("--out", type=Path, default=None, help="PNG path (default: <first run>/height.png)")
    args = p.parse_args()
    fig, ax = plt.subplots(figsize=(6, 3))
    for n, run in enumerate(args.runs):
        rows = list(csv.DictReader((run / "steps.csv").open()))
        episodes: dict[str, list[tuple[float, float]]] = {}
        for r in rows:
            episodes.setdefault(r["episode"], []).append((float(r["time"]), float(r["base_height"])))
        color = f"C{n}"
        for trace in episodes.values():
            ax.plot([t for t, _ in trace], [h for _, h in trace], color=color, lw=0.5, alpha=0.4)
        t_all = np.array([t for trace in episodes.values() for t, _ in trace])
        h_all = np.array([h for trace in episodes.values() for _, h in trace])
        grid, at = np.unique(t_all, return_inverse=True)
        mean = np.bincount(at, weights=h_all) / np.bincount(at)  # mean height over episodes at each time
        ax.plot(grid, mean, color=color, lw=2, label=f"{run.name} (mean of {len(episodes)})")
        edges = [1.0, 2.0, 4.0, 5.0, 6.0, 8.0, float(grid.max()) + 1e-6]
        cells = []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            sel = (t_all >= a) & (t_all < b)
            if sel.any():
                cells.append(f"[{a:g}, {b:.0f}) s: {h_all[sel].mean():.3f} m")
        print(f"{run}: " + "; ".join(cells))
    if args.switch is not None:
        ax.axvline(args.switch, color="grey", ls=":", lw=1, label=f"switch at {args.switch:g} s")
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
