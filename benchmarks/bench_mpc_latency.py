"""Plan latency of the MPC runtime under the paper's deployment configs (A-E), in closed loop.

    python benchmarks/bench_mpc_latency.py                          # toy point mass, N = 16, CPU
    python benchmarks/bench_mpc_latency.py --configs A D E C --threads 1 --ticks 400
    python benchmarks/bench_mpc_latency.py --checkpoint runs/go2 --task tasks/walk.yaml --device cuda
    python benchmarks/bench_mpc_latency.py --checkpoint dmpc/assets/go2_walk --task tasks/walk.yaml --configs E \
        --threads 1 --ticks 800 --switch-every 100000 --profile 25      # torch.profiler top-ops table

Configs (replan margin D, cached steps m, refresh on command change):
    A  D=0, m=0                (every plan cold, plan-and-wait)
    B  D=0, m=7, no refresh
    C  D=0, m=0, DDIM with 3 inference steps
    D  D=3, m=7, no refresh
    E  D=3, m=7, refresh       (the default)

Toy (no ``--checkpoint``): a small MLP denoiser fit for ``--train-steps`` steps to the scripted
point-mass data, a reward pulling ``pos`` to a goal; E point masses (``--envs``) are simulated with
the toy dynamics and the goal (the "command", passed to ``act(command=...)``) jumps every
``--switch-every`` ticks, so config E refreshes and D does not.

Checkpoint (``--checkpoint`` + ``--task``): the checkpoint's model, layout, horizon and dt, the
task's rewards, constraints and planner settings (N, guidance, projection; D, m, refresh and the
sampler are the config's). No simulator is needed: the observation at each tick is the active
plan's own prediction for that tick (an open-loop "dream" of the model), starting from the
normalizer's mean state. When the layout has a ``command`` field its columns are overwritten with
the ``--commands`` sequence, one entry per ``--switch-every`` ticks.

Latency is the wall time of one ``sampler.plan`` call as the controller records it (CUDA is
synchronized); the first ``--skip-plans`` plans (warm-up) are left out. With a compiled path the
plans are recorded as whole graphs (:mod:`dmpc.recorded_plan`, as ``build_planner`` does) before the
clock starts; ``--no-record-plans`` plans operator by operator, for the before / after ratio. ``warm p50 / p99`` are the
steady state (the warm-started plans only, as the paper reports it, leaving out the cold plans of
resets and command changes); ``p50 / p99`` are over all plans. ``--mode lockstep`` (the
default) computes each plan synchronously; ``--mode realtime`` runs the loop at ``--rate`` Hz with
the planner on its own thread and also reports deadline misses. ``max Hz`` is the control rate at
which the p99 plan still fits in the D-tick margin (1000 D / p99); it is '-' for D = 0, where the
loop waits for every plan.

Ratios, from the same run: ``fwd ms`` is the model's forward at B = E N through the planner's own
path (``--compile``), the median of 100 calls timed before and after the config's run (their mean);
``fwd/floor`` divides it by its FLOP floor (the forward's FLOPs, counted by torch's FlopCounterMode,
over the GEMM rate of one 256^3 float32 matmul measured at start); ``plan/model`` is the median over
the warm plans (all plans when none is warm) of latency / (model calls x forward), where a plan's
model calls are its denoising steps at B = E N plus, for a warm plan, the prior tail's call at B = E.

``--profile ROWS`` runs torch.profiler over the ticks after the warm-up plans and prints the top
ROWS operators by self CPU time, plus the share of the plans spent in the model, the reward
(guidance and ranking), the projection and the prior tail (``record_function`` labels put on those
callables by this script; the sampler itself is not changed). Use ``--switch-every`` larger than
``--ticks`` so that only the first plan is cold. A profiled run plans op by op (as
``--no-record-plans``): a recorded plan is one graph, whose operators the labels cannot split.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from timing import GEMM_N, forward_flops, gemm_gflops, sync

from dmpc.diffusion import DDIMScheduler, DDPMScheduler, DenoiserWrapper, Scheduler
from dmpc.diffusion.compiled import CHECKED_CALLS, COMPILE_MODES, CompiledDenoiser, compiled_denoiser
from dmpc.errors import DmpcError
from dmpc.layout import Layout, Trajectory
from dmpc.mpc import MPCController
from dmpc.recorded_plan import PlanRecorder


@dataclass(frozen=True)
class Config:
    name: str
    replan_margin: int
    cache_skip: int
    cache_refresh: bool
    ddim_steps: int | None = None  # None: the training scheduler (DDPM, all K steps)

    def describe(self) -> str:
        sampler = f"DDIM {self.ddim_steps}" if self.ddim_steps else "DDPM"
        refresh = "refresh" if self.cache_refresh else "no-refresh"
        return f"D={self.replan_margin} m={self.cache_skip} {refresh} {sampler}"


CONFIGS: dict[str, Config] = {
    "A": Config("A", 0, 0, False),
    "B": Config("B", 0, 7, False),
    "C": Config("C", 0, 0, False, ddim_steps=3),
    "D": Config("D", 3, 7, False),
    "E": Config("E", 3, 7, True),
}


@dataclass
class Setup:
    """Everything a config run needs, independent of the config."""

    wrapper: DenoiserWrapper
    train_scheduler: Scheduler
    layout: Layout
    horizon: int
    dt: float
    make_sampler: Callable[[Scheduler], Any]
    initial_state: Callable[[int], torch.Tensor]  # E -> (E, S)
    next_state: Callable[[MPCController, torch.Tensor, torch.Tensor, int], torch.Tensor]  # ctrl, s, a, t -> s'
    command: Callable[[int, torch.Tensor], tuple[torch.Tensor, torch.Tensor | None]]  # t, s -> (s, command)
    command_field: str | None


def inference_scheduler(train: Scheduler, ddim_steps: int | None) -> Scheduler:
    if ddim_steps is None:
        return train
    cfg = train.to_config()
    K = int(cfg.get("num_steps", cfg.get("num_train_steps")))
    return DDIMScheduler(K, ddim_steps, beta_schedule=cfg["beta_schedule"], beta_start=cfg["beta_start"],
                         beta_end=cfg["beta_end"], clip_sample=cfg["clip_sample"])


# -- the toy ----------------------------------------------------------------------------------------
class GoalReward:
    """R = -(1/L) sum_t ||pos_t - goal||^2 with a goal that can be moved between plans; (B,)."""

    def __init__(self, layout: Layout, envs: int) -> None:
        self.cols = layout.index("pos")
        self.goal = torch.zeros(envs, 2)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        rows_per_env = traj.batch // self.goal.shape[0]  # N candidates in a plan, 1 in the prior tail
        goal = self.goal.to(traj.data).repeat_interleave(rows_per_env, dim=0)[:, None]  # rows are env-major
        return -(traj.data[..., self.cols] - goal).square().sum(-1).mean(-1)


def toy_setup(args: argparse.Namespace, device: torch.device) -> Setup:
    from dmpc.diffusion import MLPDenoiser, Normalizer, fit
    from dmpc.rewards.composite import CompositeReward
    from dmpc.robots.point_mass.dynamics import DT, PointMass, generate_dataset, point_mass_layout
    from dmpc.sampler import DiffusionSampler

    H, E, N = args.horizon, args.envs, args.candidates
    layout = point_mass_layout()
    torch.manual_seed(args.seed)
    data = generate_dataset(num_episodes=256, length=48, window=H + 1, stride=2, seed=args.seed)
    wrapper = DenoiserWrapper(MLPDenoiser(H + 1, layout.dim, hidden=args.hidden, depth=2, emb_dim=32),
                              Normalizer.fit(data)).to(device)
    train = DDPMScheduler(args.steps)
    if args.train_steps > 0:
        t0 = time.perf_counter()
        losses = fit(wrapper, train, data, steps=args.train_steps, batch_size=256, lr=3e-3,
                     cond_idx=layout.indices("state"), generator=torch.Generator(device=device).manual_seed(0))
        print(f"toy model: {args.train_steps} training steps in {time.perf_counter() - t0:.1f} s, "
              f"final loss {losses[-1]:.3f}")
    wrapper.eval()
    goal_reward = GoalReward(layout, E)
    goals = torch.tensor([[1.5, -1.0], [-1.0, 1.0], [0.0, -1.5], [1.0, 1.0]], device=device)
    system = PointMass()

    def make_sampler(scheduler: Scheduler) -> DiffusionSampler:
        return DiffusionSampler(wrapper, scheduler, CompositeReward([("goal", 1.0, goal_reward)]), None, layout, DT,
                                n_candidates=N, guidance=True, guidance_scale=args.guidance_scale)

    def initial_state(envs: int) -> torch.Tensor:
        s = torch.zeros(envs, 4, device=device)
        s[:, :2] = torch.linspace(-0.8, 0.8, envs, device=device)[:, None]
        return s

    def command(t: int, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        goal = goals[(t // args.switch_every) % len(goals)].expand(s.shape[0], 2)
        goal_reward.goal = goal.clone()
        return s, goal

    def next_state(ctrl: MPCController, s: torch.Tensor, a: torch.Tensor, t: int) -> torch.Tensor:
        return system.step(s, a.to(s))

    return Setup(wrapper, train, layout, H, DT, make_sampler, initial_state, next_state, command, None)


# -- a checkpoint + task -----------------------------------------------------------------------------
def checkpoint_setup(args: argparse.Namespace, device: torch.device) -> Setup:
    from dmpc.io.checkpoint import check_layout, load_checkpoint
    from dmpc.sampler import DiffusionSampler
    from dmpc.task import load_task, resolve_layout

    if not args.task:
        raise DmpcError("--checkpoint needs --task (the rewards, constraints and planner settings to plan with)")
    ckpt = load_checkpoint(args.checkpoint, device)
    task = load_task(args.task, args.override)
    planner = task.spec.planner
    layout, H, dt = ckpt.layout, ckpt.horizon, ckpt.dt
    check_layout(layout, resolve_layout(task.spec)[0])
    objective = task.build_objective(layout, H + 1, dt, device=str(device))
    state_idx = layout.indices("state")
    has_command = "command" in layout.names
    cmd_cols = [state_idx.index(c) for c in layout.index("command")] if has_command else []
    commands = [[float(v) for v in c.split(",")] for c in args.commands.split(";") if c.strip()]
    if has_command and any(len(c) != len(cmd_cols) for c in commands):
        raise DmpcError(f"--commands: each entry needs {len(cmd_cols)} comma-separated numbers (the layout's "
                        f"command field), got {args.commands!r}")
    mean_state = ckpt.wrapper.normalizer.offset[state_idx].to(device)

    def make_sampler(scheduler: Scheduler) -> DiffusionSampler:
        return DiffusionSampler(ckpt.wrapper, scheduler, objective.reward, objective.constraints, layout, dt,
                                n_candidates=args.candidates or planner.n_candidates, guidance=planner.guidance,
                                guidance_scale=planner.guidance_scale, projection=planner.projection)

    def initial_state(envs: int) -> torch.Tensor:
        return mean_state.expand(envs, -1).clone()

    def command(t: int, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        if has_command and commands:
            s = s.clone()
            s[:, cmd_cols] = torch.tensor(commands[(t // args.switch_every) % len(commands)], device=s.device,
                                          dtype=s.dtype)
        return s, None

    def next_state(ctrl: MPCController, s: torch.Tensor, a: torch.Tensor, t: int) -> torch.Tensor:
        plan = ctrl.active_plan
        assert plan is not None
        return plan.trajectory[:, plan.row(t + 1), state_idx].clone()  # the plan's own prediction

    print(f"checkpoint {args.checkpoint}: layout D={layout.dim}, H={H}, dt={dt}, "
          f"{sum(p.numel() for p in ckpt.wrapper.model.parameters()):,} parameters; task {args.task}")
    return Setup(ckpt.wrapper, ckpt.scheduler(), layout, H, dt, make_sampler, initial_state, next_state, command,
                 "command" if has_command else None)


# -- running ------------------------------------------------------------------------------------------
def forward_ms(model: torch.nn.Module, batch: int, length: int, dim: int, device: torch.device,
               repeats: int = 100) -> float:
    """Median wall ms of one forward of ``model`` (the planner's own path, compiled or not) at ``batch``."""
    x = torch.randn(batch, length, dim, device=device)
    k = torch.full((batch,), 5, dtype=torch.long, device=device)
    times = []
    with torch.no_grad():
        for i in range(repeats + CHECKED_CALLS + 3):
            sync(device)
            t = time.perf_counter()
            model(x, k)
            sync(device)
            if i >= CHECKED_CALLS + 3:
                times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def run_config(setup: Setup, cfg: Config, args: argparse.Namespace, gemm: float) -> dict[str, Any]:
    scheduler = inference_scheduler(setup.train_scheduler, cfg.ddim_steps)
    if cfg.cache_skip >= scheduler.num_inference_steps:
        raise DmpcError(f"config {cfg.name}: m={cfg.cache_skip} needs more than {scheduler.num_inference_steps} steps")
    sampler = setup.make_sampler(scheduler)
    model, E = setup.wrapper.model, args.envs
    compiled = isinstance(model, CompiledDenoiser)  # as build_planner: compiled, so gradients and plans recorded
    sampler.reward_gradient.trace = compiled
    sampler.recorder = PlanRecorder() if compiled and args.record_plans else None
    sampler.prepare_guidance(E)
    sampler.prepare_plans(E, cfg.cache_skip)  # recorded and checked before the clock starts
    B, L, D = E * sampler.n_candidates, setup.horizon + 1, setup.layout.dim
    device = setup.wrapper.device
    floor_ms = forward_flops(model, B, L, D, device) / gemm / 1e6
    fwd_before = (forward_ms(model, B, L, D, device), forward_ms(model, E, L, D, device))
    if args.profile:
        label_callables(sampler)
    ctrl = MPCController(sampler, setup.layout, setup.horizon, cfg.replan_margin, cfg.cache_skip, cfg.cache_refresh,
                         0, args.mode, args.seed, command_field=setup.command_field if cfg.cache_refresh else None)
    s, cmd = setup.command(0, setup.initial_state(args.envs))
    period = 1.0 / args.rate
    prof: Any = None
    start_profile = (args.skip_plans + 1) * max(1, setup.horizon - cfg.replan_margin)
    with ctrl:
        ctrl.reset(s, command=cmd)
        next_tick = time.perf_counter()
        for t in range(args.ticks):
            if args.profile and t == start_profile:
                prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
                prof.__enter__()
            s, cmd = setup.command(t, s)
            a = ctrl.act(s, command=cmd)
            s = setup.next_state(ctrl, s, a, t)
            if args.mode == "realtime":
                next_tick += period
                delay = next_tick - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        st = ctrl.stats()
    if prof is not None:
        prof.__exit__(None, None, None)
        print_profile(prof, cfg, args.profile, len(st["latency_ms"]) - args.skip_plans - 1)
    fwd_after = (forward_ms(model, B, L, D, device), forward_ms(model, E, L, D, device))
    fwd_b, fwd_e = ((a + b) / 2 for a, b in zip(fwd_before, fwd_after, strict=True))
    lat = np.asarray(st["latency_ms"][args.skip_plans:])
    cold = np.asarray(st["latency_cold"][args.skip_plans:], dtype=bool)
    if lat.size == 0:
        raise DmpcError(f"config {cfg.name}: no plans left after skipping {args.skip_plans}; raise --ticks")
    n_steps = scheduler.num_inference_steps
    steps = np.where(cold, n_steps, n_steps - cfg.cache_skip)
    tails = (~cold) & (sampler.warm_tail == "prior")  # a warm plan's prior tail: one more call on E rows
    model_ms = steps * fwd_b + tails * fwd_e  # (plans,) the model calls of each plan x the measured forward
    p99 = float(np.percentile(lat, 99))
    return {
        "config": cfg.name, "what": cfg.describe(), "plans": int(lat.size), "cold": int(cold.sum()),
        "steps": float(steps.mean()), "p50": float(np.percentile(lat, 50)), "p99": p99, "mean": float(lat.mean()),
        "cold_p50": float(np.percentile(lat[cold], 50)) if cold.any() else math.nan,
        "warm_p50": float(np.percentile(lat[~cold], 50)) if (~cold).any() else math.nan,
        "warm_p99": float(np.percentile(lat[~cold], 99)) if (~cold).any() else math.nan,
        "max_hz": 1000.0 * cfg.replan_margin / p99 if cfg.replan_margin > 0 else math.nan,
        "misses": st["deadline_misses"], "stale": st["stale_ticks"], "non_finite": st["non_finite_plans"],
        "fwd": fwd_b, "fwd_e": fwd_e, "floor": floor_ms, "plan_model": float(np.median(lat / model_ms)),
        "warm_plan_model": float(np.median(lat[~cold] / model_ms[~cold])) if (~cold).any() else math.nan,
    }


PROFILE_LABELS = ("plan", "model.forward", "reward", "guidance_gradient", "projection", "prior_tail")


def label_callables(sampler: Any) -> None:
    """Wrap the sampler's model, reward, projection and prior tail in ``record_function`` labels (profiling only).

    The reward itself is left unwrapped, so its guidance gradient is recorded as in a plain run (a
    record_function inside the recording would stop it); ``reward`` labels the scored evaluations
    (ranking) and ``guidance_gradient`` every gradient the guidance takes (recorded or autograd).
    """
    rf = torch.profiler.record_function

    def labelled(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*a: Any, **kw: Any) -> Any:
            with rf(name):
                return fn(*a, **kw)
        return call

    model = sampler.wrapper.model
    model.forward = labelled("model.forward", model.forward)
    sampler._evaluate = labelled("reward", sampler._evaluate)
    sampler.reward_gradient = labelled("guidance_gradient", sampler.reward_gradient)
    sampler.plan = labelled("plan", sampler.plan)
    sampler.prior_tail = labelled("prior_tail", sampler.prior_tail)
    if sampler.constraints is not None:
        sampler.constraints.project = labelled("projection", sampler.constraints.project)


def print_profile(prof: Any, cfg: Config, rows: int, plans: int) -> None:
    events = prof.key_averages()
    labelled = {e.key: e for e in events if e.key in PROFILE_LABELS}
    print(f"\n--- torch.profiler, config {cfg.name}: {plans} plans (about) after the warm-up ---")
    plan = labelled.get("plan")
    if plan is not None and plan.count:
        total = plan.cpu_time_total
        print(f"{'label':<16}{'calls':>7}{'ms per plan':>13}{'share of plan':>15}")
        for name in PROFILE_LABELS:
            e = labelled.get(name)
            if e is not None:
                print(f"{name:<16}{e.count:>7}{e.cpu_time_total / 1e3 / plan.count:>13.3f}"
                      f"{e.cpu_time_total / total:>15.1%}")
        print("(reward: the scored evaluations (ranking); guidance_gradient: every gradient guidance takes)")
    ops = sorted((e for e in events if e.key not in PROFILE_LABELS), key=lambda e: -e.self_cpu_time_total)
    self_total = sum(e.self_cpu_time_total for e in events)
    n = max(1, plan.count if plan is not None else plans)
    print("\n| op | calls per plan | self ms per plan | share of self CPU |\n|---|---|---|---|")
    for e in ops[:rows]:
        print(f"| {e.key} | {e.count / n:.0f} | {e.self_cpu_time_total / 1e3 / n:.3f} | "
              f"{e.self_cpu_time_total / self_total:.1%} |")
    label_self = sum(e.self_cpu_time_total for e in events if e.key in PROFILE_LABELS)
    print(f"| (Python between ops, inside the labels) | - | {label_self / 1e3 / n:.3f} | "
          f"{label_self / self_total:.1%} |")


def fmt(x: float, spec: str = ".1f") -> str:
    return "-" if isinstance(x, float) and math.isnan(x) else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--checkpoint", help="a dmpc checkpoint (folder, stem or file); default: the toy model")
    ap.add_argument("--task", help="task YAML (with --checkpoint)")
    ap.add_argument("--override", nargs="*", default=[], help="Hydra overrides for --task")
    ap.add_argument("--commands", default="0.8,0,0;0.5,0,1.0;-0.8,0,0",
                    help="command sequence for a layout with a command field: 'a,b,c;d,e,f;...'")
    ap.add_argument("--candidates", type=int, default=16, help="N (0 with --checkpoint: the task's)")
    ap.add_argument("--envs", type=int, default=1, help="E, envs planned in one batch")
    ap.add_argument("--ticks", type=int, default=400, help="control ticks per config")
    ap.add_argument("--switch-every", type=int, default=30, help="ticks between command (goal) changes")
    ap.add_argument("--skip-plans", type=int, default=3, help="warm-up plans left out of the statistics")
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--rate", type=float, default=50.0, help="control rate in Hz for --mode realtime")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile", nargs="+", choices=list(COMPILE_MODES), default=["auto"],
                    help="the denoiser's inference path(s) (planner.compile; auto = trace); with several, each "
                         "config runs under each in turn and the table adds their warm p50 ratio")
    ap.add_argument("--record-plans", action=argparse.BooleanOptionalAction, default=True,
                    help="record whole plans as graphs, as build_planner does (--no-record-plans: op by op)")
    ap.add_argument("--profile", type=int, default=0, metavar="ROWS",
                    help="torch.profiler over the ticks after the warm-up: print the top ROWS ops (0: off); "
                         "plans op by op")
    toy = ap.add_argument_group("toy model")
    toy.add_argument("--horizon", type=int, default=11, help="H")
    toy.add_argument("--steps", type=int, default=10, help="K, DDPM steps")
    toy.add_argument("--hidden", type=int, default=96)
    toy.add_argument("--train-steps", type=int, default=800, help="0: an untrained model (latency is the same)")
    toy.add_argument("--guidance-scale", type=float, default=100.0)
    args = ap.parse_args(argv)
    if args.profile:
        args.record_plans = False  # the labels split an op-by-op plan; a recorded plan is one graph

    try:
        from dmpc.device import resolve_device

        if args.threads > 0:
            torch.set_num_threads(args.threads)
        device = resolve_device(args.device)
        if args.envs < 1 or args.ticks < 1 or args.switch_every < 1 or args.rate <= 0:
            raise DmpcError("--envs, --ticks, --switch-every and --rate must be positive")
        setup = checkpoint_setup(args, device) if args.checkpoint else toy_setup(args, device)
        eager = setup.wrapper.model
        gemm = gemm_gflops(device)
        n = args.candidates or "task"
        print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, mode {args.mode}, "
              f"E={args.envs}, N={n}, H={setup.horizon}, {args.ticks} ticks, command change every "
              f"{args.switch_every} ticks, first {args.skip_plans} plans skipped")
        print(f"denoiser paths {', '.join(args.compile)}; GEMM rate {gemm:.1f} GFLOP/s (one {GEMM_N}^3 float32 "
              f"matmul, median of 200, measured at start); whole plans "
              f"{'recorded as graphs where they can be' if args.record_plans else 'op by op'}"
              f"{'' if args.record_plans else ' (--no-record-plans or --profile)'}")
        rows = []
        for c in args.configs:
            for mode in args.compile:  # each config under every path in turn, so the ratios come from one run
                setup.wrapper.model = compiled_denoiser(eager, mode)  # the samplers share the wrapper
                rows.append({**run_config(setup, CONFIGS[c], args, gemm), "path": mode})
    except DmpcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    columns: list[tuple[str, str, Callable[[dict[str, Any]], str]]] = [  # (title, width, cell)
        ("cfg", "<4", lambda r: r["config"]), ("path", "<7", lambda r: r["path"]),
        ("setting", "<30", lambda r: r["what"]), ("plans", ">6", lambda r: str(r["plans"])),
        ("cold", ">6", lambda r: str(r["cold"])), ("steps", ">7", lambda r: f"{r['steps']:.1f}"),
        ("p50 ms", ">9", lambda r: fmt(r["p50"])), ("p99 ms", ">9", lambda r: fmt(r["p99"])),
        ("mean", ">8", lambda r: fmt(r["mean"])), ("cold p50", ">10", lambda r: fmt(r["cold_p50"])),
        ("warm p50", ">10", lambda r: fmt(r["warm_p50"])), ("warm p99", ">10", lambda r: fmt(r["warm_p99"])),
        ("max Hz", ">8", lambda r: fmt(r["max_hz"], ".0f")), ("fwd ms", ">8", lambda r: f"{r['fwd']:.2f}"),
        ("fwd/floor", ">10", lambda r: f"{r['fwd'] / r['floor']:.2f}"),
        ("plan/model", ">11", lambda r: f"{r['warm_plan_model'] if r['cold'] < r['plans'] else r['plan_model']:.2f}"),
    ]
    if args.mode == "realtime":
        columns += [("misses", ">8", lambda r: str(r["misses"])), ("stale", ">7", lambda r: str(r["stale"]))]
    print("".join(f"{title:{width}}" for title, width, _ in columns))
    for r in rows:
        print("".join(f"{cell(r):{width}}" for _, width, cell in columns))
        if r["non_finite"]:
            print(f"    config {r['config']}: {r['non_finite']} non-finite plan(s)")
    if len(args.compile) > 1:
        first, rest = args.compile[0], args.compile[1:]
        for c in args.configs:
            by = {r["path"]: r for r in rows if r["config"] == c}
            key = "warm_p50" if not math.isnan(by[first]["warm_p50"]) else "p50"
            ratios = ", ".join(f"{first} / {m} = {by[first][key] / by[m][key]:.2f}" for m in rest)
            print(f"config {c}: {key.replace('_', ' ')} {ratios}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
