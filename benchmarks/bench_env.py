"""Benchmark Go2 env throughput: single env and batched (Go2VecEnv), plus the raw-physics question
"plain loop over MjData vs mujoco.rollout" for the PD-in-Python substep loop.

    python benchmarks/bench_env.py                # default: 2000 steps single, N = 1, 8, 32, 128, 3 repeats
    python benchmarks/bench_env.py --steps 500 --repeats 1

Env steps are 50 Hz control steps (4 physics substeps of 5 ms each, PD recomputed every substep).
Actions are small random offsets so the robot stands and shuffles without falling.
``physics share`` is the time 4 bare ``mj_step`` calls take (measured in the same run, one MjData of the
standing robot) over the time of one env step: 1.0 would be an env with no Python cost at all.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout

from dmpc.robots.go2 import constants as C
from dmpc.robots.go2.env import Go2Config, Go2Env, Go2VecEnv, build_model


def bench_single(steps: int, **cfg: object) -> float:
    env = Go2Env(**cfg)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.normal(0.0, 0.2, (steps, 12)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        *_, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def bench_mj_step(substeps: int) -> float:
    """Bare ``mj_step`` calls per second on one MjData of the standing robot (zero control)."""
    m = build_model(Go2Config())
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    t0 = time.perf_counter()
    for _ in range(substeps):
        mujoco.mj_step(m, d)
    return substeps / (time.perf_counter() - t0)


def bench_vec(num_envs: int, steps: int, **cfg: object) -> float:
    vec = Go2VecEnv(num_envs, seed=0, **cfg)
    vec.reset()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        vec.step(rng.normal(0.0, 0.2, (num_envs, 12)))
    return num_envs * steps / (time.perf_counter() - t0)


def bench_physics(num_envs: int, substeps: int) -> tuple[float, float, float]:
    """Substeps/s of the bare PD + mj_step loop: plain loop, rollout with 1 and 2 threads."""
    m = build_model(Go2Config())
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d0 = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d0, 0)
    mujoco.mj_forward(m, d0)
    st0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d0, st0, spec)
    lim = np.asarray(C.TORQUE_LIMITS)

    datas = [mujoco.MjData(m) for _ in range(num_envs)]
    for d in datas:
        mujoco.mj_setState(m, d, st0, spec)
    t0 = time.perf_counter()
    for _ in range(substeps):
        for d in datas:
            d.ctrl[:] = np.clip(40.0 * (C.NOMINAL_Q - d.qpos[7:]) - d.qvel[6:], -lim, lim)
            mujoco.mj_step(m, d)
    plain = num_envs * substeps / (time.perf_counter() - t0)

    rates = []
    nq, nv = m.nq, m.nv
    for nthread in (1, 2):
        rdatas = [mujoco.MjData(m) for _ in range(nthread)]
        state = np.tile(st0, (num_envs, 1))
        ctrl = np.zeros((num_envs, 1, m.nu))
        with rollout.Rollout(nthread=nthread) as r:
            t0 = time.perf_counter()
            for _ in range(substeps):  # one rollout call per substep: the PD needs the new state
                q, qd = state[:, 1 + 7 : 1 + nq], state[:, 1 + nq + 6 : 1 + nq + nv]
                ctrl[:, 0] = np.clip(40.0 * (C.NOMINAL_Q - q) - qd, -lim, lim)
                out, _ = r.rollout([m] * num_envs, rdatas, state, ctrl, nstep=1)
                state = out[:, 0]
            rates.append(num_envs * substeps / (time.perf_counter() - t0))
    return plain, rates[0], rates[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000, help="control steps per measurement (single env)")
    ap.add_argument("--repeats", type=int, default=3, help="repeat each measurement, report the median")
    args = ap.parse_args()

    def med(fn: Callable[[], Any]) -> Any:
        runs = [fn() for _ in range(max(args.repeats, 1))]
        return np.median(np.asarray(runs, dtype=np.float64), axis=0)

    print(f"(median of {args.repeats} runs; the machine is shared, so single runs vary by up to ~2x)\n")

    mj = med(lambda: bench_mj_step(4 * args.steps))
    print(f"bare mj_step: {mj:,.0f} substeps/s ({1e6 / mj:.1f} us); 4 per env step: <= {mj / 4:,.0f} env steps/s\n")
    print("| case | env steps/s | sim s / wall s | physics share |")
    print("|---|---|---|---|")
    for label, cfg in [
        ("Go2Env flat", {}),
        ("Go2Env flat, latency 20 ms", {"latency_s": 0.02}),
        ("Go2Env rough terrain", {"terrain": "rough"}),
        ("Go2Env flat, randomization on", {"randomization": {"enabled": True}}),
    ]:
        sps = med(lambda cfg=cfg: bench_single(args.steps, **cfg))
        print(f"| {label} | {sps:,.0f} | {sps * 0.02:,.0f} | {4 * sps / mj:.2f} |")
    for n, label, cfg in [(1, "", {}), (8, "", {}), (32, "", {}), (128, "", {}),
                          (32, ", randomization on", {"randomization": {"enabled": True}})]:
        steps = max(args.steps // n, 20)
        sps = med(lambda n=n, steps=steps, cfg=cfg: bench_vec(n, steps, **cfg))
        print(f"| Go2VecEnv N={n}{label} (total over envs) | {sps:,.0f} | {sps * 0.02:,.0f} | {4 * sps / mj:.2f} |")

    print("\nraw physics, PD + mj_step per 5 ms substep, 32 models (substeps/s):")
    print("| plain loop | mujoco.rollout nthread=1 | mujoco.rollout nthread=2 |")
    print("|---|---|---|")
    plain, r1, r2 = med(lambda: bench_physics(32, max(args.steps // 10, 50)))
    print(f"| {plain:,.0f} | {r1:,.0f} | {r2:,.0f} |")


if __name__ == "__main__":
    main()
