"""A 2-D point mass with a scripted, diverse data generator: the toy system for tests and benchmarks.

State ``pos`` (x, y) and ``vel`` (x, y); action ``force`` (x, y); per-step vector D = 6 laid out
[pos, vel, force]. Semi-implicit Euler with linear drag, force clipped to ``force_limit``:

    vel_{t+1} = vel_t + dt * (force_t / mass - damping * vel_t)
    pos_{t+1} = pos_t + dt * vel_{t+1}

Row t of a trajectory holds (s_t, a_t), so s_{t+1} = f(s_t, a_t) between consecutive rows.

Data: PD controllers chasing random goals that jump at random times, with per-episode gains and
action noise of per-episode size, cut into sliding windows (N, L, D) of L rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dmpc.deprecation import length_was_horizon, renamed_keyword
from dmpc.errors import DmpcError
from dmpc.layout import Field, Layout

DT = 0.1


def point_mass_layout() -> Layout:
    """[pos (x, y) state, vel (x, y) state, force (x, y) action]."""
    return Layout((
        Field("pos", 2, "state", ("x", "y")),
        Field("vel", 2, "state", ("x", "y")),
        Field("force", 2, "action", ("x", "y")),
    ))


@dataclass(frozen=True)
class PointMass:
    """Batched point-mass dynamics in torch (device follows the inputs)."""

    dt: float = DT
    mass: float = 1.0
    damping: float = 0.5
    force_limit: float = 3.0

    @property
    def layout(self) -> Layout:
        return point_mass_layout()

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, 4) [pos, vel], (B, 2) force -> (B, 4) next state (force clipped to the limit)."""
        force = action.clamp(-self.force_limit, self.force_limit)
        pos, vel = state[..., :2], state[..., 2:4]
        vel_next = vel + self.dt * (force / self.mass - self.damping * vel)
        return torch.cat([pos + self.dt * vel_next, vel_next], dim=-1)

    def simulate(self, s0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B, 4), (B, T, 2) -> (B, T, 6) rows (s_t, clipped a_t) for t = 0..T-1."""
        if s0.ndim != 2 or s0.shape[-1] != 4 or actions.ndim != 3 or actions.shape[-1] != 2:
            raise DmpcError(f"simulate expects s0 (B, 4) and actions (B, T, 2); got {tuple(s0.shape)}, "
                            f"{tuple(actions.shape)}")
        rows, s = [], s0
        for t in range(actions.shape[1]):
            a = actions[:, t].clamp(-self.force_limit, self.force_limit)
            rows.append(torch.cat([s, a], dim=-1))
            s = self.step(s, a)
        return torch.stack(rows, dim=1)

    def dynamics_residual(self, traj: torch.Tensor) -> torch.Tensor:
        """(B, L, 6) -> (B, L-1): || s_{t+1} - f(s_t, a_t) || per transition (0 for real data)."""
        s, a = traj[..., :4], traj[..., 4:6]
        pred = self.step(s[:, :-1].reshape(-1, 4), a[:, :-1].reshape(-1, 2)).view(traj.shape[0], -1, 4)
        return (s[:, 1:] - pred).norm(dim=-1)

    def generate_episodes(self, num_episodes: int, length: int, generator: torch.Generator | None = None,
                          device: torch.device | str = "cpu", *, arena: float = 1.0,
                          switch_prob: float = 0.05) -> torch.Tensor:
        """(num_episodes, length, 6) scripted episodes: noisy PD control towards jumping random goals.

        Per episode: start pos ~ U[-arena, arena]^2, vel ~ N(0, 0.3^2); kp ~ U[2, 8], kd ~ U[1, 4],
        action noise std ~ U[0.05, 0.6]; each step the goal is redrawn with ``switch_prob``.
        """
        if num_episodes < 1 or length < 1:
            raise DmpcError(f"need num_episodes >= 1 and length >= 1, got {num_episodes} and {length}")
        E = num_episodes

        def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
            return lo + (hi - lo) * torch.rand(shape, generator=generator, device=device)

        def normal(std: float | torch.Tensor, *shape: int) -> torch.Tensor:
            return std * torch.randn(shape, generator=generator, device=device)

        state = torch.cat([uniform(-arena, arena, E, 2), normal(0.3, E, 2)], dim=-1)
        goal = uniform(-1.2 * arena, 1.2 * arena, E, 2)
        kp, kd = uniform(2.0, 8.0, E, 1), uniform(1.0, 4.0, E, 1)
        noise_std = uniform(0.05, 0.6, E, 1)
        rows = []
        for _ in range(length):
            switch = torch.rand((E, 1), generator=generator, device=device) < switch_prob
            goal = torch.where(switch, uniform(-1.2 * arena, 1.2 * arena, E, 2), goal)
            force = kp * (goal - state[:, :2]) - kd * state[:, 2:4] + normal(noise_std, E, 2)
            force = force.clamp(-self.force_limit, self.force_limit)
            rows.append(torch.cat([state, force], dim=-1))
            state = self.step(state, force)
        return torch.stack(rows, dim=1)


@length_was_horizon
def make_windows(episodes: torch.Tensor, length: int, stride: int = 1) -> torch.Tensor:
    """(M, T, D) episodes -> (N, L, D) sliding windows of L = ``length`` rows, N = M * ((T - L) // stride + 1)."""
    if episodes.ndim != 3:
        raise DmpcError(f"episodes must be (M, T, D), got {tuple(episodes.shape)}")
    if not 1 <= length <= episodes.shape[1] or stride < 1:
        raise DmpcError(f"need 1 <= length <= {episodes.shape[1]} and stride >= 1, got {length} and {stride}")
    win = episodes.unfold(1, length, stride)  # (M, n, D, L)
    return win.permute(0, 1, 3, 2).reshape(-1, length, episodes.shape[2]).contiguous()


@renamed_keyword("horizon", "window", "the rows of each window: L = H + 1 for a planning horizon H")
def generate_dataset(num_episodes: int = 256, length: int = 64, window: int = 10, stride: int = 2,
                     seed: int = 0, device: torch.device | str = "cpu",
                     system: PointMass | None = None) -> torch.Tensor:
    """Seeded (N, window, 6) windows of scripted point-mass episodes of ``length`` steps, physical units."""
    system = system or PointMass()
    gen = torch.Generator(device=device).manual_seed(seed)
    episodes = system.generate_episodes(num_episodes, length, gen, device)
    return make_windows(episodes, window, stride)
