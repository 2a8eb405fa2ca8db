"""A whole plan recorded as one graph (dmpc/recorded_plan.py): the eager plan bit for bit, its fallbacks.

Point-mass layout, an untrained one-layer transformer behind the traced path (``planner.compile=auto``),
the registry's reward terms and box constraint, a 3-step DDPM scheduler: the parts the Go2 planner uses,
small, because recording costs time per operator.
"""

from __future__ import annotations

import pytest
import torch

from dmpc.constraints.base import ConstraintSet
from dmpc.constraints.intersection import Intersection
from dmpc.diffusion import DDIMScheduler, DDPMScheduler, DenoiserWrapper, Normalizer
from dmpc.diffusion.compiled import compiled_denoiser
from dmpc.layout import Trajectory
from dmpc.models import build_model
from dmpc.recorded_plan import CHECKED_CALLS, RECORD_AFTER
from dmpc.registry import BuildContext, get
from dmpc.rewards.composite import CompositeReward
from dmpc.robots.point_mass import DT, point_mass_layout
from dmpc.sampler import DiffusionSampler

LAYOUT = point_mass_layout()
L = 12
CTX = BuildContext(LAYOUT, L, DT)
S0 = torch.tensor([[0.1, -0.2, 0.0, 0.3], [0.5, 0.5, -0.1, 0.0]])


def _reward() -> CompositeReward:
    return CompositeReward.from_specs(CTX, {
        "goal": {"term": "field_target_l2", "weight": 1.0, "params": {"field": "pos", "target": [1.0, 1.0]}},
        "effort": {"term": "field_target_l2", "weight": 0.1, "params": {"field": "force"}},
    })


def _box() -> object:
    return get("constraint", "box").bind(CTX, {"field": "force", "low": -0.5, "high": 0.5}, "constraints.force")


def _sampler(record: bool, *, mode: str = "x0", scheduler: object | None = None, constraints: object | None = "box",
             reward: object | None = None, seed: int = 0) -> DiffusionSampler:
    torch.manual_seed(seed)
    model = build_model("transformer", L, LAYOUT.dim, width=32, depth=1, heads=4).eval()
    wrapper = DenoiserWrapper(compiled_denoiser(model, "auto"), Normalizer(torch.zeros(LAYOUT.dim),
                                                                           torch.full((LAYOUT.dim,), 2.0)))
    return DiffusionSampler(wrapper, scheduler or DDPMScheduler(3), reward or _reward(),
                            _box() if constraints == "box" else constraints, LAYOUT, DT, n_candidates=4,
                            guidance_mode=mode, trace_reward_gradient=True, record_plans=record)  # type: ignore[arg-type]


def _plans(sampler: DiffusionSampler, n: int = RECORD_AFTER + CHECKED_CALLS + 1) -> list[torch.Tensor]:
    """n cold and n warm-started plans (prior tail included) from one seeded generator."""
    gen = torch.Generator().manual_seed(5)
    skip = min(7, sampler.scheduler.num_inference_steps - 2)
    out = []
    cold = sampler.plan(S0, generator=gen)
    for i in range(n):
        warm = sampler.plan(S0 + 0.01 * i, warm_start=cold.trajectory, skip_steps=skip, warm_rows=4, generator=gen)
        cold = sampler.plan(S0 - 0.01 * i, generator=gen)
        out += [warm.candidates, warm.candidate_rewards, cold.candidates, cold.candidate_rewards]
    return out


@pytest.mark.parametrize("mode", ["x0", "paper"])
def test_recorded_plans_are_the_eager_plans_bit_for_bit(mode: str) -> None:
    recorded = _sampler(True, mode=mode)
    ours = _plans(recorded)
    assert recorded.recorder is not None and recorded.recorder.failure is None
    assert recorded.recorder.graphs == 2  # the cold plan and the warm-started one
    for a, b in zip(_plans(_sampler(False, mode=mode)), ours, strict=True):
        assert torch.equal(a, b)


def test_ddim_and_no_constraints_are_recorded_too() -> None:
    for kwargs in ({"scheduler": DDIMScheduler(3, 3, eta=0.5)}, {"constraints": None}):
        recorded = _sampler(True, **kwargs)  # type: ignore[arg-type]
        ours = _plans(recorded)
        assert recorded.recorder is not None and recorded.recorder.graphs == 2
        for a, b in zip(_plans(_sampler(False, **kwargs)), ours, strict=True):  # type: ignore[arg-type]
            assert torch.equal(a, b)


def test_a_signature_is_recorded_when_hot_and_checked_before_it_answers() -> None:
    sampler = _sampler(True)
    rec = sampler.recorder
    assert rec is not None
    gen = torch.Generator().manual_seed(0)
    for i in range(RECORD_AFTER + CHECKED_CALLS + 1):
        result = sampler.plan(S0, generator=gen)
        assert rec.graphs == (0 if i + 1 < RECORD_AFTER else 1)
        checking = RECORD_AFTER <= i + 1 < RECORD_AFTER + CHECKED_CALLS
        assert (result.recording_ms > 0.0) == (i + 1 == RECORD_AFTER or checking)  # recording, checking: not planning
    assert list(rec._checks_left.values()) == [0]


def test_prepare_plans_records_and_checks_ahead() -> None:
    sampler = _sampler(True)
    sampler.prepare_plans(num_envs=2, skip_steps=2)
    rec = sampler.recorder
    assert rec is not None and rec.graphs == 2 and all(left == 0 for left in rec._checks_left.values())
    gen = torch.Generator().manual_seed(0)
    assert sampler.plan(S0, generator=gen).recording_ms == 0.0  # the first plan of the run replays


def test_the_graph_sees_in_place_weight_updates() -> None:
    """Finetuning updates the weights in place between rollouts; the recorded plan must follow."""
    recorded, eager = _sampler(True), _sampler(False)
    _plans(recorded, RECORD_AFTER + CHECKED_CALLS)
    for s in (recorded, eager):
        model = s.wrapper.model.eager  # type: ignore[union-attr]
        with torch.no_grad():
            for p in model.parameters():
                p.mul_(1.1)
    a = recorded.plan(S0, generator=torch.Generator().manual_seed(3)).candidates
    b = eager.plan(S0, generator=torch.Generator().manual_seed(3)).candidates
    assert recorded.recorder is not None and recorded.recorder.failure is None
    assert torch.equal(a, b)


def test_new_weights_record_a_new_graph() -> None:
    sampler = _sampler(True)
    _plans(sampler, RECORD_AFTER)
    before = sampler.recorder.graphs  # type: ignore[union-attr]
    sampler.reward.set_weights({"effort": 0.5})  # type: ignore[attr-defined]  # a weight sweep between plans
    gen = torch.Generator().manual_seed(0)
    for _ in range(RECORD_AFTER):
        result = sampler.plan(S0, generator=gen)
    assert sampler.recorder.graphs == before + 1  # type: ignore[union-attr]
    ref = _sampler(False)
    ref.reward.set_weights({"effort": 0.5})  # type: ignore[attr-defined]
    gen = torch.Generator().manual_seed(0)
    for _ in range(RECORD_AFTER):
        expected = ref.plan(S0, generator=gen)
    assert torch.equal(result.candidates, expected.candidates)


def test_a_reward_that_cannot_be_recorded_plans_eagerly_with_one_notice(capsys: pytest.CaptureFixture[str]) -> None:
    class Branchy:
        """A term that branches on a tensor's value: make_fx cannot record it."""

        def __call__(self, traj: Trajectory) -> torch.Tensor:
            pos = traj.get("pos")
            return -pos.pow(2).sum((1, 2)) if bool(pos.mean() > -100.0) else pos.sum((1, 2))

    recorded = _sampler(True, reward=CompositeReward([("goal", 1.0, Branchy())]))
    ours = _plans(recorded)
    assert recorded.recorder is not None and recorded.recorder.graphs == 0
    err = capsys.readouterr().err  # the reward gradient's notice; the plan is not tried with the same operators
    assert err.count("could not record the reward gradient") == 1 and "plan as one graph" not in err
    for a, b in zip(_plans(_sampler(False, reward=CompositeReward([("goal", 1.0, Branchy())]))), ours, strict=True):
        assert torch.equal(a, b)


def test_a_plan_that_fails_to_record_falls_back_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    class SyncingBox(ConstraintSet):
        """Claims a recordable projection but syncs with the host in it: the recording fails."""

        name = "syncing"

        def __init__(self) -> None:
            self.box = _box()

        @property
        def recordable(self) -> bool:
            return True

        def project(self, tau: torch.Tensor) -> torch.Tensor:
            return self.box.project(tau)  # type: ignore[attr-defined]

        def project_recordable(self, tau: torch.Tensor) -> torch.Tensor:
            return self.box.project(tau)  # type: ignore[attr-defined]  # its NaN check reads a value

        def violation(self, tau: torch.Tensor) -> torch.Tensor:
            return self.box.violation(tau)  # type: ignore[attr-defined]

    recorded = _sampler(True, constraints=SyncingBox())
    ours = _plans(recorded)
    assert recorded.recorder is not None and recorded.recorder.failure is not None
    assert capsys.readouterr().err.count("could not record the plan as one graph") == 1
    for a, b in zip(_plans(_sampler(False, constraints=SyncingBox())), ours, strict=True):
        assert torch.equal(a, b)


def test_plans_of_more_than_max_rows_stay_eager(monkeypatch: pytest.MonkeyPatch) -> None:
    from dmpc import sampler as sampler_module

    monkeypatch.setattr(sampler_module, "MAX_ROWS", 7)  # 2 envs x 4 candidates = 8 rows
    sampler = _sampler(True)
    _plans(sampler, RECORD_AFTER + 1)
    assert sampler.recorder is not None and sampler.recorder.graphs == 0 and sampler.recorder.failure is None
    one_env = sampler.plan(S0[:1], generator=torch.Generator().manual_seed(0))  # 4 rows: recorded when hot
    assert one_env.candidates.shape[0] == 1


def test_a_model_in_training_mode_is_not_recorded() -> None:
    sampler = _sampler(True)
    sampler.wrapper.model.train()
    _plans(sampler, RECORD_AFTER + 1)
    assert sampler.recorder is not None and sampler.recorder.graphs == 0
    sampler.wrapper.model.eval()
    _plans(sampler, RECORD_AFTER)
    assert sampler.recorder.graphs == 2


@pytest.mark.parametrize("kind", ["box and rate_limit", "polytope"])
def test_solver_projections_are_recorded_as_one_opaque_operator(kind: str) -> None:
    """Sets projected by solvers that branch on values (the chain programme, the polytope's active sets)
    record as one ``dmpc::project`` operator that calls the set's own projection: plans bit for bit."""
    rate = get("constraint", "rate_limit").bind(CTX, {"field": "force", "delta": 0.2}, "constraints.rate")
    sets = {"box and rate_limit": Intersection([_box(), rate]),  # type: ignore[list-item]
            "polytope": get("constraint", "polytope").bind(CTX, {"field": "force", "A": [[1.0, 1.0], [1.0, -1.0]],
                                                                "b": [0.4, 0.3]}, "constraints.poly")}
    s = sets[kind]
    assert s.recordable
    recorded, eager = _sampler(True, constraints=s), _sampler(False, constraints=s)
    a, b = _plans(recorded, RECORD_AFTER + CHECKED_CALLS), _plans(eager, RECORD_AFTER + CHECKED_CALLS)
    assert recorded.recorder is not None and recorded.recorder.graphs == 2 and recorded.recorder.failure is None
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    tau = torch.randn(8, L, LAYOUT.dim, generator=torch.Generator().manual_seed(1)) * 3
    assert torch.equal(s.project(tau), s.project_recordable(tau))
    tau[0, 3, 2] = float("nan")  # no check raises inside a graph: NaN comes back for the plan's own check
    assert torch.equal(s.project_recordable(tau).isnan(), tau.isnan())


def test_a_projection_that_cannot_be_recorded_keeps_the_plan_eager() -> None:
    class Unrecordable(ConstraintSet):
        name = "unrecordable"

        def project(self, tau: torch.Tensor) -> torch.Tensor:
            return tau.clamp(-0.5, 0.5)

        def violation(self, tau: torch.Tensor) -> torch.Tensor:
            return (tau.abs() - 0.5).clamp_min(0.0).flatten(1).amax(-1)

        @property
        def recordable(self) -> bool:
            return False

    sampler = _sampler(True, constraints=Unrecordable())
    _plans(sampler, RECORD_AFTER + 1)
    assert sampler.recorder is not None and sampler.recorder.graphs == 0 and sampler.recorder.failure is None


def test_a_nan_in_a_recorded_plan_raises_the_eager_plans_error() -> None:
    errors = []
    for record in (True, False):
        sampler = _sampler(record, constraints=None)
        _plans(sampler, RECORD_AFTER + CHECKED_CALLS)
        model = sampler.wrapper.model.eager  # type: ignore[union-attr]
        with torch.no_grad():
            next(model.parameters()).fill_(float("nan"))
        with pytest.raises(Exception) as info:  # noqa: PT011 - whatever the eager plan raises
            sampler.plan(S0, generator=torch.Generator().manual_seed(0))
        errors.append((type(info.value), str(info.value)))
    assert errors[0] == errors[1]
    assert "NaN/inf" in errors[0][1]


def test_box_and_box_intersections_project_the_same_when_recorded() -> None:
    a = get("constraint", "box").bind(CTX, {"field": "pos", "low": -1.0, "high": 1.0}, "constraints.a")
    b = get("constraint", "box").bind(CTX, {"field": "pos", "elements": ["x"], "low": 0.0, "high": 2.0},
                                      "constraints.b")
    both = Intersection([a, b, _box()])  # type: ignore[list-item]
    assert a.recordable and both.recordable
    for seed in range(5):
        tau = torch.randn(8, L, LAYOUT.dim, generator=torch.Generator().manual_seed(seed)) * 3
        assert torch.equal(a.project(tau), a.project_recordable(tau))
        assert torch.equal(both.project(tau), both.project_recordable(tau))


def test_a_scheduler_step_adds_the_noise_it_is_given() -> None:
    for sch in (DDPMScheduler(10), DDIMScheduler(10, 5, eta=1.0)):
        x0, xk = torch.randn(3, L, 6), torch.randn(3, L, 6)
        for k in sch.timesteps_from(0):
            z = torch.randn(3, L, 6, generator=torch.Generator().manual_seed(k))
            drawn = sch.step(x0, k, xk, torch.Generator().manual_seed(k))
            given = sch.step(x0, k, xk, noise=z)
            assert torch.equal(drawn, given)
            assert sch.adds_noise(k) == (k != 1 if isinstance(sch, DDPMScheduler) else sch.prev_timestep(k) != 0)


def test_the_controller_leaves_recording_out_of_plan_latency(monkeypatch: pytest.MonkeyPatch) -> None:
    """Latency is the plan's wall time less PlanResult.recording_ms: on a clock the test drives, a plan that
    takes 520 ms of which 500 ms were recording reports 20 ms (the machine's own speed plays no part)."""
    import types

    from dmpc.mpc import MPCController, runtime

    clock = [0.0]
    monkeypatch.setattr(runtime, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    sampler = _sampler(False, constraints=None)
    plan = sampler.plan

    def slow_plan(*args: object, **kwargs: object) -> object:
        result = plan(*args, **kwargs)  # type: ignore[arg-type]
        clock[0] += 0.520
        result.recording_ms = 500.0
        return result

    sampler.plan = slow_plan  # type: ignore[method-assign]
    with MPCController(sampler, LAYOUT, L - 1, 3, 2, False, 0, "lockstep", 0) as ctrl:
        ctrl.reset(S0)
        for _ in range(16):
            ctrl.act(S0)
        lat = ctrl.stats()["latency_ms"]
    assert len(lat) >= 2
    assert lat == pytest.approx([20.0] * len(lat), abs=1e-6)


def test_without_torch_custom_ops_solver_projections_are_not_recordable(monkeypatch: pytest.MonkeyPatch) -> None:
    """torch < 2.4 has no torch.library.custom_op: such sets say so and plan op by op; boxes still record."""
    from dmpc.constraints import opaque

    monkeypatch.setattr(opaque, "AVAILABLE", False)
    rate = get("constraint", "rate_limit").bind(CTX, {"field": "force", "delta": 0.2}, "constraints.rate")
    assert not rate.recordable and not Intersection([_box(), rate]).recordable  # type: ignore[list-item]
    assert _box().recordable and Intersection([_box(), _box()]).recordable  # type: ignore[attr-defined,list-item]
