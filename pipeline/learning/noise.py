"""The forward process. `noise_chunks` is the only place in the project that forms A^k."""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from pipeline.learning.learning_config import DiffusionConfig


def make_train_scheduler(cfg: DiffusionConfig | None = None) -> DDPMScheduler:
    cfg = cfg or DiffusionConfig()
    return DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                         prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample)


def make_inference_scheduler(cfg: DiffusionConfig | None = None) -> DDIMScheduler:
    cfg = cfg or DiffusionConfig()
    sched = DDIMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                          prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample,
                          set_alpha_to_one=True, steps_offset=0, timestep_spacing=cfg.timestep_spacing)
    sched.set_timesteps(cfg.num_inference_steps)
    return sched


def noise_chunks(scheduler: DDPMScheduler, clean: torch.Tensor, k: torch.Tensor,
                 noise: torch.Tensor) -> torch.Tensor:
    """A^k = sqrt(abar_k) A^0 + sqrt(1 - abar_k) eps for a batch of (normalized) chunks.

    clean: (B, H, D); k: (B,) integer steps in [0, K); noise: (B, H, D) standard normal.
    """
    if clean.shape != noise.shape or k.shape != clean.shape[:1]:
        raise ValueError(f"shape mismatch: clean {tuple(clean.shape)}, noise {tuple(noise.shape)}, "
                         f"k {tuple(k.shape)}")
    return scheduler.add_noise(clean, noise, k.long())
