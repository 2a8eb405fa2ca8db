"""The task reward R: a weighted sum of named terms, with per-term values and sanity checks."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from dmpc.errors import DmpcError, NonFiniteError, TermError
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext

TermFn = Callable[[Trajectory], torch.Tensor]


class RewardTermError(DmpcError):
    """A reward term produced an unusable value; ``term`` is the term's name in the composite."""

    def __init__(self, term: str, message: str) -> None:
        super().__init__(message)
        self.term = term


class NonFiniteRewardError(RewardTermError, NonFiniteError):
    """A reward term returned NaN or +-inf; ``rows`` are the batch rows (candidates) affected.

    Inside a plan it is a failed plan (a :class:`~dmpc.errors.NonFiniteError` at ``rewards.<term>``).
    """

    def __init__(self, term: str, rows: list[int], batch: int) -> None:
        shown = rows[:8]
        more = f" (+{len(rows) - len(shown)} more)" if len(rows) > len(shown) else ""
        RewardTermError.__init__(self, term, f"reward term '{term}' returned NaN/inf for {len(rows)} of {batch} "
                                             f"candidate(s), rows {shown}{more}")
        self.where = f"rewards.{term}"
        self.rows = rows


class RewardTermRaised(RewardTermError, TermError):
    """A reward term raised an exception while it was evaluated (a failed plan at ``rewards.<term>``)."""

    def __init__(self, term: str, exc: BaseException) -> None:
        RewardTermError.__init__(self, term, f"reward term '{term}' raised {type(exc).__name__}: {exc}")
        self.where = f"rewards.{term}"


class RewardShapeError(RewardTermError):
    """A reward term returned something other than a (B,) tensor."""


@dataclass
class RewardResult:
    """What :class:`CompositeReward` returns.

    ``total`` (B,) = sum_i w_i R_i; ``terms`` holds the unweighted R_i, each (B,); ``weights`` the w_i.
    """

    total: torch.Tensor
    terms: dict[str, torch.Tensor]
    weights: dict[str, float] = field(default_factory=dict)

    def weighted(self) -> dict[str, torch.Tensor]:
        """(B,) per term: w_i R_i."""
        return {n: self.weights.get(n, 1.0) * r for n, r in self.terms.items()}

    def shares(self) -> dict[str, float]:
        """Each term's share of the reward's magnitude: mean_b |w_i R_i| / sum_j mean_b |w_j R_j|.

        The shares sum to 1 (all 0 when every weighted term is 0). Use them to see which term dominates.
        """
        mags = {n: float(r.detach().abs().mean()) for n, r in self.weighted().items()}
        denom = sum(mags.values())
        if denom <= 0 or not math.isfinite(denom):
            return {n: 0.0 for n in mags}
        return {n: m / denom for n, m in mags.items()}

    def means(self) -> dict[str, float]:
        """Batch mean of each unweighted term and of the total (key ``"total"``), for logging."""
        out = {n: float(r.detach().mean()) for n, r in self.terms.items()}
        out["total"] = float(self.total.detach().mean())
        return out


class CompositeReward:
    """R(tau) = sum_i w_i R_i(tau) over named terms ``(name, weight, term)``; each term maps a Trajectory to (B,).

    Calling it returns a :class:`RewardResult`. Every term's output is checked: a non-(B,) tensor
    raises :class:`RewardShapeError`, a NaN/inf raises :class:`NonFiniteRewardError` (both name the
    term; the caller decides what to do). ``check_finite=False`` skips the NaN/inf check, which
    costs one device synchronization per call. A composite with no terms returns zeros.
    """

    def __init__(self, terms: Sequence[tuple[str, float, TermFn]], *, check_finite: bool = True) -> None:
        seen: set[str] = set()
        entries: list[tuple[str, float, TermFn]] = []
        for item in terms:
            if not isinstance(item, tuple | list) or len(item) != 3:
                raise DmpcError(f"rewards: each entry must be (name, weight, term), got {item!r}")
            name, weight, fn = item
            if not isinstance(name, str) or not name:
                raise DmpcError(f"rewards: term name must be a non-empty string, got {name!r}")
            if name in seen:
                raise DmpcError(f"rewards.{name}: name used twice")
            seen.add(name)
            if isinstance(weight, bool) or not isinstance(weight, int | float) or not math.isfinite(weight):
                raise DmpcError(f"rewards.{name}.weight: must be a finite number, got {weight!r}")
            if not callable(fn):
                raise DmpcError(f"rewards.{name}: term is not callable ({type(fn).__name__})")
            entries.append((name, float(weight), fn))
        self._entries = entries
        self.check_finite = check_finite

    @classmethod
    def from_specs(
        cls,
        ctx: BuildContext,
        specs: Mapping[str, Mapping[str, Any]],
        *,
        where: str = "rewards",
        check_finite: bool = True,
    ) -> CompositeReward:
        """Build from ``{name: {term: <registered name, default name>, weight: 1.0, params: {...}}}``.

        Each term is looked up in the registry and bound (its parameters validated) against ``ctx``;
        errors name the key path, e.g. ``rewards.posture.params.target``.
        """
        from dmpc import registry

        registry.load_builtins()
        entries: list[tuple[str, float, TermFn]] = []
        for name, spec in specs.items():
            loc = f"{where}.{name}"
            if not isinstance(spec, Mapping):
                raise DmpcError(f"{loc}: expected a mapping with term/weight/params, got {type(spec).__name__}")
            extra = sorted(set(spec) - {"term", "weight", "params"})
            if extra:
                raise DmpcError(f"{loc}.{extra[0]}: unknown key; valid: params, term, weight")
            term_name = spec.get("term", name)
            weight = spec.get("weight", 1.0)
            params = spec.get("params") or {}
            if not isinstance(params, Mapping):
                raise DmpcError(f"{loc}.params: expected a mapping, got {type(params).__name__}")
            try:
                info = registry.get("reward", str(term_name))
            except DmpcError as exc:
                raise DmpcError(f"{loc}.term: {exc}") from None
            try:
                fn = info.bind(ctx, dict(params), where=f"{loc}.params")
            except DmpcError as exc:
                msg = str(exc)
                raise DmpcError(msg if msg.startswith(loc) else f"{loc}.params: {msg}") from None
            if isinstance(weight, bool) or not isinstance(weight, int | float):
                raise DmpcError(f"{loc}.weight: must be a number, got {weight!r}")
            entries.append((name, weight, fn))
        return cls(entries, check_finite=check_finite)

    @property
    def names(self) -> list[str]:
        return [n for n, _, _ in self._entries]

    @property
    def weights(self) -> dict[str, float]:
        return {n: w for n, w, _ in self._entries}

    def set_weights(self, weights: Mapping[str, float]) -> None:
        """Change the weights of named terms (e.g. a weight schedule during an episode)."""
        unknown = sorted(set(weights) - set(self.names))
        if unknown:
            raise DmpcError(f"rewards.{unknown[0]}: no such term; valid: {', '.join(self.names)}")
        self._entries = [(n, float(weights.get(n, w)), fn) for n, w, fn in self._entries]

    def __len__(self) -> int:
        return len(self._entries)

    def active(self) -> CompositeReward:
        """The terms with a nonzero weight, what guidance differentiates (a weight-0 term, e.g. one a weight
        schedule switches on later, is only reported); ``self`` when every weight is nonzero, or none is."""
        live = [e for e in self._entries if e[1] != 0.0]
        if len(live) in (0, len(self._entries)):
            return self
        return CompositeReward(live, check_finite=self.check_finite)

    def __call__(self, traj: Trajectory) -> RewardResult:
        batch = traj.batch
        values: dict[str, torch.Tensor] = {}
        for name, _, fn in self._entries:
            try:
                r = fn(traj)
            except DmpcError:
                raise
            except Exception as exc:  # a plugin's bug: this plan fails, control goes on (and says where)
                raise RewardTermRaised(name, exc) from exc
            if not isinstance(r, torch.Tensor):
                raise RewardShapeError(name, f"rewards.{name}: reward term '{name}' returned {type(r).__name__}, "
                                             f"expected a tensor of shape ({batch},)")
            if r.shape != (batch,):
                raise RewardShapeError(name, f"rewards.{name}: reward term '{name}' returned shape "
                                             f"{tuple(r.shape)}, expected ({batch},)")
            values[name] = r
        if self.check_finite and values:
            self._check_finite(values, batch)
        total = torch.zeros(batch, dtype=traj.data.dtype, device=traj.data.device)
        for name, w, _ in self._entries:
            total = total + w * values[name]
        return RewardResult(total=total, terms=values, weights=self.weights)

    @staticmethod
    def _check_finite(values: dict[str, torch.Tensor], batch: int) -> None:
        stacked = torch.stack([r.detach() for r in values.values()])  # (T, B)
        finite = torch.isfinite(stacked)
        if bool(finite.all()):
            return
        for name, ok in zip(values, finite, strict=True):
            if not bool(ok.all()):
                rows = (~ok).nonzero().flatten().tolist()
                raise NonFiniteRewardError(name, rows, batch)


def gradient_problems(reward: Callable[[Trajectory], Any], traj: Trajectory) -> dict[str, str]:
    """Reward terms that give guidance no gradient on ``traj``: name -> reason (empty when all are fine).

    ``reward(traj)`` returns an object with ``total`` (B,) and optionally ``terms`` (name -> (B,)), as a
    :class:`CompositeReward` does. ``traj.data`` is detached and made a leaf here. A term fails when its
    value is not a floating tensor (an ``argmax`` or integer arithmetic), is cut off from the
    trajectory (``.detach()``, ``.item()``, a NumPy round trip), or does not depend on it at all. A term
    whose gradient is zero at this point but defined (a penalty that is inactive here) passes. A
    reward without ``terms`` is checked through its total (reported as ``"total"``).
    """
    leaf = traj.data.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        out = reward(Trajectory(leaf, traj.layout, traj.dt, traj.k))
        terms = dict(getattr(out, "terms", None) or {}) or {"total": getattr(out, "total", None)}
        problems: dict[str, str] = {}
        for name, value in terms.items():
            if not isinstance(value, torch.Tensor):
                problems[name] = f"returns {type(value).__name__}, not a tensor"
            elif not (value.is_floating_point() or value.is_complex()):
                dtype = str(value.dtype).replace("torch.", "")
                problems[name] = f"returns {dtype} values, not floats (argmax, rounding?)"
            elif not value.requires_grad:
                problems[name] = "is cut off from the trajectory (.detach(), .item(), NumPy or a non-differentiable op)"
            else:
                (grad,) = torch.autograd.grad(value.sum(), leaf, retain_graph=True, allow_unused=True)
                if grad is None:
                    problems[name] = "does not depend on the trajectory"
    return problems
