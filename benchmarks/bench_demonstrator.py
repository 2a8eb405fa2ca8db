"""Benchmark the scripted Go2 demonstrator: stability, velocity tracking, domain randomization, impacts.

Tables (pick with ``--tables``; ``--randomized`` adds ``commands`` and the randomized stability row):

* ``commands`` -- the paper's evaluation commands (forward 0.5 / 0.7 / 1.0 m/s, backward -0.8 m/s,
  turning at 1 rad/s while walking at 0.5 m/s and on the spot) x nominal dynamics / the paper's full
  domain randomization (``randomization.enabled``, default ``friction_model: isaac_average``),
  ``--episodes`` 20 s episodes each, gait parameters drawn as the data collector draws them
  (``Demonstrator.sample_params``, base height in [0.18, 0.30] m; ``--gait default`` for the default
  gait). Episodes run under ``fall_criterion: base_contact`` so a strict fall does not end them: each
  episode reports both criteria (strict: the env's default, the stability figure; base contact: the
  legged_gym family's). E_v = mean_t ||v_xy - v_cmd|| / ||v_cmd|| over the steps before a strict fall
  (as dmpc's closed-loop summary computes it); E_yaw the same for the yaw rate. Also the demonstrator's
  own cost per step (``act`` only) against the env step, from the same runs.
* ``stability`` -- N episodes with commands drawn uniformly over the demonstrator's range (vx in
  [-1, 1], vy in [-0.5, 0.5], yaw rate in [-1, 1]), sampled gait parameters, nominal dynamics (and the
  randomized row with ``--randomized``).
* ``grid`` -- tracking over a command grid (vx in {-1, -0.5, 0.5, 1} x vy in {-0.5, 0, 0.5} x yaw in
  {-1, 0, 1} x base height in {0.20, 0.25, 0.30}: 108 episodes of ``--grid-seconds``), default gait.
* ``impact`` -- the paper's pendulum test (3.8 kg on 1.2 m, released at 60 and 90 deg) on a robot
  walking at 0.5 m/s: the strike at a time drawn in [4, 6] s from a random side; a trial fails on a fall
  (strict) or a planar speed below 0.2 m/s for more than 2 s after the strike; 10 s episodes.

    python benchmarks/bench_demonstrator.py --randomized --tables commands          # the DR table
    python benchmarks/bench_demonstrator.py                                          # stability + grid
    python benchmarks/bench_demonstrator.py --tables impact --episodes 50            # pendulum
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
COMMANDS: dict[str, tuple[float, float, float]] = {
    "fwd 0.5": (0.5, 0.0, 0.0),
    "fwd 0.7": (0.7, 0.0, 0.0),
    "fwd 1.0": (1.0, 0.0, 0.0),
    "back -0.8": (-0.8, 0.0, 0.0),
    "turn 0.5 + 1 rad/s": (0.5, 0.0, 1.0),
    "turn 1 rad/s on the spot": (0.0, 0.0, 1.0),
}


def _gait(rng: np.random.Generator, mode: str, h_lo: float = 0.18) -> dict[str, float]:
    if mode == "default":
        return {}
    params = Demonstrator.sample_params(rng)
    params["base_height"] = float(rng.uniform(h_lo, 0.30))
    return params


def _command_job(args: tuple[str, int, bool, float, str, int, str]) -> dict[str, Any]:
    name, i, randomized, seconds, gait, seed0, friction_model = args
    cmd = np.asarray(COMMANDS[name])
    seed = seed0 + 1000 * list(COMMANDS).index(name) + i  # distinct DR draws per row
    rng = np.random.default_rng(seed)
    params = _gait(rng, gait)
    env = Go2Env(randomization={"enabled": randomized, "friction_model": friction_model},
                 fall_criterion="base_contact", episode_length_s=seconds)
    demo = Demonstrator(env.config)
    obs, info = env.reset(seed=seed, options={"command": cmd})
    demo.reset(seed, **params)
    strict_step = base_step = None
    v_err, w_err = [], []
    t_act = t_env = 0.0
    n = 0
    while True:
        t0 = time.perf_counter()
        a = demo.act(obs, info)
        t1 = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(a)
        t_env += time.perf_counter() - t1
        t_act += t1 - t0
        n += 1
        if strict_step is None and info["fall_strict"]:
            strict_step = n
        if strict_step is None:
            v = info["base_lin_vel"]
            if np.linalg.norm(cmd[:2]) > 0:
                v_err.append(float(np.linalg.norm(v[:2] - cmd[:2]) / np.linalg.norm(cmd[:2])))
            if cmd[2] != 0:
                w_err.append(abs(float(info["base_ang_vel"][2]) - cmd[2]) / abs(cmd[2]))
        if terminated:
            base_step = n
        if terminated or truncated:
            break
    dom = env.params
    return {
        "name": name, "randomized": randomized, "seed": seed, "strict": strict_step, "base": base_step,
        "e_v": float(np.mean(v_err)) if v_err else float("nan"), "e_yaw": float(np.mean(w_err)) if w_err else
        float("nan"), "t_act": t_act, "t_env": t_env, "steps": n, "params": params,
        "contact_friction": dom.contact_friction, "added_mass": dom.added_mass, "com": dom.com_offset.copy(),
        "strength": dom.motor_strength.copy(), "latency": dom.latency_s,
    }


def _stability_job(args: tuple[int, float, float, bool, str]) -> dict[str, Any]:
    i, seconds, h_lo, randomized, friction_model = args
    rng = np.random.default_rng(10_000 + i)
    cmd = rng.uniform([-1.0, -0.5, -1.0], [1.0, 0.5, 1.0])
    params = _gait(rng, "sampled", h_lo)
    env = Go2Env(randomization={"enabled": randomized, "friction_model": friction_model})
    demo = Demonstrator(env.config)
    r = run_episode(env, demo, cmd, seconds=seconds, seed=i, **params)
    return {"fell": r["fell"], "cmd": cmd, "height": params["base_height"], "steps": r["steps"],
            "friction": env.params.contact_friction}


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


def _impact_job(args: tuple[float, int, bool, int]) -> dict[str, Any]:
    angle, i, randomized, seed0 = args
    seed = seed0 + i
    rng = np.random.default_rng(seed)
    strike = float(rng.uniform(4.0, 6.0))
    side = "left" if rng.uniform() < 0.5 else "right"
    env = Go2Env(randomization={"enabled": randomized}, episode_length_s=10.0,
                 impact={"angle_deg": angle, "side": side, "time_s": strike})
    demo = Demonstrator(env.config)
    obs, info = env.reset(seed=seed, options={"command": (0.5, 0.0, 0.0)})
    demo.reset(seed)
    fell, slow_since, stalled, peak_vy = False, None, False, 0.0
    while True:
        obs, _, terminated, truncated, info = env.step(demo.act(obs, info))
        t = info["time"]
        if t > strike:
            peak_vy = max(peak_vy, abs(float(info["base_lin_vel"][1])))
            if float(np.linalg.norm(info["base_lin_vel"][:2])) < 0.2:
                slow_since = t if slow_since is None else slow_since
                stalled = stalled or t - slow_since > 2.0
            else:
                slow_since = None
        if terminated:
            fell = True
        if terminated or truncated:
            break
    return {"angle": angle, "fell": fell, "stalled": stalled, "struck": info["impact_struck"],
            "speed": info["impact_strike_speed"], "expected": env.config.impact.strike_speed, "side": side,
            "peak_vy": peak_vy}


def _dynamics(args: argparse.Namespace) -> tuple[bool, ...]:
    """The ``randomized`` flags of the commands / impact rows ``--dynamics`` asks for."""
    return {"both": (False, True), "nominal": (False,), "dr": (True,)}[args.dynamics]


def _commands_table(pool: Any, args: argparse.Namespace) -> None:
    jobs = [(name, i, dr, args.seconds, args.gait, args.seed, args.friction_model) for dr in _dynamics(args)
            for name in COMMANDS for i in range(args.episodes)]
    t0 = time.time()
    res = pool.map(_command_job, jobs, chunksize=4)
    wall = time.time() - t0
    print(f"## Paper commands x nominal / full DR ({args.episodes} episodes x {args.seconds:g} s each, gait "
          f"{args.gait}, friction_model {args.friction_model}; {wall:.0f} s on {args.workers} workers)")
    print("| command | dynamics | episodes | no fall (strict) | no fall (base contact) | E_v | E_yaw |")
    print("|---|---|---|---|---|---|---|")
    for dr in _dynamics(args):
        for name in COMMANDS:
            rows = [r for r in res if r["name"] == name and r["randomized"] == dr]
            ok_s = sum(r["strict"] is None for r in rows)
            ok_b = sum(r["base"] is None for r in rows)
            e_v = np.nanmean([r["e_v"] for r in rows]) if any(np.isfinite(r["e_v"]) for r in rows) else np.nan
            e_w = np.nanmean([r["e_yaw"] for r in rows]) if any(np.isfinite(r["e_yaw"]) for r in rows) else np.nan
            print(f"| {name} | {'DR' if dr else 'nominal'} | {len(rows)} | {ok_s} ({ok_s / len(rows):.1%}) | "
                  f"{ok_b} ({ok_b / len(rows):.1%}) | {e_v:.3f} | {e_w:.3f} |")
    steps = sum(r["steps"] for r in res)
    t_act, t_env = sum(r["t_act"] for r in res), sum(r["t_env"] for r in res)
    print(f"\ncost per step (machine shared): demonstrator act {1e6 * t_act / steps:.0f} us, env step "
          f"{1e6 * t_env / steps:.0f} us (act/env = {t_act / t_env:.2f}); {steps / (t_act + t_env):.0f} "
          f"steps/s per worker process")
    falls = [r for r in res if r["strict"] is not None]
    if falls:
        print("\nstrict falls (command, dynamics, seed, step, base-contact step, contact friction, added mass, "
              "CoM offset, min motor strength, latency, base height):")
        for r in falls:
            print(f"  {r['name']:<26} {'DR' if r['randomized'] else 'nom':<3} seed {r['seed']:<6} step "
                  f"{r['strict']:<4} base {r['base']!s:<5} mu {r['contact_friction']:.2f} +m {r['added_mass']:.2f} "
                  f"com {np.round(r['com'], 3)} str {r['strength'].min():.2f} lat {1e3 * r['latency']:.0f} ms "
                  f"h {r['params'].get('base_height', 0.27):.3f}")


def _impact_table(pool: Any, args: argparse.Namespace) -> None:
    jobs = [(a, i, dr, args.seed) for dr in _dynamics(args) for a in (60.0, 90.0) for i in range(args.episodes)]
    res = pool.map(_impact_job, jobs, chunksize=2)
    print(f"\n## Pendulum impact (3.8 kg, 1.2 m; {args.episodes} trials per level; walking at 0.5 m/s; strike at "
          "[4, 6] s, random side; fail: strict fall or < 0.2 m/s for > 2 s)")
    print("| release angle | dynamics | trials | struck | strike speed m/s (formula) | peak |v_y| m/s | falls | "
          "stalls | success |")
    print("|---|---|---|---|---|---|---|---|---|")
    for dr in _dynamics(args):
        for a in (60.0, 90.0):
            rows = [r for k, r in enumerate(res) if jobs[k][0] == a and jobs[k][2] == dr]
            ok = sum(not (r["fell"] or r["stalled"]) for r in rows)
            speeds = [r["speed"] for r in rows if r["struck"]]
            print(f"| {a:g} deg | {'DR' if dr else 'nominal'} | {len(rows)} | {len(speeds)} | "
                  f"{np.mean(speeds):.3f} ({rows[0]['expected']:.3f}) | {np.mean([r['peak_vy'] for r in rows]):.2f} | "
                  f"{sum(r['fell'] for r in rows)} | {sum(r['stalled'] and not r['fell'] for r in rows)} | "
                  f"{ok / len(rows):.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100, help="episodes per row (commands, stability, impact)")
    ap.add_argument("--seconds", type=float, default=20.0, help="episode length (s) of commands / stability")
    ap.add_argument("--grid-seconds", type=float, default=20.0, help="tracking episode length (s)")
    ap.add_argument("--min-height", type=float, default=0.18, help="lowest base height of the stability draw")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="first env seed of the commands / impact rows")
    ap.add_argument("--friction-model", choices=("isaac_average", "effective"), default="isaac_average",
                    help="randomization.friction_model of the randomized rows")
    ap.add_argument("--gait", choices=("sampled", "default"), default="sampled",
                    help="gait parameters of the commands table")
    ap.add_argument("--dynamics", choices=("both", "nominal", "dr"), default="both",
                    help="rows of the commands and impact tables: nominal, DR or both (the DR rows alone take "
                         "half the time)")
    ap.add_argument("--tables", default=None,
                    help="comma-separated subset of commands,stability,grid,impact (default: stability,grid; "
                         "with --randomized: commands,stability,grid)")
    ap.add_argument("--randomized", action="store_true",
                    help="add the commands table and the randomized stability row (the paper's DR)")
    args = ap.parse_args()
    default = "commands,stability,grid" if args.randomized else "stability,grid"
    tables = [t.strip() for t in (args.tables or default).split(",") if t.strip()]
    bad = [t for t in tables if t not in ("commands", "stability", "grid", "impact")]
    if bad:
        ap.error(f"--tables: unknown table '{bad[0]}'; choices: commands, stability, grid, impact")

    with Pool(args.workers) as pool:
        if "commands" in tables:
            _commands_table(pool, args)
        if "stability" in tables:
            _stability(pool, args)
        if "grid" in tables:
            _grid(pool, args)
        if "impact" in tables:
            _impact_table(pool, args)


def _stability(pool: Any, args: argparse.Namespace) -> None:
    t0 = time.time()
    fm = args.friction_model
    stab = pool.map(_stability_job, [(i, args.seconds, args.min_height, False, fm) for i in range(args.episodes)])
    stab_dr = (
        pool.map(_stability_job, [(i, args.seconds, args.min_height, True, fm) for i in range(args.episodes)])
        if args.randomized
        else []
    )
    ok = sum(not r["fell"] for r in stab)
    print(f"\n## Stability ({args.episodes} episodes x {args.seconds:g} s, random commands in range, "
          f"heights [{args.min_height:g}, 0.30] m; {time.time() - t0:.0f} s)")
    print("| dynamics | episodes | without fall (strict) | fraction |")
    print("|---|---|---|---|")
    print(f"| nominal | {args.episodes} | {ok} | {ok / max(args.episodes, 1):.3f} |")
    if stab_dr:
        ok_dr = sum(not r["fell"] for r in stab_dr)
        print(f"| domain randomization ({fm}) | {args.episodes} | {ok_dr} | {ok_dr / args.episodes:.3f} |")
    for tag, rows in (("nominal", stab), ("DR", stab_dr)):
        for r in rows:
            if r["fell"]:
                print(f"  fell ({tag}): cmd {np.round(r['cmd'], 2)} height {r['height']:.3f} contact friction "
                      f"{r['friction']:.2f} at step {r['steps']}")


def _grid(pool: Any, args: argparse.Namespace) -> None:
    t1 = time.time()
    grid_jobs = [(c, args.grid_seconds) for c in itertools.product(VX, VY, YAW, HEIGHTS)]
    grid = pool.map(_grid_job, grid_jobs)
    print(f"\n## Tracking ({len(grid)} grid episodes x {args.grid_seconds:g} s; {time.time() - t1:.0f} s)")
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
