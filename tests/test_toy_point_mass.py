"""The point-mass toy: layout, dynamics, scripted data."""

from __future__ import annotations

import pytest
import torch

from dmpc.errors import DmpcError
from dmpc.robots.point_mass import DT, PointMass, generate_dataset, make_windows, point_mass_layout


def test_layout() -> None:
    lay = point_mass_layout()
    assert lay.names == ["pos", "vel", "force"] and lay.dim == 6
    assert lay.indices("state") == [0, 1, 2, 3] and lay.indices("action") == [4, 5]
    assert lay.index("pos", ["y"]) == [1] and lay.field("force").elements == ("x", "y")
    assert DT == 0.1


def test_step_is_semi_implicit_euler_with_drag_and_force_limit() -> None:
    pm = PointMass()
    s = torch.tensor([[0.0, 1.0, 2.0, 0.0]])
    nxt = pm.step(s, torch.tensor([[10.0, -1.0]]))  # x force clipped to 3
    vel = torch.tensor([2.0 + 0.1 * (3.0 - 0.5 * 2.0), 0.1 * -1.0])
    torch.testing.assert_close(nxt, torch.cat([torch.tensor([0.0, 1.0]) + 0.1 * vel, vel])[None])


def test_dataset_windows_follow_the_dynamics_exactly() -> None:
    d = generate_dataset(num_episodes=16, length=30, window=10, stride=2, seed=1)
    assert d.shape == (16 * ((30 - 10) // 2 + 1), 10, 6)
    assert float(PointMass().dynamics_residual(d).max()) < 1e-6
    assert float(d[..., 4:].abs().max()) <= 3.0


def test_dataset_is_seeded_and_diverse() -> None:
    a = generate_dataset(num_episodes=64, length=40, window=8, seed=3)
    assert torch.equal(a, generate_dataset(num_episodes=64, length=40, window=8, seed=3))
    assert not torch.equal(a, generate_dataset(num_episodes=64, length=40, window=8, seed=4))
    pos, vel, force = a[..., :2], a[..., 2:4], a[..., 4:]
    assert float(pos.amin()) < -0.8 and float(pos.amax()) > 0.8  # covers the arena
    assert bool((vel.flatten(0, 1).std(0) > 0.3).all()) and bool((force.flatten(0, 1).std(0) > 0.5).all())


def test_rollout_and_windows() -> None:
    pm = PointMass()
    s0 = torch.zeros(2, 4)
    acts = torch.ones(2, 5, 2)
    traj = pm.simulate(s0, acts)
    assert traj.shape == (2, 5, 6) and float(pm.dynamics_residual(traj).max()) == 0.0
    ep = torch.arange(2 * 7 * 6, dtype=torch.float32).view(2, 7, 6)
    w = make_windows(ep, 3, stride=2)
    assert w.shape == (2 * 3, 3, 6)
    assert torch.equal(w[1], ep[0, 2:5]) and torch.equal(w[3], ep[1, 0:3])
    with pytest.raises(DmpcError):
        make_windows(ep, 8)
    with pytest.raises(DmpcError):
        pm.simulate(torch.zeros(2, 3), acts)


def test_make_windows_length_keyword_and_its_deprecated_name() -> None:
    """make_windows' window size is ``length=`` (rows, L = H + 1); ``horizon=`` warns for one release."""
    ep = torch.arange(2 * 7 * 6, dtype=torch.float32).view(2, 7, 6)
    w = make_windows(ep, length=3, stride=2)
    assert w.shape == (2 * 3, 3, 6)
    with pytest.warns(DeprecationWarning, match=r"make_windows\(\): the keyword horizon= is deprecated.*use length="):
        assert torch.equal(make_windows(ep, horizon=3, stride=2), w)
    with pytest.raises(TypeError, match="got both length= and its deprecated name horizon="):
        make_windows(ep, length=3, horizon=3)
    with pytest.raises(TypeError, match="got both length="):
        make_windows(ep, 3, horizon=3)


def test_generate_dataset_window_keyword_and_its_deprecated_name() -> None:
    """generate_dataset's window rows are ``window=`` (``length=`` is the episode's steps); ``horizon=`` warns."""
    new = generate_dataset(num_episodes=4, length=20, window=5, seed=2)
    assert new.shape[1:] == (5, 6)
    with pytest.warns(DeprecationWarning, match=r"generate_dataset\(\): the keyword horizon= is deprecated.*window="):
        assert torch.equal(generate_dataset(num_episodes=4, length=20, horizon=5, seed=2), new)
    with pytest.raises(TypeError, match="got both window= and its deprecated name horizon="):
        generate_dataset(num_episodes=4, length=20, window=5, horizon=5)
