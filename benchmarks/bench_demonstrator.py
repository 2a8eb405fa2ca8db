"""Benchmark the scripted Go2 demonstrator: stability and velocity tracking.

Two tables:

1. Stability: N episodes of ``--seconds`` (20 s) under nominal dynamics, each with a command drawn
   uniformly from the demonstrator's range (vx in [-1, 1], vy in [-0.5, 0.5], yaw rate in [-1, 1]) and
   gait parameters from ``Demonstrator.sample_params`` with the base height drawn in [0.18, 0.30] m.
   Reports the fraction of episodes without a fall.
2. Tracking over a command grid (vx in {-1, -0.5, 0.5, 1} x vy in {-0.5, 0, 0.5} x yaw in {-1, 0, 1}
   x base height in {0.20, 0.25, 0.30}: 108 episodes of ``--grid-seconds``), default gait parameters.
   Velocities are averaged after the first second; relative errors are |v - v_cmd| / |v_cmd| over the
   commanded non-zero components (planar speed and yaw rate), absolute errors in m/s and rad/s.

    python benchmarks/bench_demonstrator.py                      # full run (a few minutes on 2 cores)
    python benchmarks/bench_demonstrator.py --episodes 20 --grid-seconds 5   # quick look
"""

from __future__ import annotations

import argparse
import itertools
import time
from multiprocessing import Pool
from typing import Any

import numpy as np

from dmpc.robots.go2.demonstrator import Demonstrator, run_episode
from dmpc.robots.go2.env import Go2Env

VX = (-1.0, -0.5, 0.5, 1.0)
VY = (-0.5, 0.0, 0.5)
YAW = (-1.0, 0.0, 1.0)
HEIGHTS = (0.20, 0.25, 0.30)


def _stability_job(args: tuple[int, float, float, bool]) -> dict[str, Any]:
    i, seconds, h_lo, randomized = args
    rng = np.random.default_rng(10_000 + i)
    cmd = rng.uniform([-1.0, -0.5, -1.0], [1.0, 0.5, 1.0])
    params = Demonstrator.sample_params(rng)
    params["base_height"] = float(rng.uniform(h_lo, 0.30))
    env = Go2Env(randomization={"enabled": randomized})
    demo = Demonstrator(env.config)
    r = run_episode(env, demo, cmd, seconds=seconds, seed=i, **params)
    return {"fell": r["fell"], "cmd": cmd, "height": params["base_height"], "steps": r["steps"],
            "friction": env.params.friction}


def _grid_job(args: tuple[tuple[float, float, float, float], float]) -> dict[str, Any]:
    (vx, vy, yaw, h), seconds = args
    env = Go2Env()
    demo = Demonstrator(env.config)
    r = run_episode(env, demo, (vx, vy, yaw), seconds=seconds, seed=0, base_height=h)
    v_err = float(np.linalg.norm(r["mean_vel"] - np.array([vx, vy])))
    w_err = abs(r["mean_yaw_rate"] - yaw)
    return {
        "cmd": (vx, vy, yaw), "height": h, "fell": r["fell"], "v_err": v_err, "w_err": w_err,
        "v_rel": v_err / float(np.hypot(vx, vy)), "w_rel": w_err / abs(yaw) if yaw else float("nan"),
        "mean_height": r["mean_height"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100, help="stability episodes")
    ap.add_argument("--seconds", type=float, default=20.0, help="stability episode length (s)")
    ap.add_argument("--grid-seconds", type=float, default=20.0, help="tracking episode length (s)")
    ap.add_argument("--min-height", type=float, default=0.18, help="lowest base height of the stability draw")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--randomized", action="store_true",
                    help="also run the stability episodes under the paper's domain randomization")
    args = ap.parse_args()

    t0 = time.time()
    with Pool(args.workers) as pool:
        stab = pool.map(_stability_job, [(i, args.seconds, args.min_height, False) for i in range(args.episodes)])
        stab_dr = (
            pool.map(_stability_job, [(i, args.seconds, args.min_height, True) for i in range(args.episodes)])
            if args.randomized
            else []
        )
        t1 = time.time()
        grid_jobs = [(c, args.grid_seconds) for c in itertools.product(VX, VY, YAW, HEIGHTS)]
        grid = pool.map(_grid_job, grid_jobs)
    t2 = time.time()

    ok = sum(not r["fell"] for r in stab)
    print(f"## Stability ({args.episodes} episodes x {args.seconds:g} s, random commands in range, "
          f"heights [{args.min_height:g}, 0.30] m, nominal dynamics; {t1 - t0:.0f} s)")
    print("| episodes | without fall | fraction |")
    print("|---|---|---|")
    print(f"| {args.episodes} | {ok} | {ok / max(args.episodes, 1):.3f} |")
    for r in stab:
        if r["fell"]:
            print(f"  fell: cmd {np.round(r['cmd'], 2)} height {r['height']:.3f} at step {r['steps']}")
    if stab_dr:
        ok_dr = sum(not r["fell"] for r in stab_dr)
        low = [r for r in stab_dr if r["friction"] < 0.3]
        print(f"| {args.episodes} under domain randomization | {ok_dr} | {ok_dr / args.episodes:.3f} |")
        print(f"  (of which friction < 0.3: {len(low)} episodes, {sum(r['fell'] for r in low)} falls)")

    print(f"\n## Tracking ({len(grid)} grid episodes x {args.grid_seconds:g} s; {t2 - t1:.0f} s)")
    print("| base height | episodes | falls | planar |v-v_cmd| m/s | planar rel. err | yaw |w-w_cmd| rad/s "
          "| yaw rel. err (yaw != 0) | mean height m |")
    print("|---|---|---|---|---|---|---|---|")
    for h in (*HEIGHTS, None):
        rows = [r for r in grid if h is None or r["height"] == h]
        good = [r for r in rows if not r["fell"]]
        falls = len(rows) - len(good)

        def mean(key: str, rs: list[dict[str, Any]] = good) -> float:
            vals = [r[key] for r in rs if not np.isnan(r[key])]
            return float(np.mean(vals)) if vals else float("nan")

        label = "all" if h is None else f"{h:.2f}"
        print(f"| {label} | {len(rows)} | {falls} | {mean('v_err'):.3f} | {mean('v_rel'):.3f} | {mean('w_err'):.3f} "
              f"| {mean('w_rel'):.3f} | {mean('mean_height'):.3f} |")
    for r in grid:
        if r["fell"]:
            print(f"  fell: cmd {r['cmd']} height {r['height']:.2f}")
    print("\nper vx (all heights, episodes without fall):")
    print("| vx | planar rel. err | yaw abs err |")
    print("|---|---|---|")
    for vx in VX:
        rs = [r for r in grid if r["cmd"][0] == vx and not r["fell"]]
        print(f"| {vx:+.1f} | {np.mean([r['v_rel'] for r in rs]):.3f} | {np.mean([r['w_err'] for r in rs]):.3f} |")


if __name__ == "__main__":
    main()
