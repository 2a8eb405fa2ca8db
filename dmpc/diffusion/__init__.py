"""Diffusion building blocks: schedulers, the normalizer, the denoiser interface and the x0 loss.

Who sees what: a scheduler never sees the model, the model never sees an environment or a reward;
:class:`dmpc.sampler.DiffusionSampler` is the one place they meet.
"""

from dmpc.diffusion.denoiser import Denoiser, DenoiserWrapper, MLPDenoiser, SinusoidalEmbedding
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDIMScheduler, DDPMScheduler, Scheduler, make_betas, scheduler_from_config
from dmpc.diffusion.training import fit, x0_loss

__all__ = [
    "DDIMScheduler",
    "DDPMScheduler",
    "Denoiser",
    "DenoiserWrapper",
    "MLPDenoiser",
    "Normalizer",
    "Scheduler",
    "SinusoidalEmbedding",
    "fit",
    "make_betas",
    "scheduler_from_config",
    "x0_loss",
]
