"""The MPC runtime: replan timing, warm starts, refreshes, non-finite fallback, realtime misses, closed loop.

Scheduling tests use a fake sampler whose plans encode (plan id, row) in their action columns, so
every test can say exactly which action was applied at each tick. The closed-loop test trains a
tiny denoiser on the point-mass data and runs the real sampler.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass

import gymnasium
import numpy as np
import pytest
import torch

from dmpc.errors import DmpcError
from dmpc.layout import Field, Layout
from dmpc.mpc import MPCController, PlanBuffer, shift_trajectory
from dmpc.sampler import DiffusionSampler, NonFinitePlanError

# -- a fake sampler --------------------------------------------------------------------------------
# Layout: x (state), command (state), u (2 actions). Row i of plan p, env e:
#   x = s0_x + i, command = s0_command, u = (100 * p + i, e)
FAKE_LAYOUT = Layout((Field("x", 1), Field("command", 1), Field("u", 2, "action")))
MAX_PLANS = 64
EVENT_TIMEOUT = 30.0  # only reached when the code under test is broken (keeps a failure from hanging)


@dataclass
class Call:
    plan_id: int
    s0: torch.Tensor
    warm_start: torch.Tensor | None
    skip_steps: int
    warm_rows: int | None = None


class FakeSampler:
    """Deterministic plans; optional failures (``nan`` / ``raise_nonfinite`` / ``raise_error`` plan ids)
    and gated plan ids that block until the test releases them."""

    def __init__(self, horizon: int, *, nan: set[int] | None = None, raise_nonfinite: set[int] | None = None,
                 raise_error: set[int] | None = None, gated: set[int] | None = None) -> None:
        self.length = horizon + 1  # L = H + 1 rows per plan, as DiffusionSampler.length reports it
        self.nan = nan or set()
        self.raise_nonfinite = raise_nonfinite or set()
        self.raise_error = raise_error or set()
        self.gated = gated or set()
        self.calls: list[Call] = []
        # created up front, so the test thread and the planning thread never race to create them
        self.entered = [threading.Event() for _ in range(MAX_PLANS)]
        self.release = [threading.Event() for _ in range(MAX_PLANS)]
        self.exited = [threading.Event() for _ in range(MAX_PLANS)]
        self.threads: list[str] = []

    def plan(self, s0: torch.Tensor, warm_start: torch.Tensor | None = None, skip_steps: int = 0,
             generator: torch.Generator | None = None, warm_rows: int | None = None) -> PlanBuffer:
        pid = len(self.calls)
        self.calls.append(Call(pid, s0.clone(), None if warm_start is None else warm_start.clone(), skip_steps,
                               warm_rows))
        self.threads.append(threading.current_thread().name)
        self.entered[pid].set()
        if pid in self.gated:
            assert self.release[pid].wait(EVENT_TIMEOUT), "test never released the gated plan"
        try:
            if pid in self.raise_nonfinite:
                raise NonFinitePlanError(f"plan {pid} went NaN")
            if pid in self.raise_error:
                raise DmpcError(f"plan {pid}: boom")
            E, R = s0.shape[0], self.length
            rows = torch.arange(R, dtype=s0.dtype)
            traj = torch.empty(E, R, 4, dtype=s0.dtype)
            traj[:, :, 0] = s0[:, :1] + rows
            traj[:, :, 1] = s0[:, 1:2]
            traj[:, :, 2] = 100 * pid + rows
            traj[:, :, 3] = torch.arange(E, dtype=s0.dtype)[:, None]
            if pid in self.nan:
                traj[0, 5, 0] = float("nan")
            return PlanBuffer(trajectory=traj, origin=0)  # anything with .trajectory will do
        finally:
            self.exited[pid].set()


def state_at(t: int, E: int = 2, command: float = 0.0) -> torch.Tensor:
    """(E, 2) observation of tick t: x = t, command."""
    return torch.tensor([[float(t), command]] * E)


def decode(action: torch.Tensor) -> tuple[int, int]:
    """(plan id, row) of an applied action (env 0)."""
    code = int(action[0, 0])
    assert int(action[1, 1]) == 1  # env rows are kept apart
    return code // 100, code % 100


def run(ctrl: MPCController, ticks: int, E: int = 2, command: float = 0.0) -> list[tuple[int, int]]:
    ctrl.reset(state_at(0, E, command))
    return [decode(ctrl.act(state_at(t, E, command))) for t in range(ticks)]


def expected_schedule(H: int, D: int, ticks: int) -> list[tuple[int, int]]:
    """Plan p >= 1 is made at tick p (H - D) and takes over at its row D, D ticks later."""
    out = []
    for t in range(ticks):
        if t < H:
            out.append((0, t))
        else:
            p = (t - H) // (H - D) + 1
            out.append((p, t - p * (H - D)))
    return out


def make(sampler: FakeSampler, H: int = 11, D: int = 3, m: int = 0, **kw: object) -> MPCController:
    kw.setdefault("cache_refresh", False)
    return MPCController(sampler, FAKE_LAYOUT, H, D, m, refresh_every=kw.pop("refresh_every", 0), **kw)  # type: ignore[arg-type]


# -- timing of replans -------------------------------------------------------------------------------
def test_replan_margin_3_of_11_plays_the_paper_schedule() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3)
    applied = run(ctrl, 30)
    # plan 0 plays rows 0..10: 0..7 before the trigger at index H - D = 8, then 8..10 from the buffer
    assert applied[:11] == [(0, i) for i in range(11)]
    # plan 1 was made from the state of tick 8 and takes over at its offset D = 3 (tick 11)
    assert sampler.calls[1].s0[0, 0] == 8
    assert applied[11:19] == [(1, i) for i in range(3, 11)]
    assert sampler.calls[2].s0[0, 0] == 16
    assert applied[19:27] == [(2, i) for i in range(3, 11)]
    assert applied == expected_schedule(11, 3, 30)
    st = ctrl.stats()
    assert (st["plans"], st["deadline_misses"], st["non_finite_plans"], st["stale_ticks"]) == (4, 0, 0, 0)
    assert st["ticks"] == 30 and len(st["latency_ms"]) == 4


@pytest.mark.parametrize(("H", "D"), [(11, 0), (11, 3), (5, 1), (4, 2), (6, 3), (1, 0)])
def test_schedule_for_any_margin(H: int, D: int) -> None:
    sampler = FakeSampler(H)
    ctrl = make(sampler, H, D)
    applied = run(ctrl, 40)
    assert applied == expected_schedule(H, D, 40)
    # every plan p >= 1 started from the observation of tick p (H - D)
    assert [int(c.s0[0, 0]) for c in sampler.calls] == [p * (H - D) for p in range(len(sampler.calls))]
    assert ctrl.stats()["stale_ticks"] == 0


def test_zero_margin_is_plan_and_wait() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 0)
    ctrl.reset(state_at(0))
    for t in range(11):
        assert decode(ctrl.act(state_at(t))) == (0, t)
    assert len(sampler.calls) == 1
    # tick 11: planned from this very observation and its a_0 is applied at once
    assert decode(ctrl.act(state_at(11))) == (1, 0)
    assert len(sampler.calls) == 2 and sampler.calls[1].s0[0, 0] == 11
    assert ctrl.active_plan is not None and ctrl.active_plan.origin == 11


def test_last_plan_is_the_active_plan() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3)
    ctrl.reset(state_at(0))
    for t in range(11):
        ctrl.act(state_at(t))
    assert ctrl.last_plan is not None and int(ctrl.last_plan[0, 0, 2]) == 0  # plan 1 exists but is not active yet
    ctrl.act(state_at(11))
    assert int(ctrl.last_plan[0, 0, 2]) == 100 and ctrl.last_plan.shape == (2, 12, 4)
    assert ctrl.plan_index == 4


# -- warm starts and refreshes ---------------------------------------------------------------------------
def test_shift_trajectory() -> None:
    traj = torch.arange(2 * 5 * 3, dtype=torch.float32).view(2, 5, 3)
    s = shift_trajectory(traj, 2)
    assert torch.equal(s[:, :3], traj[:, 2:]) and torch.equal(s[:, 3], traj[:, 4]) and torch.equal(s[:, 4], traj[:, 4])
    assert torch.equal(shift_trajectory(traj, 0), traj)
    assert torch.equal(shift_trajectory(traj, 9), traj[:, 4:].expand(-1, 5, -1))
    with pytest.raises(DmpcError):
        shift_trajectory(traj, -1)


def test_warm_start_is_the_previous_plan_shifted_by_the_elapsed_ticks() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3, m=7)
    run(ctrl, 30)
    first = sampler.calls[0]
    assert first.warm_start is None and first.skip_steps == 0  # reset: cold
    prev = ctrl_plan(sampler, 0)
    for call in sampler.calls[1:]:
        assert call.skip_steps == 7
        assert call.warm_start is not None
        shift = 8  # plans are made 8 ticks apart
        expected = torch.cat([prev[:, shift:], prev[:, -1:].expand(-1, shift, -1)], dim=1)
        assert torch.equal(call.warm_start, expected)
        assert call.warm_rows == 12 - shift  # the sampler is told which rows are the old plan's own
        prev = ctrl_plan(sampler, call.plan_id)
    st = ctrl.stats()
    assert st["cold_plans"] == 1 and st["warm_plans"] == st["plans"] - 1


def ctrl_plan(sampler: FakeSampler, pid: int) -> torch.Tensor:
    """Recompute plan ``pid`` of the fake sampler (it is a pure function of s0 and the id)."""
    c = sampler.calls[pid]
    rows = torch.arange(sampler.length, dtype=c.s0.dtype)
    traj = torch.empty(c.s0.shape[0], sampler.length, 4)
    traj[:, :, 0] = c.s0[:, :1] + rows
    traj[:, :, 1] = c.s0[:, 1:2]
    traj[:, :, 2] = 100 * pid + rows
    traj[:, :, 3] = torch.arange(c.s0.shape[0], dtype=c.s0.dtype)[:, None]
    return traj


def test_no_cache_means_every_plan_is_cold() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3, m=0)
    run(ctrl, 30)
    assert all(c.warm_start is None and c.skip_steps == 0 for c in sampler.calls)
    assert ctrl.stats()["warm_plans"] == 0 and ctrl.stats()["refresh_reasons"]["no_cache"] == 3


def _run_with_command_switch(refresh: bool, via_kwarg: bool = False) -> FakeSampler:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3, m=7, cache_refresh=refresh, command_field=None if via_kwarg else "command")
    cmd0 = torch.zeros(2, 1)
    ctrl.reset(state_at(0), command=cmd0 if via_kwarg else None)
    for t in range(30):
        c = 0.0 if t < 5 else 1.0  # the command changes at tick 5, between the plans of ticks 0 and 8
        kw = {"command": torch.full((2, 1), c)} if via_kwarg else {}
        ctrl.act(state_at(t, command=0.0 if via_kwarg else c), **kw)
    return sampler


def test_command_change_forces_a_cold_plan() -> None:
    sampler = _run_with_command_switch(refresh=True)
    kinds = ["warm" if c.warm_start is not None else "cold" for c in sampler.calls]
    assert kinds == ["cold", "cold", "warm", "warm"]  # tick 0, tick 8 (command changed), ticks 16, 24
    assert sampler.calls[1].skip_steps == 0 and sampler.calls[2].skip_steps == 7


def test_command_change_is_ignored_without_refresh() -> None:
    sampler = _run_with_command_switch(refresh=False)
    assert ["warm" if c.warm_start is not None else "cold" for c in sampler.calls] == ["cold", "warm", "warm", "warm"]


def test_command_given_to_act_is_compared_too() -> None:
    sampler = _run_with_command_switch(refresh=True, via_kwarg=True)
    assert ["warm" if c.warm_start is not None else "cold" for c in sampler.calls] == ["cold", "cold", "warm", "warm"]


def test_request_refresh_makes_only_the_next_plan_cold() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3, m=7)
    ctrl.reset(state_at(0, 2))
    for t in range(8 * 4 + 1):  # plans at ticks 0, 8, ..., 32
        if t == 12:
            ctrl.request_refresh()  # e.g. the objective changed between plans
        ctrl.act(state_at(t, 2))
    kinds = ["warm" if c.warm_start is not None else "cold" for c in sampler.calls]
    assert kinds == ["cold", "warm", "cold", "warm", "warm"]
    assert ctrl.stats()["refresh_reasons"]["requested"] == 1


def test_refresh_every_n_plans() -> None:
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3, m=7, refresh_every=3)
    run(ctrl, 8 * 6 + 1)  # plans at ticks 0, 8, ..., 48
    kinds = ["warm" if c.warm_start is not None else "cold" for c in sampler.calls]
    assert kinds == ["cold", "warm", "warm", "cold", "warm", "warm", "cold"]
    assert ctrl.stats()["refresh_reasons"]["periodic"] == 2


# -- non-finite plans -----------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["raise", "nan"])
def test_non_finite_plan_falls_back_to_the_buffer(how: str) -> None:
    sampler = FakeSampler(11, **({"raise_nonfinite": {1}} if how == "raise" else {"nan": {1}}))
    ctrl = make(sampler, 11, 3, m=7)
    applied = run(ctrl, 22)
    # plan 1 (tick 8) is found bad when due (tick 11); the old plan plays on, plan 2 is made cold at tick 11
    assert applied[:11] == [(0, i) for i in range(11)]
    assert applied[11:14] == [(0, 11)] * 3  # buffer exhausted: a_H held until plan 2 is due
    assert applied[14:22] == [(2, i) for i in range(3, 11)]
    assert sampler.calls[2].s0[0, 0] == 11 and sampler.calls[2].warm_start is None
    assert sampler.calls[3].warm_start is not None  # the refresh is a one-off
    st = ctrl.stats()
    assert st["non_finite_plans"] == 1 and st["stale_ticks"] == 3 and st["refresh_reasons"]["failed"] == 1
    assert st["failures"]["non_finite"] == 1


def test_non_finite_plan_with_zero_margin_retries_next_tick() -> None:
    sampler = FakeSampler(11, raise_nonfinite={1, 2})
    ctrl = make(sampler, 11, 0)
    applied = run(ctrl, 16)
    assert applied[11:14] == [(0, 11), (0, 11), (3, 0)]
    assert [int(c.s0[0, 0]) for c in sampler.calls] == [0, 11, 12, 13]
    assert ctrl.stats()["non_finite_plans"] == 2


def test_a_failed_first_plan_holds_the_fallback_until_a_plan_succeeds() -> None:
    """No buffer yet: the zero action is held (stale ticks) while the next plan, cold, is made."""
    ctrl = make(FakeSampler(11, raise_nonfinite={0}), 11, 3)
    ctrl.reset(state_at(0))
    first = [ctrl.act(state_at(t)) for t in range(3)]
    assert all(bool((a == 0).all()) for a in first)  # the fallback (plan 1 started at tick 0, due at 3)
    assert decode(ctrl.act(state_at(3))) == (1, 3)
    st = ctrl.stats()
    assert st["stale_ticks"] == 3 and st["failures"]["non_finite"] == 1 and st["refresh_reasons"]["no_plan"] == 1


def test_a_plan_that_raises_is_a_failed_plan_counted_by_kind() -> None:
    sampler = FakeSampler(11, raise_error={1})
    ctrl = make(sampler, 11, 3)
    applied = run(ctrl, 16)
    assert applied[:11] == [(0, i) for i in range(11)]  # the old plan kept playing
    st = ctrl.stats()
    assert st["failed_plans"] == 1 and st["failures"] == {"error": 1, "error:DmpcError": 1}
    assert st["first_failure"] == "error: plan 1: boom"


def test_other_sampler_errors_propagate_at_once_when_not_absorbed() -> None:
    sampler = FakeSampler(11, raise_error={1})
    ctrl = make(sampler, 11, 3, absorb_errors=False)
    ctrl.reset(state_at(0))
    for t in range(8):
        ctrl.act(state_at(t))
    with pytest.raises(DmpcError, match="boom"):
        ctrl.act(state_at(8))


# -- realtime ---------------------------------------------------------------------------------------------
def test_realtime_on_time_plans_match_lockstep() -> None:
    lock = run(make(FakeSampler(11), 11, 3, m=7), 40)
    sampler = FakeSampler(11)
    ctrl = make(sampler, 11, 3, m=7, mode="realtime")
    ctrl.reset(state_at(0))
    applied = []
    for t in range(40):
        applied.append(decode(ctrl.act(state_at(t))))
        assert ctrl.wait(EVENT_TIMEOUT)  # the planner is faster than the control rate
    ctrl.close()
    assert applied == lock
    assert ctrl.stats()["deadline_misses"] == 0
    assert all(name.startswith("dmpc-planner") for name in sampler.threads[1:])  # off the control thread


def test_realtime_late_plan_counts_a_miss_and_never_blocks_act() -> None:
    sampler = FakeSampler(11, gated={1})
    ctrl = make(sampler, 11, 3, m=7, mode="realtime")
    ctrl.reset(state_at(0))
    applied = [decode(ctrl.act(state_at(t))) for t in range(9)]  # tick 8 starts plan 1 on the worker
    assert sampler.entered[1].wait(EVENT_TIMEOUT)
    for t in range(9, 14):  # plan 1 is due at tick 11 but still computing
        applied.append(decode(ctrl.act(state_at(t))))
    # act() returned five times while the planner was blocked inside plan 1: control never waited for it
    assert not sampler.exited[1].is_set() and ctrl.planning
    assert applied == [(0, i) for i in range(11)] + [(0, 11)] * 3  # buffer, then a_H held
    st = ctrl.stats()
    assert st["deadline_misses"] == 1 and st["stale_ticks"] == 3 and st["plans"] == 2
    sampler.release[1].set()
    assert ctrl.wait(EVENT_TIMEOUT)
    # the late plan (made at tick 8) starts at its time-aligned index 14 - 8 = 6
    for t in range(14, 19):
        applied.append(decode(ctrl.act(state_at(t))))
    assert applied[14:] == [(1, 6), (1, 7), (1, 8), (1, 9), (1, 10)]
    assert ctrl.wait(EVENT_TIMEOUT)  # (before reading calls: plan 2 is appended by the planning thread)
    assert sampler.calls[2].s0[0, 0] == 16  # index 8 at tick 16: the next plan started
    ctrl.act(state_at(19))
    assert ctrl.active_plan is not None and ctrl.active_plan.plan_id == 2  # on time: taken over at tick 19
    assert ctrl.stats()["deadline_misses"] == 1
    ctrl.close()


def test_realtime_zero_margin_holds_while_planning() -> None:
    sampler = FakeSampler(11, gated={1})
    ctrl = make(sampler, 11, 0, mode="realtime")
    applied = run(ctrl, 13)
    assert applied[11:] == [(0, 11), (0, 11)]  # nothing to play but the last action
    assert ctrl.stats()["deadline_misses"] == 1
    sampler.release[1].set()
    assert ctrl.wait(EVENT_TIMEOUT)
    assert decode(ctrl.act(state_at(13))) == (1, 2)  # made at tick 11, aligned to tick 13
    ctrl.close()


def test_realtime_sampler_error_surfaces_before_the_due_tick() -> None:
    sampler = FakeSampler(11, raise_error={1}, gated={1})
    ctrl = make(sampler, 11, 3, mode="realtime", absorb_errors=False)
    run(ctrl, 9)  # plan 1 started at tick 8, due at tick 11
    sampler.release[1].set()
    assert ctrl.wait(EVENT_TIMEOUT)
    with pytest.raises(DmpcError, match="boom"):
        ctrl.act(state_at(9))
    ctrl.close()


def test_realtime_a_plan_that_raises_is_counted_and_control_goes_on() -> None:
    sampler = FakeSampler(11, raise_error={1}, gated={1})
    ctrl = make(sampler, 11, 3, mode="realtime")
    run(ctrl, 9)
    sampler.release[1].set()
    assert ctrl.wait(EVENT_TIMEOUT)
    actions = [decode(ctrl.act(state_at(t))) for t in range(9, 14)]
    assert actions[:2] == [(0, 9), (0, 10)]  # the old plan plays on; no exception reaches the control loop
    st = ctrl.stats()
    assert st["failures"] == {"error": 1, "error:DmpcError": 1}
    ctrl.close()


def test_reset_waits_for_a_plan_in_flight() -> None:
    sampler = FakeSampler(11, gated={1})
    ctrl = make(sampler, 11, 3, mode="realtime")
    run(ctrl, 10)
    assert sampler.entered[1].wait(EVENT_TIMEOUT)
    sampler.release[1].set()
    ctrl.reset(state_at(0))
    assert sampler.exited[1].is_set() and not ctrl.planning and ctrl.stats()["plans"] == 1
    ctrl.close()


# -- validation --------------------------------------------------------------------------------------------
def test_input_errors() -> None:
    sampler = FakeSampler(11)
    for D in (6, 11):
        with pytest.raises(DmpcError, match="half the horizon"):
            make(sampler, 11, D)
    with pytest.raises(DmpcError, match="H\\+1"):
        make(sampler, 10, 3)
    with pytest.raises(DmpcError, match="mode"):
        make(sampler, 11, 3, mode="async")
    with pytest.raises(DmpcError, match="unknown layout field 'cmd'"):
        make(sampler, 11, 3, cache_refresh=True, command_field="cmd")
    ctrl = make(sampler, 11, 3)
    with pytest.raises(DmpcError, match="reset"):
        ctrl.act(state_at(0))
    with pytest.raises(DmpcError, match=r"\(E, 2\)"):
        ctrl.reset(torch.zeros(2, 3))
    ctrl.reset(state_at(0))
    with pytest.raises(DmpcError, match="3 envs"):
        ctrl.act(state_at(0, E=3))


def test_cache_skip_must_leave_a_step() -> None:
    class WithScheduler(FakeSampler):
        class scheduler:  # noqa: N801 - mimics the sampler's attribute
            num_inference_steps = 3

    with pytest.raises(DmpcError, match="cache_skip"):
        make(WithScheduler(11), 11, 3, m=3)


# -- the point-mass env ------------------------------------------------------------------------------------
def test_point_mass_env_matches_the_toy_dynamics() -> None:
    from dmpc.robots.point_mass.dynamics import DT, PointMass
    from dmpc.robots.point_mass.env import GYM_ID, PointMassEnv

    env = gymnasium.make(GYM_ID, goal=[1.0, 0.0], max_steps=5)
    obs, info = env.reset(seed=0, options={"state": [0.5, -0.5, 0.1, 0.0]})
    assert np.allclose(obs, [0.5, -0.5, 0.1, 0.0]) and info["state"].shape == (4,)
    sys = PointMass()
    s = torch.tensor([[0.5, -0.5, 0.1, 0.0]], dtype=torch.float64)
    for i in range(5):
        a = np.array([5.0, -1.0])  # beyond the force limit on x: clipped by the dynamics
        obs, reward, term, trunc, info = env.step(a)
        s = sys.step(s, torch.from_numpy(a)[None])
        assert np.allclose(info["state"], s[0].numpy())
        assert reward == pytest.approx(-info["distance"])
        assert not term and trunc == (i == 4)
    raw = PointMassEnv()
    assert raw.dt == DT and raw.layout.names == ["pos", "vel", "force"]
    with pytest.raises(DmpcError):
        raw.reset(options={"state": [1.0]})


# -- the real sampler on the point mass ----------------------------------------------------------------------
H_TOY = 11
GOAL = (1.5, -1.0)


@dataclass
class ToyModel:
    wrapper: object
    scheduler: object


@pytest.fixture(scope="module")
def toy_model() -> ToyModel:
    """A small MLP denoiser fit to the scripted point-mass data (a few seconds on 1 CPU thread)."""
    from dmpc.diffusion import DDPMScheduler, DenoiserWrapper, MLPDenoiser, Normalizer, fit
    from dmpc.robots.point_mass.dynamics import generate_dataset, point_mass_layout

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matmuls: one thread is fastest and immune to a busy machine
    try:
        with torch.random.fork_rng():
            torch.manual_seed(0)
            layout = point_mass_layout()
            data = generate_dataset(num_episodes=256, length=48, window=H_TOY + 1, stride=2, seed=0)
            wrapper = DenoiserWrapper(MLPDenoiser(H_TOY + 1, layout.dim, hidden=96, depth=2, emb_dim=32),
                                      Normalizer.fit(data))
            scheduler = DDPMScheduler(10)
            fit(wrapper, scheduler, data, steps=800, batch_size=256, lr=3e-3, cond_idx=layout.indices("state"),
                generator=torch.Generator().manual_seed(0))
    finally:
        torch.set_num_threads(threads)
    return ToyModel(wrapper, scheduler)


def toy_sampler(model: ToyModel, *, guidance: bool, scale: float = 100.0, n: int = 1,
                goal: tuple[float, float] = GOAL) -> DiffusionSampler:
    """Reward: pull ``pos`` toward ``goal`` (step-mean squared distance); N = ``n`` candidates."""
    from dmpc.registry import BuildContext
    from dmpc.rewards.composite import CompositeReward
    from dmpc.rewards.field_target import FieldTargetL2
    from dmpc.robots.point_mass.dynamics import DT, point_mass_layout

    layout = point_mass_layout()
    ctx = BuildContext(layout=layout, length=H_TOY + 1, dt=DT)
    reward = CompositeReward([("goal", 1.0, FieldTargetL2(ctx, field="pos", target=list(goal)))])
    return DiffusionSampler(model.wrapper, model.scheduler, reward, None, layout, DT,  # type: ignore[arg-type]
                            n_candidates=n, guidance=guidance, guidance_scale=scale, guidance_mode="paper")


def closed_loop(ctrl: MPCController, E: int = 16, ticks: int = 50) -> float:
    """Run E point-mass envs under ``ctrl``; mean distance to GOAL over the last 20 ticks."""
    from dmpc.robots.point_mass.env import PointMassEnv

    envs = [PointMassEnv(goal=GOAL, max_steps=ticks) for _ in range(E)]
    starts = np.linspace(-0.8, 0.8, E)
    states = [env.reset(options={"state": [x, 0.5 * x, 0.0, 0.0]})[1]["state"]
              for env, x in zip(envs, starts, strict=True)]
    s = torch.tensor(np.stack(states), dtype=torch.float32)
    ctrl.reset(s)
    dist = []
    for t in range(ticks):
        a = ctrl.act(s).numpy()
        infos = [env.step(a[i])[4] for i, env in enumerate(envs)]
        s = torch.tensor(np.stack([info["state"] for info in infos]), dtype=torch.float32)
        if t >= ticks - 20:
            dist.append(np.mean([info["distance"] for info in infos]))
    return float(np.mean(dist))


def test_closed_loop_guidance_pulls_the_point_mass_to_the_goal(toy_model: ToyModel) -> None:
    from dmpc.robots.point_mass.dynamics import point_mass_layout

    def controller(guidance: bool) -> MPCController:
        return MPCController(toy_sampler(toy_model, guidance=guidance), point_mass_layout(), H_TOY, 3, 7,
                             cache_refresh=False, command_field=None, seed=0)

    start = float(np.mean([np.hypot(x - GOAL[0], 0.5 * x - GOAL[1]) for x in np.linspace(-0.8, 0.8, 16)]))
    unguided = closed_loop(controller(False))
    guided_ctrl = controller(True)
    guided = closed_loop(guided_ctrl)
    assert guided < 0.6 * unguided, (guided, unguided)
    assert guided < 0.5 * start, (guided, start)
    st = guided_ctrl.stats()
    assert st["non_finite_plans"] == 0 and st["deadline_misses"] == 0 and st["warm_plans"] == st["plans"] - 1


def test_real_sampler_warm_cold_and_realtime_agree(toy_model: ToyModel) -> None:
    from dmpc.robots.point_mass.dynamics import PointMass, point_mass_layout

    layout, system = point_mass_layout(), PointMass()

    def episode(mode: str) -> tuple[list[torch.Tensor], list[int], MPCController]:
        ctrl = MPCController(toy_sampler(toy_model, guidance=True, n=4), layout, H_TOY, 3, 7, cache_refresh=True,
                             mode=mode, seed=3, command_field=None)  # type: ignore[arg-type]
        s = torch.zeros(2, 4)
        cmd = torch.zeros(2, 1)
        ctrl.reset(s, command=cmd)
        actions, steps = [], [ctrl.last_result.steps]
        for t in range(30):
            if t == 12:
                cmd = torch.ones(2, 1)  # a new command: the plan at tick 16 must be cold
            a = ctrl.act(s, command=cmd)
            actions.append(a)
            s = system.step(s, a)
            if mode == "realtime":
                assert ctrl.wait(EVENT_TIMEOUT)
            if ctrl.active_plan.plan_id != len(steps) - 1:  # a plan took over at this tick
                steps.append(ctrl.last_result.steps)
        ctrl.close()
        return actions, steps, ctrl

    lock_actions, lock_steps, lock = episode("lockstep")
    # plans made at ticks 0 (cold), 8 (warm: K - m = 3 steps), 16 (command changed: cold), 24 (warm)
    assert lock_steps == [10, 3, 10, 3]
    assert lock.stats()["refresh_reasons"] == {"first": 1, "warm": 2, "command": 1}
    again, _, _ = episode("lockstep")
    assert all(torch.equal(a, b) for a, b in zip(lock_actions, again, strict=True))  # seeded: repeatable
    rt_actions, rt_steps, rt = episode("realtime")
    assert rt_steps == lock_steps and rt.stats()["deadline_misses"] == 0
    assert all(torch.equal(a, b) for a, b in zip(lock_actions, rt_actions, strict=True))  # same plans, same clock


def test_from_planner_spec() -> None:
    from dmpc.spec import PlannerSpec

    spec = PlannerSpec(horizon=11, replan_margin=3, cache_skip=7, cache_refresh=True, refresh_every=4)
    ctrl = MPCController.from_spec(FakeSampler(11), FAKE_LAYOUT, spec)
    assert (ctrl.horizon, ctrl.replan_margin, ctrl.cache_skip, ctrl.cache_refresh, ctrl.refresh_every) == (
        11, 3, 7, True, 4)


def test_latency_benchmark_runs(capsys: pytest.CaptureFixture[str], repo: object,
                                monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util
    from pathlib import Path

    path = Path(str(repo)) / "benchmarks" / "bench_mpc_latency.py"
    monkeypatch.syspath_prepend(str(path.parent))  # as when run as a script: its helpers (timing.py) beside it
    spec = importlib.util.spec_from_file_location("bench_mpc_latency", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # dataclasses look their module up while the file executes
    threads = torch.get_num_threads()
    try:
        spec.loader.exec_module(bench)
        rc = bench.main(["--train-steps", "0", "--ticks", "40", "--switch-every", "20", "--skip-plans", "0",
                         "--candidates", "2", "--configs", "A", "C", "E", "--threads", "1",
                         "--no-record-plans"])  # recording is tested in test_recorded_plan.py (seconds here)
    finally:
        torch.set_num_threads(threads)
        sys.modules.pop(spec.name, None)
    assert rc == 0
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()
            if line[:1] in "ACE" and line[1:2] == " "}
    assert set(rows) == {"A", "C", "E"}
    # plans: A every 11 ticks (reset + 3), E every 8 ticks (reset + 4), cold at reset and after the goal
    # jump at tick 20 (so (2 x 10 + 3 x 3) / 5 = 5.8 steps a plan)
    plans_cold_steps = {c: r[-13:-10] for c, r in rows.items()}  # the 13 numeric columns end each row
    assert plans_cold_steps == {"A": ["4", "4", "10.0"], "C": ["4", "4", "3.0"], "E": ["5", "2", "5.8"]}
    for r in rows.values():  # forward ms, forward / FLOP floor, plan / (model calls x forward): measured ratios
        fwd, floor_ratio, plan_ratio = (float(v) for v in r[-3:])
        assert fwd > 0 and floor_ratio > 0 and plan_ratio > 0


def test_throughput_benchmark_counts_the_model_rows(repo: object, monkeypatch: pytest.MonkeyPatch) -> None:
    """bench_throughput's FLOP bound rests on the rows the denoiser ran: one cold plan and one warm one."""
    import importlib.util
    from pathlib import Path

    path = Path(str(repo)) / "benchmarks" / "bench_throughput.py"
    monkeypatch.syspath_prepend(str(path.parent))
    monkeypatch.chdir(str(repo))
    spec = importlib.util.spec_from_file_location("bench_throughput", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    threads = torch.get_num_threads()
    try:
        spec.loader.exec_module(bench)
        args = bench.argparse.Namespace(task="tasks/walk.yaml", override=["planner.n_candidates=4"], seconds=0.2,
                                        warmup=0.0, record_plans=False)  # the row count is the same recorded
        row = bench.run_one(args, 2)
    finally:
        torch.set_num_threads(threads)
    # 10 ticks of config E (D = 3, m = 7 of 10 steps): a cold plan at tick 0 (10 steps at B = E N = 8), a
    # warm one at tick 8 (3 steps at B = 8 and the prior tail at B = E = 2)
    assert (row["ticks"], row["plans"], row["cold"]) == (10, 2, 1)
    assert row["model_rows"] == 10 * 8 + 3 * 8 + 2
    assert row["model_flops"] > 0 and row["gemm"] > 0
    assert row["flop_bound"] == pytest.approx(row["steps"] / (row["model_flops"] / (row["gemm"] * 1e9)))

