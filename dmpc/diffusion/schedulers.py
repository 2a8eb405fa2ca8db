"""Noise schedulers: the forward (noising) process and one reverse step given an x0 prediction.

A scheduler never sees the model. It knows the variance schedule, how to noise clean data to a
step, and how to move a noisy sample one step back once someone has predicted the clean sample.
All of its math happens in the model's *normalized* space (the space in which the forward process
adds N(0, I) noise); the sampler converts to and from physical units around it.

Conventions, shared by both schedulers (they follow the paper):

    K                 number of training diffusion steps (``num_train_steps``)
    k                 a diffusion step, 1..K; x_0 is clean data, x_K is (almost) pure noise
    alphas_cumprod    (K + 1,) float64, alphas_cumprod[0] = 1 (clean), strictly decreasing in k
    timesteps         the steps a full reverse run visits, descending; the run ends at x_0
    prev_timestep(k)  the step the reverse update from k lands on (k - 1 for DDPM, 0 after the last)

    x_k = sqrt(abar_k) x_0 + sqrt(1 - abar_k) eps,   eps ~ N(0, I)               (add_noise)

Warm start ("early-step caching"): ``timesteps_from(m)`` drops the first ``m`` of the
``num_inference_steps`` reverse steps. A given trajectory is noised to ``timesteps_from(m)[0]``
and only the remaining ``num_inference_steps - m`` steps run (the paper: K = 10, m = 7 -> 3 steps).
"""

from __future__ import annotations

import abc
import math
from typing import Any, Literal

import torch

from dmpc.errors import DmpcError, unknown

BetaSchedule = Literal["cosine", "linear"]
BETA_SCHEDULES: tuple[str, ...] = ("cosine", "linear")


def make_betas(
    num_steps: int,
    schedule: str = "cosine",
    *,
    beta_start: float | None = None,
    beta_end: float | None = None,
    cosine_s: float = 0.008,
    max_beta: float = 0.999,
) -> torch.Tensor:
    """(K + 1,) float64 betas with betas[0] = 0 (the clean step) and betas[1..K] in (0, max_beta].

    ``cosine``: Nichol & Dhariwal's squared-cosine schedule of alphas_cumprod (offset ``cosine_s``).
    ``linear``: betas evenly spaced from ``beta_start`` to ``beta_end``; the defaults are the usual
    1e-4 .. 2e-2 of a 1000-step model rescaled by 1000 / K (capped at ``max_beta``), so that a short
    chain still ends near pure noise.
    """
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise DmpcError(f"number of diffusion steps must be a positive integer, got {num_steps!r}")
    if not 0.0 < max_beta < 1.0:
        raise DmpcError(f"max_beta must be in (0, 1), got {max_beta}")
    K = num_steps
    if schedule == "cosine":
        k = torch.arange(K + 1, dtype=torch.float64)
        f = torch.cos(((k / K) + cosine_s) / (1.0 + cosine_s) * math.pi / 2.0) ** 2
        abar = f / f[0]
        betas = (1.0 - abar[1:] / abar[:-1]).clamp(min=0.0, max=max_beta)
    elif schedule == "linear":
        scale = 1000.0 / K
        lo = beta_start if beta_start is not None else min(1e-4 * scale, max_beta)
        hi = beta_end if beta_end is not None else min(2e-2 * scale, max_beta)
        if not (0.0 < lo <= hi < 1.0):
            raise DmpcError(f"linear schedule needs 0 < beta_start <= beta_end < 1, got {lo} and {hi}")
        betas = torch.linspace(lo, hi, K, dtype=torch.float64)
    else:
        raise unknown("beta schedule", str(schedule), BETA_SCHEDULES)
    if not bool((betas > 0).all()):
        raise DmpcError(f"beta schedule '{schedule}' with {K} steps produced a zero beta; use fewer steps")
    return torch.cat([torch.zeros(1, dtype=torch.float64), betas])


class Scheduler(abc.ABC):
    """The base of every scheduler: the forward-process math (alphas, ``add_noise``, posterior), the
    reverse steps it visits (``set_timesteps``, ``timesteps_from``), one reverse ``step`` and
    ``to_config``. A new scheduler subclasses it, calls ``set_timesteps`` in ``__init__`` and implements
    ``step`` and ``to_config`` (and registers in :data:`SCHEDULERS` to be rebuilt from a checkpoint).
    """

    num_train_steps: int
    timesteps: torch.Tensor  # (n,) long, descending
    _timesteps: list[int]

    def __init__(self, num_train_steps: int, beta_schedule: str, beta_start: float | None,
                 beta_end: float | None, clip_sample: float | None) -> None:
        self.num_train_steps = num_train_steps
        self.beta_schedule = beta_schedule
        self.beta_start = beta_start
        self.beta_end = beta_end
        if clip_sample is not None and not clip_sample > 0:
            raise DmpcError(f"clip_sample must be positive or None, got {clip_sample}")
        self.clip_sample = clip_sample
        self.betas = make_betas(num_train_steps, beta_schedule, beta_start=beta_start, beta_end=beta_end)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)  # (K + 1,), [0] = 1
        self._abar: list[float] = self.alphas_cumprod.tolist()
        self._abar_cache: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}
        self._prev: dict[int, int] = {}

    def set_timesteps(self, steps: list[int]) -> None:
        """The descending steps a full reverse run visits (it ends at x_0 after the last)."""
        if not steps or any(not 1 <= k <= self.num_train_steps for k in steps) or steps != sorted(set(steps))[::-1]:
            raise DmpcError(f"timesteps must be distinct, descending and in 1..{self.num_train_steps}, got {steps}")
        self._timesteps = list(steps)
        self.timesteps = torch.tensor(steps, dtype=torch.long)
        self._prev = {k: (steps[i + 1] if i + 1 < len(steps) else 0) for i, k in enumerate(steps)}

    # -- sizes and timesteps -----------------------------------------------------------------
    @property
    def num_inference_steps(self) -> int:
        """Reverse steps in a full run (from noise)."""
        return len(self._timesteps)

    def prev_timestep(self, k: int) -> int:
        """The step the reverse update from ``k`` lands on (0 after the last one)."""
        try:
            return self._prev[int(k)]
        except KeyError:
            raise DmpcError(f"step {k} is not one of this scheduler's timesteps {self._timesteps}") from None

    def timesteps_from(self, m: int) -> list[int]:
        """The steps left to run after skipping the first ``m`` of the ``num_inference_steps``.

        ``m = 0`` is a full run; the largest allowed ``m`` is ``num_inference_steps - 1`` (one step
        left). The warm-start trajectory is noised to the first returned step.
        """
        n = self.num_inference_steps
        if not isinstance(m, int) or isinstance(m, bool) or not 0 <= m < n:
            raise DmpcError(f"skip_steps must be an integer in [0, {n - 1}] for {n} inference steps, got {m!r}")
        return self._timesteps[m:]

    # -- forward process ---------------------------------------------------------------------
    def _abar_on(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (device, dtype)
        if key not in self._abar_cache:
            self._abar_cache[key] = self.alphas_cumprod.to(device=device, dtype=dtype)
        return self._abar_cache[key]

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
        """x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) noise.  x0, noise: (B, ...); k: int or (B,) long."""
        if isinstance(k, torch.Tensor) and k.ndim > 0:
            if k.shape[0] != x0.shape[0]:
                raise DmpcError(f"add_noise: k has {k.shape[0]} entries for a batch of {x0.shape[0]}")
            if bool(((k < 0) | (k > self.num_train_steps)).any()):
                raise DmpcError(f"add_noise: steps must be in [0, {self.num_train_steps}]")
            abar = self._abar_on(x0.device, x0.dtype)[k.to(x0.device)].view(-1, *([1] * (x0.ndim - 1)))
            return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise
        ki = int(k)
        if not 0 <= ki <= self.num_train_steps:
            raise DmpcError(f"add_noise: step {ki} is outside [0, {self.num_train_steps}]")
        a = self._abar[ki]
        return math.sqrt(a) * x0 + math.sqrt(1.0 - a) * noise

    def posterior_coefficients(self, k: int) -> tuple[float, float, float]:
        """(c0, ck, var) of q(x_p | x_k, x_0) = N(c0 x_0 + ck x_k, var I), with p = prev_timestep(k)."""
        p = self.prev_timestep(k)
        a_k, a_p = self._abar[k], self._abar[p]
        alpha_kp = a_k / a_p  # abar_k / abar_p: the signal kept from p to k
        beta_kp = 1.0 - alpha_kp
        c0 = math.sqrt(a_p) * beta_kp / (1.0 - a_k)
        ck = math.sqrt(alpha_kp) * (1.0 - a_p) / (1.0 - a_k)
        var = beta_kp * (1.0 - a_p) / (1.0 - a_k)
        return c0, ck, var

    def posterior_variance(self, k: int) -> float:
        """Sigma_k: the variance of the true posterior q(x_prev | x_k, x_0), in normalized units.

        This is the covariance (times I) that reward guidance scales its gradient with. It is 0 for
        the last step of a run (landing on x_0), so guidance does nothing there.
        """
        return self.posterior_coefficients(k)[2]

    def sample_training_steps(self, batch: int, device: torch.device | str,
                              generator: torch.Generator | None = None) -> torch.Tensor:
        """(batch,) long, uniform over 1..K (the steps the model is trained on)."""
        return torch.randint(1, self.num_train_steps + 1, (batch,), device=device, generator=generator)

    def _clip(self, x0_pred: torch.Tensor) -> torch.Tensor:
        if self.clip_sample is None:
            return x0_pred
        return x0_pred.clamp(-self.clip_sample, self.clip_sample)

    @staticmethod
    def _noise_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        if generator is not None and generator.device.type != x.device.type:
            raise DmpcError(f"generator is on {generator.device} but the sample is on {x.device}")
        return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)

    def _check_step(self, k: int) -> int:
        k = int(k)
        if k not in self._prev:
            raise DmpcError(f"step {k} is not one of this scheduler's timesteps {self._timesteps}")
        return k

    @abc.abstractmethod
    def step(self, x0_pred: torch.Tensor, k: int, x_k: torch.Tensor, generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """One reverse step from ``k`` to ``prev_timestep(k)``: (B, L, W) normalized x0_pred and x_k -> x.

        A step that adds noise (``adds_noise(k)``) adds ``noise`` when given (x_k's shape, N(0, I)), else
        draws it from ``generator``; the others ignore both."""

    def adds_noise(self, k: int) -> bool:
        """True when the reverse step from ``k`` draws noise (its variance is positive)."""
        return self._step_variance(self._check_step(k)) > 0.0

    def _step_variance(self, k: int) -> float:
        return self.posterior_variance(k)

    def _noise(self, x_k: torch.Tensor, generator: torch.Generator | None, noise: torch.Tensor | None) -> torch.Tensor:
        if noise is None:
            return self._noise_like(x_k, generator)
        if noise.shape != x_k.shape:
            raise DmpcError(f"noise must be shaped like x_k {tuple(x_k.shape)}, got {tuple(noise.shape)}")
        return noise

    @abc.abstractmethod
    def to_config(self) -> dict[str, Any]:
        """JSON-serializable constructor arguments plus the class name (see ``scheduler_from_config``)."""


class DDPMScheduler(Scheduler):
    """Ancestral DDPM sampling over all K steps: x_{k-1} ~ q(x_{k-1} | x_k, x0_pred).

    ``timesteps`` = [K, K-1, ..., 1]; each step draws fresh noise with variance Sigma_k =
    ``posterior_variance(k)`` (the "fixed small" choice), which is 0 at k = 1.
    """

    def __init__(self, num_steps: int = 10, beta_schedule: str = "cosine", *, beta_start: float | None = None,
                 beta_end: float | None = None, clip_sample: float | None = None) -> None:
        super().__init__(num_steps, beta_schedule, beta_start, beta_end, clip_sample)
        self.set_timesteps(list(range(num_steps, 0, -1)))

    def step(self, x0_pred: torch.Tensor, k: int, x_k: torch.Tensor, generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """One reverse step k -> k-1.  x0_pred, x_k: (B, L, D) normalized -> x_{k-1}: (B, L, D)."""
        k = self._check_step(k)
        c0, ck, var = self.posterior_coefficients(k)
        mean = c0 * self._clip(x0_pred) + ck * x_k
        if var <= 0.0:
            return mean
        return mean + math.sqrt(var) * self._noise(x_k, generator, noise)

    def to_config(self) -> dict[str, Any]:
        return {"class": "DDPMScheduler", "num_steps": self.num_train_steps, "beta_schedule": self.beta_schedule,
                "beta_start": self.beta_start, "beta_end": self.beta_end, "clip_sample": self.clip_sample}

    def __repr__(self) -> str:
        return f"DDPMScheduler(num_steps={self.num_train_steps}, beta_schedule='{self.beta_schedule}')"


class DDIMScheduler(Scheduler):
    """DDIM over a strided subset of the K training steps (deterministic when ``eta = 0``).

    ``timesteps`` = round(linspace(K, 0, n + 1))[:-1] ("trailing" spacing, so the run starts at
    pure noise k = K); e.g. K = 10, n = 3 -> [10, 7, 3]. The update from k to p = prev_timestep(k):

        eps_hat = (x_k - sqrt(abar_k) x0_pred) / sqrt(1 - abar_k)
        sigma^2 = eta^2 * posterior_variance(k)
        x_p     = sqrt(abar_p) x0_pred + sqrt(1 - abar_p - sigma^2) eps_hat + sigma z

    With eta = 1 and n = K this is exactly the DDPM step.
    """

    def __init__(self, num_train_steps: int = 10, num_inference_steps: int | None = None, eta: float = 0.0,
                 beta_schedule: str = "cosine", *, beta_start: float | None = None, beta_end: float | None = None,
                 clip_sample: float | None = None) -> None:
        super().__init__(num_train_steps, beta_schedule, beta_start, beta_end, clip_sample)
        n = num_train_steps if num_inference_steps is None else num_inference_steps
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= num_train_steps:
            raise DmpcError(f"num_inference_steps must be an integer in [1, {num_train_steps}], got {n!r}")
        if not (math.isfinite(eta) and eta >= 0.0):
            raise DmpcError(f"eta must be a finite number >= 0, got {eta}")
        self.eta = float(eta)
        ratio = num_train_steps / n
        self.set_timesteps([int(math.floor(num_train_steps - i * ratio + 0.5)) for i in range(n)])

    def step(self, x0_pred: torch.Tensor, k: int, x_k: torch.Tensor, generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """One reverse step k -> prev_timestep(k).  x0_pred, x_k: (B, L, D) normalized."""
        k = self._check_step(k)
        p = self._prev[k]
        a_k, a_p = self._abar[k], self._abar[p]
        x0 = self._clip(x0_pred)
        eps = (x_k - math.sqrt(a_k) * x0) / math.sqrt(1.0 - a_k)
        var = self._step_variance(k)
        out = math.sqrt(a_p) * x0 + math.sqrt(max(1.0 - a_p - var, 0.0)) * eps
        if var <= 0.0:
            return out
        return out + math.sqrt(var) * self._noise(x_k, generator, noise)

    def _step_variance(self, k: int) -> float:
        return self.eta**2 * self.posterior_variance(k)

    def to_config(self) -> dict[str, Any]:
        return {"class": "DDIMScheduler", "num_train_steps": self.num_train_steps,
                "num_inference_steps": self.num_inference_steps, "eta": self.eta,
                "beta_schedule": self.beta_schedule, "beta_start": self.beta_start, "beta_end": self.beta_end,
                "clip_sample": self.clip_sample}

    def __repr__(self) -> str:
        return (f"DDIMScheduler(num_train_steps={self.num_train_steps}, "
                f"num_inference_steps={self.num_inference_steps}, eta={self.eta}, "
                f"beta_schedule='{self.beta_schedule}')")


SCHEDULERS: dict[str, type[Scheduler]] = {"DDPMScheduler": DDPMScheduler, "DDIMScheduler": DDIMScheduler}


def scheduler_from_config(config: dict[str, Any]) -> Scheduler:
    """Rebuild a scheduler from ``to_config()`` output."""
    cfg = dict(config)
    name = cfg.pop("class", None)
    if name not in SCHEDULERS:
        raise unknown("scheduler", str(name), SCHEDULERS)
    try:
        return SCHEDULERS[name](**cfg)
    except TypeError as exc:
        raise DmpcError(f"malformed {name} config: {exc}") from None
