"""Training windows: every window of L = H + 1 consecutive steps of an episode, stored once as rows.

    ws = WindowSet.from_dataset(Dataset("data/go2.h5"), length=12)
    batch = ws.gather(torch.randint(0, ws.num_windows, (256,)))     # (256, L, W) physical

Window ``i`` is ``rows[starts[i] : starts[i] + length]``; keeping the step rows (R, W) once, not every
overlapping window, keeps memory at 1 / L. ``episode_ids`` (N,) says which episode (or rollout
segment) each window comes from, so validation can hold out whole episodes; ``returns`` and ``fell``
(N,) are the realized return and fall flag finetuning scores windows with (None elsewhere).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from dmpc.errors import DmpcError


@dataclass
class WindowSet:
    """Windows over step rows: ``rows`` (R, W) float32 physical, ``starts`` (N,) long, ``length`` L."""

    rows: torch.Tensor
    starts: torch.Tensor
    length: int
    episode_ids: torch.Tensor | None = None  # (N,) long
    returns: torch.Tensor | None = None  # (N,) float32
    fell: torch.Tensor | None = None  # (N,) bool

    @classmethod
    def from_windows(cls, windows: torch.Tensor, episode_ids: torch.Tensor | None = None) -> WindowSet:
        """From a stacked (N, L, W) tensor (each window's rows stored separately)."""
        n, length, dim = windows.shape
        rows = windows.detach().to("cpu", torch.float32).reshape(n * length, dim)
        ids = None if episode_ids is None else torch.as_tensor(episode_ids, dtype=torch.long).reshape(-1).cpu()
        return cls(rows, torch.arange(n) * length, length, ids)

    @classmethod
    def from_segments(cls, rows: torch.Tensor, seg_len: torch.Tensor, length: int, stride: int = 1) -> WindowSet:
        """Every ``stride``-th window of ``length`` rows inside each segment of consecutive rows.

        ``rows`` (R, W) holds the segments back to back, ``seg_len`` (S,) their lengths; a segment
        shorter than ``length`` has no window. ``episode_ids`` is the segment index.
        """
        starts, ids = [], []
        offset = 0
        for i, n in enumerate(seg_len.tolist()):
            if n >= length:
                s = torch.arange(0, n - length + 1, stride, dtype=torch.long)
                starts.append(s + offset)
                ids.append(torch.full_like(s, i))
            offset += n
        st = torch.cat(starts) if starts else torch.zeros(0, dtype=torch.long)
        ep = torch.cat(ids) if ids else torch.zeros(0, dtype=torch.long)
        return cls(rows, st, int(length), ep)

    @classmethod
    def from_dataset(cls, ds: Any, length: int) -> WindowSet:
        """Every window of ``length`` steps of a :class:`dmpc.io.dataset.Dataset` (its episodes' ids)."""
        index = ds.window_index(length)  # (N, 2): episode position, start step
        lengths = torch.as_tensor(ds.lengths, dtype=torch.long)
        offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(lengths, 0)])
        idx = torch.as_tensor(np.asarray(index), dtype=torch.long).reshape(-1, 2)
        rows = torch.from_numpy(ds.rows()).to(torch.float32)
        return cls(rows, offsets[idx[:, 0]] + idx[:, 1], int(length), idx[:, 0].clone())

    @property
    def num_windows(self) -> int:
        return int(self.starts.shape[0])

    @property
    def dim(self) -> int:
        return int(self.rows.shape[1])

    def gather(self, idx: torch.Tensor) -> torch.Tensor:
        """(len(idx), L, W) the windows with indices ``idx`` (on the device of ``rows``)."""
        s = self.starts[idx]
        return self.rows[s[:, None] + torch.arange(self.length, device=s.device)[None, :]]

    def covered_rows(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """The rows that lie in at least one of the windows ``idx`` (None: all), each once."""
        starts = self.starts if idx is None else self.starts[idx]
        mask = torch.zeros(self.rows.shape[0], dtype=torch.bool)
        for j in range(self.length):
            mask[starts + j] = True
        return self.rows[mask]

    def select(self, keep: torch.Tensor) -> WindowSet:
        """The windows ``keep`` (a bool mask or indices) selects; the rows are shared."""
        def pick(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t[keep]

        return replace(self, starts=self.starts[keep], episode_ids=pick(self.episode_ids),
                       returns=pick(self.returns), fell=pick(self.fell))

    def check(self, dim: int, length: int, what: str = "training windows") -> None:
        """Raise DmpcError unless the windows are ``length`` x ``dim``, finite and not empty."""
        if self.length != length or self.rows.ndim != 2 or self.rows.shape[1] != dim:
            raise DmpcError(f"{what} must be (N, {length}, {dim}); got windows of {self.length} steps x "
                            f"{self.rows.shape[-1]}")
        if self.num_windows == 0:
            raise DmpcError(f"no {what} (episodes shorter than horizon + 1?)")
        if not bool(torch.isfinite(self.rows).all()):
            raise DmpcError(f"{what} contain NaN or inf")


def split_windows(
    n: int, episode_ids: torch.Tensor | None, val_fraction: float, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(train_idx, val_idx) into ``n`` windows: whole episodes are held out when ``episode_ids`` (n,) is given.

    At least one episode (or window) is held out when ``val_fraction > 0`` and there are two or more;
    the choice is a seeded permutation, so it is the same on every run with the same seed.
    """
    g = torch.Generator().manual_seed(int(seed) + 7919)
    all_idx = torch.arange(n)
    if val_fraction <= 0:
        return all_idx, all_idx[:0]
    if episode_ids is None:
        if n < 2:
            return all_idx, all_idx[:0]
        perm = torch.randperm(n, generator=g)
        n_val = min(n - 1, max(1, round(val_fraction * n)))
        return perm[n_val:].sort().values, perm[:n_val].sort().values
    ids = torch.as_tensor(episode_ids).reshape(-1).cpu()
    if ids.shape[0] != n:
        raise DmpcError(f"episode_ids has {ids.shape[0]} entries for {n} windows")
    episodes = torch.unique(ids)
    if episodes.numel() < 2:
        return all_idx, all_idx[:0]
    perm = episodes[torch.randperm(episodes.numel(), generator=g)]
    n_val = min(episodes.numel() - 1, max(1, round(val_fraction * episodes.numel())))
    is_val = torch.isin(ids, perm[:n_val])
    return all_idx[~is_val], all_idx[is_val]
