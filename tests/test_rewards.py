"""Tests of the built-in reward terms (dmpc.rewards) and of the composite reward."""

from __future__ import annotations

import math
from typing import Any

import pytest
import torch

import dmpc.rewards  # noqa: F401  (registers the built-ins)
from dmpc import registry
from dmpc.errors import DmpcError
from dmpc.layout import Field, Layout, Trajectory
from dmpc.registry import BuildContext
from dmpc.rewards import CompositeReward, NonFiniteRewardError, RewardShapeError
from dmpc.rewards.composite import TermFn

JOINTS = tuple(f"{leg}_{part}" for leg in ("FR", "FL", "RR", "RL") for part in ("hip", "thigh", "calf"))
XYZ = ("x", "y", "z")
DT = 0.02
L = 4

BUILTINS = [
    "joint_posture_l2", "joint_range_l2", "joint_vel_l2", "joint_acc_l2", "mech_power_l1",
    "gravity_align", "gravity_tv_l1", "balance", "velocity_tracking_exp",
    "field_target_l1", "field_target_l2", "field_target_exp",
]
# params needed to build each term for the generic tests (the others have usable defaults)
MIN_PARAMS: dict[str, dict[str, Any]] = {"joint_range_l2": {"low": -0.5, "high": 0.5}}


def robot_layout(action_names: bool = True) -> Layout:
    return Layout((
        Field("base_lin_vel", 3),  # no element names: addressed by position
        Field("base_ang_vel", 3, elements=XYZ),
        Field("gravity", 3, elements=XYZ),
        Field("command", 3, elements=("vx", "vy", "yaw_rate")),
        Field("q", 12, elements=JOINTS),
        Field("qdot", 12, elements=JOINTS),
        Field("prev_action", 12, elements=JOINTS),
        Field("action", 12, kind="action", elements=JOINTS if action_names else None),
    ))


LAYOUT = robot_layout()


def ctx(layout: Layout = LAYOUT, length: int = L) -> BuildContext:
    return BuildContext(layout, length, DT)


def build(name: str, params: dict[str, Any] | None = None, layout: Layout = LAYOUT) -> TermFn:
    return registry.get("reward", name).bind(ctx(layout), params or {}, where=f"rewards.{name}")


def make_traj(batch: int = 2, length: int = L, layout: Layout = LAYOUT, dtype: torch.dtype = torch.float32,
              seed: int = 0, **fields: torch.Tensor) -> Trajectory:
    """Random trajectory; keyword fields (B, L, w) overwrite the named blocks."""
    g = torch.Generator().manual_seed(seed)
    data = torch.randn(batch, length, layout.dim, generator=g, dtype=dtype)
    for name, value in fields.items():
        data[..., layout.slice(name)] = value.to(dtype)
    return Trajectory(data, layout, DT)


def set_cols(traj: Trajectory, field: str, elements: list[str] | None, value: torch.Tensor) -> None:
    traj.data[..., traj.layout.index(field, elements)] = value.to(traj.data.dtype)


# -- registration and generic properties -----------------------------------------------------------
def test_all_builtins_registered_with_doc_line() -> None:
    registry.load_builtins()
    terms = registry.all_terms("reward")
    for name in BUILTINS:
        assert name in terms, name
        assert terms[name].doc.endswith("returns (B,)."), name
        assert terms[name].is_class, name


@pytest.mark.parametrize("name", BUILTINS)
def test_batched_shape_and_gradient_finite(name: str) -> None:
    term = build(name, MIN_PARAMS.get(name))
    traj = make_traj(batch=5, length=6)
    traj.data.requires_grad_(True)
    r = term(traj)
    assert r.shape == (5,)
    assert torch.isfinite(r).all()
    r.sum().backward()
    assert traj.data.grad is not None and torch.isfinite(traj.data.grad).all()
    # rows are independent: one candidate's reward does not depend on another's data
    single = term(Trajectory(traj.data[2:3].detach(), LAYOUT, DT))
    torch.testing.assert_close(single, r[2:3].detach())


@pytest.mark.parametrize("name", BUILTINS)
def test_float64_and_equal_layout_copy(name: str) -> None:
    term = build(name, MIN_PARAMS.get(name))
    t32 = make_traj(batch=3)
    t64 = Trajectory(t32.data.double(), robot_layout(), DT)  # an equal, distinct Layout object
    r32, r64 = term(t32), term(t64)
    assert r64.dtype == torch.float64
    torch.testing.assert_close(r64.float(), r32, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", BUILTINS)
def test_cuda_matches_cpu(name: str) -> None:
    term = build(name, MIN_PARAMS.get(name))
    cpu = make_traj(batch=3)
    gpu = Trajectory(cpu.data.cuda(), LAYOUT, DT)
    r = term(gpu)
    assert r.device.type == "cuda"
    torch.testing.assert_close(r.cpu(), term(cpu), rtol=1e-4, atol=1e-4)


# -- load-time validation --------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "params", "needle"), [
    ("joint_posture_l2", {"field": "qq"}, "field"),
    ("joint_posture_l2", {"elements": ["FR_hipp"]}, "elements"),
    ("joint_posture_l2", {"elements": ["FR_hip"], "target": [0.1, 0.2]}, "target"),
    ("joint_posture_l2", {"target": "abc"}, "target"),
    ("joint_posture_l2", {"tgt": 1.0}, "tgt"),
    ("joint_posture_l2", {"elements": []}, "elements"),
    ("joint_range_l2", {"low": 0.5, "high": 0.1}, "low"),
    ("joint_range_l2", {"low": [0.0, 0.0], "high": 1.0}, "low"),
    ("joint_range_l2", {}, "low"),
    ("joint_vel_l2", {"field": "dq"}, "field"),
    ("joint_acc_l2", {"elements": ["XX_calf"]}, "elements"),
    ("mech_power_l1", {"action_field": "act"}, "action_field"),
    ("mech_power_l1", {"torque_field": "tau"}, "torque_field"),
    ("mech_power_l1", {"kp": [1.0, 2.0]}, "kp"),
    ("mech_power_l1", {"torque_limit": 0.0}, "torque_limit"),
    ("mech_power_l1", {"smooth": -1.0}, "smooth"),
    ("gravity_align", {"direction": [0.0, 1.0]}, "direction"),
    ("gravity_align", {"direction": [0.0, 0.0, 0.0]}, "direction"),
    ("gravity_tv_l1", {"lambda_tv": -1.0}, "lambda_tv"),
    ("balance", {"field": "grav"}, "field"),
    ("velocity_tracking_exp", {"target": [1.0, 0.0]}, "target"),
    ("velocity_tracking_exp", {"sigma": 0.0}, "sigma"),
    ("velocity_tracking_exp", {"command_field": "cmd"}, "command_field"),
    ("velocity_tracking_exp", {"yaw_element": "w"}, "yaw_element"),
    ("field_target_l1", {"field": "base_lin_vel", "elements": ["x"]}, "elements"),
    ("field_target_l2", {"field": "base_lin_vel", "elements": [3]}, "elements"),
    ("field_target_exp", {"sigma": -0.1}, "sigma"),
])
def test_bad_params_refused_at_build(name: str, params: dict[str, Any], needle: str) -> None:
    with pytest.raises(DmpcError) as exc:
        build(name, params)
    msg = str(exc.value)
    assert needle in msg
    assert "\n" not in msg


def test_unknown_param_message_lists_valid() -> None:
    with pytest.raises(DmpcError, match=r"rewards\.joint_posture_l2\.tgt: unknown parameter.*target"):
        build("joint_posture_l2", {"tgt": 1.0})


def test_bad_element_suggests_name() -> None:
    with pytest.raises(DmpcError, match="did you mean 'FR_hip'"):
        build("joint_posture_l2", {"elements": ["FR_hipp"]})


# -- posture ---------------------------------------------------------------------------------------
def test_joint_posture_l2_value() -> None:
    term = build("joint_posture_l2", {"elements": ["FR_hip", "RL_calf"], "target": [0.1, -0.2]})
    traj = make_traj(batch=2, length=2)
    q = torch.tensor([[[0.1, -0.2], [0.3, 0.0]],     # errors (0,0), (0.2, 0.2) -> 0, 0.08
                      [[1.1, -0.2], [0.1, -1.2]]])   # errors (1,0), (0,-1)     -> 1, 1
    set_cols(traj, "q", ["FR_hip", "RL_calf"], q)
    torch.testing.assert_close(term(traj), torch.tensor([-0.04, -1.0]))


def test_joint_posture_l2_scalar_target_and_gradient_direction() -> None:
    term = build("joint_posture_l2", {"target": 0.3})
    traj = make_traj(batch=3)
    data = traj.data.clone().requires_grad_(True)
    r = term(Trajectory(data, LAYOUT, DT))
    (grad,) = torch.autograd.grad(r.sum(), data)
    qs = LAYOUT.slice("q")
    # gradient lives only on the q columns
    mask = torch.ones(LAYOUT.dim, dtype=torch.bool)
    mask[qs] = False
    assert torch.all(grad[..., mask] == 0)
    # a small step up the gradient moves every joint toward the target
    before = (traj.data[..., qs] - 0.3).abs()
    after = (traj.data[..., qs] + 0.05 * grad[..., qs] - 0.3).abs()
    assert torch.all(after < before)
    assert torch.all(term(Trajectory(traj.data + 0.05 * grad, LAYOUT, DT)) > r.detach())


def test_joint_range_l2_value_and_one_sided() -> None:
    els = ["FR_thigh", "FL_thigh"]
    term = build("joint_range_l2", {"elements": els, "low": [-0.5, 0.0], "high": 0.5})
    traj = make_traj(batch=1, length=2)
    # step 0: 0.7 (over by 0.2), 0.1 (inside); step 1: -0.8 (under by 0.3), -0.4 (under by 0.4)
    set_cols(traj, "q", els, torch.tensor([[[0.7, 0.1], [-0.8, -0.4]]]))
    expected = -(0.2**2 + 0.3**2 + 0.4**2) / 2
    torch.testing.assert_close(term(traj), torch.tensor([expected]))
    upper = build("joint_range_l2", {"elements": els, "high": 0.5})
    torch.testing.assert_close(upper(traj), torch.tensor([-(0.2**2) / 2]))
    # inside the range: exactly zero, zero gradient
    inside = make_traj(batch=1, length=2)
    set_cols(inside, "q", els, torch.zeros(1, 2, 2))
    inside.data.requires_grad_(True)
    r = term(inside)
    r.sum().backward()
    assert r.item() == 0.0 and torch.all(inside.data.grad == 0)


def test_joint_range_gradient_pushes_inside() -> None:
    term = build("joint_range_l2", {"low": -0.1, "high": 0.1})
    traj = make_traj(batch=2)
    data = traj.data.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(term(Trajectory(data, LAYOUT, DT)).sum(), data)
    q, gq = traj.data[..., LAYOUT.slice("q")], grad[..., LAYOUT.slice("q")]
    assert torch.all(gq[q > 0.1] < 0) and torch.all(gq[q < -0.1] > 0)


# -- regularization --------------------------------------------------------------------------------
def test_joint_vel_and_acc_values() -> None:
    els = ["FR_calf", "RR_hip"]
    vel = build("joint_vel_l2", {"elements": els})
    acc = build("joint_acc_l2", {"elements": els})
    traj = make_traj(batch=1, length=3)
    set_cols(traj, "qdot", els, torch.tensor([[[1.0, 0.0], [2.0, -1.0], [2.0, 1.0]]]))
    torch.testing.assert_close(vel(traj), torch.tensor([-(1 + 4 + 1 + 4 + 1.0)]))
    # differences (1, -1), (0, 2); divided by dt and squared
    torch.testing.assert_close(acc(traj), torch.tensor([-(1 + 1 + 0 + 4) / DT**2]))
    one_step = make_traj(batch=2, length=1)
    torch.testing.assert_close(acc(one_step), torch.zeros(2))


# -- energy ----------------------------------------------------------------------------------------
def _energy_traj(layout: Layout = LAYOUT) -> Trajectory:
    traj = make_traj(batch=1, length=2, layout=layout)
    traj.data.zero_()
    j = ["FR_hip"]
    set_cols(traj, "q", j, torch.tensor([[[0.1], [0.2]]]))
    set_cols(traj, "qdot", j, torch.tensor([[[2.0], [-1.0]]]))
    traj.data[..., layout.index("action", [0])] = torch.tensor([[[0.3], [0.0]]])
    return traj


def test_mech_power_pd_value() -> None:
    params = {"elements": ["FR_hip"], "kp": 10.0, "kd": 0.5, "nominal": 0.05, "strength": 0.9}
    term = build("mech_power_l1", params)
    traj = _energy_traj()
    tau0 = 10 * 0.9 * (0.05 + 0.3 - 0.1) - 0.5 * 2.0     # 1.25
    tau1 = 10 * 0.9 * (0.05 + 0.0 - 0.2) - 0.5 * -1.0    # -0.85
    expected = -(abs(tau0 * 2.0) + abs(tau1 * -1.0)) * DT
    torch.testing.assert_close(term(traj), torch.tensor([expected]))
    # clipped torques
    clipped = build("mech_power_l1", {**params, "torque_limit": 1.0})
    torch.testing.assert_close(clipped(traj), torch.tensor([-(1.0 * 2.0 + 0.85 * 1.0) * DT]))


def test_mech_power_positional_action_field() -> None:
    layout = robot_layout(action_names=False)
    params = {"elements": ["FR_hip"], "kp": 10.0, "kd": 0.5, "nominal": 0.05, "strength": 0.9}
    named = build("mech_power_l1", params)(_energy_traj())
    positional = build("mech_power_l1", params, layout=layout)(_energy_traj(layout))
    torch.testing.assert_close(positional, named)


def test_mech_power_torque_field() -> None:
    layout = Layout((*LAYOUT.fields[:6], Field("tau", 12, elements=tuple(reversed(JOINTS)))))
    term = build("mech_power_l1", {"torque_field": "tau", "elements": ["FR_hip", "RL_calf"]}, layout=layout)
    traj = make_traj(batch=1, length=2, layout=layout)
    traj.data.zero_()
    set_cols(traj, "qdot", ["FR_hip", "RL_calf"], torch.tensor([[[1.0, 2.0], [3.0, 0.0]]]))
    set_cols(traj, "tau", ["FR_hip", "RL_calf"], torch.tensor([[[-2.0, 1.0], [1.0, 5.0]]]))
    torch.testing.assert_close(term(traj), torch.tensor([-(2.0 + 2.0 + 3.0 + 0.0) * DT]))


def test_mech_power_smooth_gives_gradient_at_zero() -> None:
    traj = make_traj(batch=1, length=2)
    traj.data.zero_()  # zero torque and zero velocity: |.| has no useful gradient there
    sharp = build("mech_power_l1", {"kp": 10.0})
    smooth = build("mech_power_l1", {"kp": 10.0, "smooth": 0.1})
    torch.testing.assert_close(sharp(traj), torch.zeros(1))
    torch.testing.assert_close(smooth(traj), torch.tensor([-0.1 * 12 * 2 * DT]))
    data = traj.data.clone()
    set_cols(Trajectory(data, LAYOUT, DT), "qdot", None, torch.full((1, 2, 12), 0.5))
    data.requires_grad_(True)
    (grad,) = torch.autograd.grad(smooth(Trajectory(data, LAYOUT, DT)).sum(), data)
    ga = grad[..., LAYOUT.slice("action")]
    # with qdot > 0 and torque = -kd*qdot < 0, raising the action raises the torque toward 0: less power
    assert torch.all(ga > 0)


# -- balance ---------------------------------------------------------------------------------------
def _gravity_traj(g: list[list[float]]) -> Trajectory:
    gt = torch.tensor([g])
    return make_traj(batch=1, length=gt.shape[1], gravity=gt)


def test_gravity_align_value() -> None:
    term = build("gravity_align")
    traj = _gravity_traj([[0.0, 0.0, -9.81], [9.81, 0.0, 0.0], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(term(traj), torch.tensor([-(0.0 + 1.0 + 2.0) / 3]))
    tilted = build("gravity_align", {"direction": [0.0, 1.0, -1.0]})
    torch.testing.assert_close(tilted(_gravity_traj([[0.0, 2.0, -2.0]])), torch.zeros(1), atol=1e-6, rtol=0)


def test_gravity_align_zero_vector_is_finite() -> None:
    term = build("gravity_align")
    traj = _gravity_traj([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    traj.data.requires_grad_(True)
    r = term(traj)
    r.sum().backward()
    torch.testing.assert_close(r, torch.tensor([-0.5]))
    assert torch.isfinite(traj.data.grad).all()


def test_gravity_align_gradient_levels_the_base() -> None:
    term = build("gravity_align")
    traj = _gravity_traj([[0.3, -0.2, -0.9]])
    data = traj.data.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(term(Trajectory(data, LAYOUT, DT)).sum(), data)
    gg = grad[0, 0, LAYOUT.slice("gravity")]
    assert gg[0] < 0 and gg[1] > 0  # shrink the tilt components


def test_gravity_tv_and_balance_values() -> None:
    g = [[0.0, 0.0, -2.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    traj = _gravity_traj(g)
    tv = build("gravity_tv_l1", {"lambda_tv": 0.5})
    # unit vectors: (0,0,-1) -> (1,0,0): L1 change 2; then 0
    torch.testing.assert_close(tv(traj), torch.tensor([-0.5 * 2.0]))
    align = build("gravity_align")(traj)
    bal = build("balance", {"lambda_tv": 0.5})(traj)
    torch.testing.assert_close(bal, align + tv(traj))
    torch.testing.assert_close(align, torch.tensor([-(0.0 + 1.0 + 1.0) / 3]))


# -- tracking --------------------------------------------------------------------------------------
def test_velocity_tracking_value_with_command_field() -> None:
    term = build("velocity_tracking_exp", {"sigma": 0.5, "yaw_weight": 0.5})
    traj = make_traj(batch=1, length=2)
    traj.data[..., LAYOUT.index("base_lin_vel", [0, 1])] = torch.tensor([[[1.0, 0.0], [0.5, 0.5]]])
    set_cols(traj, "base_ang_vel", ["z"], torch.tensor([[[0.2], [0.0]]]))
    set_cols(traj, "command", None, torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]]))
    r0 = math.exp(0.0) + 0.5 * math.exp(-0.04 / 0.5)
    r1 = math.exp(-0.5 / 0.5) + 0.5 * math.exp(-1.0 / 0.5)
    torch.testing.assert_close(term(traj), torch.tensor([(r0 + r1) / 2]))


def test_velocity_tracking_fixed_target_and_gradient() -> None:
    term = build("velocity_tracking_exp", {"target": [0.5, 0.0, 0.0], "sigma_yaw": 1.0})
    traj = make_traj(batch=2)
    set_cols(traj, "command", None, torch.full((2, L, 3), 9.0))  # ignored when a target is given
    data = traj.data.clone().requires_grad_(True)
    r = term(Trajectory(data, LAYOUT, DT))
    (grad,) = torch.autograd.grad(r.sum(), data)
    assert torch.all(grad[..., LAYOUT.slice("command")] == 0)
    vx = traj.data[..., LAYOUT.index("base_lin_vel", [0])]
    gvx = grad[..., LAYOUT.index("base_lin_vel", [0])]
    assert torch.all(torch.sign(gvx) == torch.sign(0.5 - vx))
    perfect = make_traj(batch=1)
    traj_p = Trajectory(perfect.data.clone(), LAYOUT, DT)
    traj_p.data[..., LAYOUT.index("base_lin_vel", [0, 1])] = torch.tensor([0.5, 0.0])
    traj_p.data[..., LAYOUT.index("base_ang_vel", ["z"])] = 0.0
    torch.testing.assert_close(term(traj_p), torch.tensor([1.5]))


# -- field targets ---------------------------------------------------------------------------------
def test_field_target_values() -> None:
    x = torch.tensor([[[1.0, -1.0, 0.0], [0.0, 0.0, 0.0]]])
    traj = make_traj(batch=1, length=2, base_lin_vel=x)
    p = {"field": "base_lin_vel", "elements": [0, 1], "target": [0.5, 0.0]}
    # errors: (0.5, -1) and (-0.5, 0)
    torch.testing.assert_close(build("field_target_l1", p)(traj), torch.tensor([-(1.5 + 0.5) / 2]))
    torch.testing.assert_close(build("field_target_l2", p)(traj), torch.tensor([-(1.25 + 0.25) / 2]))
    exp = build("field_target_exp", {**p, "sigma": 0.5})(traj)
    torch.testing.assert_close(exp, torch.tensor([(math.exp(-2.5) + math.exp(-0.5)) / 2]))
    smooth = build("field_target_l1", {**p, "smooth": 1e-3})(traj)
    eps = 1e-3
    expected = -sum(math.sqrt(e * e + eps * eps) for e in (0.5, -1.0, -0.5, 0.0)) / 2
    torch.testing.assert_close(smooth, torch.tensor([expected]))


def test_field_target_gradient_toward_target() -> None:
    for name in ("field_target_l1", "field_target_l2", "field_target_exp"):
        term = build(name, {"field": "prev_action", "elements": ["RR_calf"], "target": 0.2, **(
            {"sigma": 10.0} if name == "field_target_exp" else {})})
        traj = make_traj(batch=4, seed=3)
        data = traj.data.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(term(Trajectory(data, LAYOUT, DT)).sum(), data)
        col = LAYOUT.index("prev_action", ["RR_calf"])
        assert torch.all(torch.sign(grad[..., col]) == torch.sign(0.2 - traj.data[..., col])), name


def test_other_layout_resolves_by_name() -> None:
    term = build("joint_posture_l2", {"elements": ["FL_calf"], "target": 1.0})
    other = Layout((Field("extra", 2), *LAYOUT.fields))
    traj = make_traj(batch=1, length=1, layout=other)
    set_cols(traj, "q", ["FL_calf"], torch.tensor([[[3.0]]]))
    torch.testing.assert_close(term(traj), torch.tensor([-4.0]))


# -- composite -------------------------------------------------------------------------------------
def _const_term(values: list[float]) -> TermFn:
    def term(traj: Trajectory) -> torch.Tensor:
        return torch.tensor(values, dtype=traj.data.dtype) + 0.0 * traj.data.sum(dim=(1, 2))
    return term


def test_composite_weighted_sum_terms_and_shares() -> None:
    post = build("joint_posture_l2")
    vel = build("joint_vel_l2")
    comp = CompositeReward([("posture", 2.0, post), ("vel", -0.5, vel), ("c", 1.0, _const_term([1.0, -3.0]))])
    traj = make_traj(batch=2)
    traj.data.requires_grad_(True)
    res = comp(traj)
    assert res.total.shape == (2,)
    torch.testing.assert_close(res.terms["posture"], post(traj))
    torch.testing.assert_close(res.terms["vel"], vel(traj))
    torch.testing.assert_close(res.total, 2.0 * post(traj) - 0.5 * vel(traj) + torch.tensor([1.0, -3.0]))
    res.total.sum().backward()
    assert traj.data.grad is not None
    shares = res.shares()
    mags = {"posture": (2.0 * post(traj)).abs().mean().item(), "vel": (0.5 * vel(traj)).abs().mean().item(), "c": 2.0}
    denom = sum(mags.values())
    for k, m in mags.items():
        assert shares[k] == pytest.approx(m / denom, rel=1e-5)
    assert sum(shares.values()) == pytest.approx(1.0)
    assert comp.names == ["posture", "vel", "c"] and comp.weights["vel"] == -0.5
    assert res.means()["c"] == pytest.approx(-1.0)


def test_composite_set_weights_changes_the_sum() -> None:
    comp = CompositeReward([("a", 1.0, _const_term([1.0, 2.0])), ("b", 0.0, _const_term([10.0, 20.0]))])
    traj = make_traj(batch=2)
    comp.set_weights({"a": 0.0, "b": 2.0})
    torch.testing.assert_close(comp(traj).total, torch.tensor([20.0, 40.0]))
    assert comp.weights == {"a": 0.0, "b": 2.0} and comp.names == ["a", "b"]
    with pytest.raises(DmpcError, match="rewards.c: no such term; valid: a, b"):
        comp.set_weights({"c": 1.0})


def test_composite_nan_detection_names_term_and_rows() -> None:
    comp = CompositeReward([("ok", 1.0, _const_term([0.0, 0.0, 0.0])),
                            ("bad", 1.0, _const_term([0.0, math.nan, math.inf]))])
    with pytest.raises(NonFiniteRewardError) as exc:
        comp(make_traj(batch=3))
    assert exc.value.term == "bad" and exc.value.rows == [1, 2]
    assert "'bad'" in str(exc.value) and isinstance(exc.value, DmpcError)
    unchecked = CompositeReward([("bad", 1.0, _const_term([0.0, math.nan, 0.0]))], check_finite=False)
    assert torch.isnan(unchecked(make_traj(batch=3)).total[1])


def test_composite_shape_check() -> None:
    def wrong(traj: Trajectory) -> torch.Tensor:
        return traj.data.sum(-1)  # (B, L)
    comp = CompositeReward([("wrong", 1.0, wrong)])
    with pytest.raises(RewardShapeError, match="'wrong'.*shape"):
        comp(make_traj(batch=2))


@pytest.mark.parametrize("entries", [
    [("a", 1.0, _const_term([0.0])), ("a", 1.0, _const_term([0.0]))],
    [("a", math.nan, _const_term([0.0]))],
    [("a", "1", _const_term([0.0]))],
    [("a", 1.0, 3)],
    [("", 1.0, _const_term([0.0]))],
])
def test_composite_bad_entries(entries: list[Any]) -> None:
    with pytest.raises(DmpcError):
        CompositeReward(entries)


def test_composite_empty_is_zero() -> None:
    res = CompositeReward([])(make_traj(batch=3))
    torch.testing.assert_close(res.total, torch.zeros(3))
    assert res.shares() == {}


def test_composite_from_specs() -> None:
    specs = {
        "posture": {"term": "joint_posture_l2", "weight": 2.0, "params": {"target": 0.1}},
        "joint_vel_l2": {"weight": 0.1},
    }
    comp = CompositeReward.from_specs(ctx(), specs)
    traj = make_traj(batch=2)
    expected = 2.0 * build("joint_posture_l2", {"target": 0.1})(traj) + 0.1 * build("joint_vel_l2")(traj)
    torch.testing.assert_close(comp(traj).total, expected)
    with pytest.raises(DmpcError, match=r"rewards\.posture\.params"):
        CompositeReward.from_specs(ctx(), {"posture": {"term": "joint_posture_l2", "params": {"field": "x"}}})
    with pytest.raises(DmpcError, match=r"rewards\.p\.term"):
        CompositeReward.from_specs(ctx(), {"p": {"term": "joint_postur_l2"}})
    with pytest.raises(DmpcError, match=r"rewards\.p\.wieght"):
        CompositeReward.from_specs(ctx(), {"p": {"term": "joint_posture_l2", "wieght": 1.0}})


# -- roll/pitch rate -------------------------------------------------------------------------------
def test_base_ang_vel_xy_l2_value_gradient_and_registration() -> None:
    info = registry.get("reward", "base_ang_vel_xy_l2")
    assert not info.is_class and info.doc.endswith("returns (B,).")
    term = build("base_ang_vel_xy_l2")
    w = torch.tensor([[[0.5, -1.0, 3.0], [0.0, 2.0, -3.0], [1.0, 0.0, 0.0], [0.0, 0.0, 9.0]]])  # (1, L, 3)
    traj = make_traj(batch=1, base_ang_vel=w)
    expected = -((0.25 + 1.0) + 4.0 + 1.0 + 0.0) / L  # the yaw rate (z) is not read
    torch.testing.assert_close(term(traj), torch.tensor([expected]))
    traj.data.requires_grad_(True)
    term(traj).sum().backward()
    g = traj.data.grad[..., LAYOUT.index("base_ang_vel")]
    torch.testing.assert_close(g[..., :2], -2.0 * w[..., :2] / L)  # pushes roll/pitch rate to zero
    assert float(g[..., 2].abs().max()) == 0.0 and float(traj.data.grad.abs().sum()) == float(g.abs().sum())
    only_x = build("base_ang_vel_xy_l2", {"elements": ["x"]})
    torch.testing.assert_close(only_x(Trajectory(traj.data.detach(), LAYOUT, DT)), torch.tensor([-(0.25 + 1.0) / L]))


# -- terms that give guidance no gradient ----------------------------------------------------------
def test_gradient_problems_name_each_term_without_a_gradient() -> None:
    from dmpc.rewards.composite import gradient_problems

    def fine(t: Trajectory) -> torch.Tensor:
        return -t.get("q").pow(2).sum((1, 2))

    def inactive(t: Trajectory) -> torch.Tensor:  # zero gradient here, but a gradient: fine
        return -torch.relu(t.get("q") - 100.0).sum((1, 2))

    broken = {
        "detached": (lambda t: fine(Trajectory(t.data.detach(), t.layout, t.dt)), "cut off"),
        "item": (lambda t: torch.full((t.batch,), t.get("q").mean().item()), "cut off"),
        "argmax": (lambda t: t.get("q").flatten(1).argmax(1), "int64"),
        "integer": (lambda t: t.get("q").round().to(torch.int32).sum((1, 2)), "not floats"),
        "constant": (lambda t: torch.zeros(t.batch, requires_grad=True), "does not depend"),
    }
    reward = CompositeReward([("fine", 1.0, fine), ("inactive", 1.0, inactive)]
                             + [(n, 1.0, fn) for n, (fn, _) in broken.items()])
    problems = gradient_problems(reward, make_traj(batch=3))
    assert set(problems) == set(broken)
    for name, (_, needle) in broken.items():
        assert needle in problems[name], (name, problems[name])
    assert gradient_problems(CompositeReward([("fine", 1.0, fine)]), make_traj()) == {}

    class TotalOnly:  # a reward without terms is checked through its total
        def __call__(self, t: Trajectory) -> Any:
            return type("R", (), {"total": t.get("q").sum((1, 2)).detach()})()

    assert list(gradient_problems(TotalOnly(), make_traj())) == ["total"]
