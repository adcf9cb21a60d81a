"""Noise schedulers from diffusers (DDPM for training, DDPM or DDIM at inference)."""

from __future__ import annotations

import threading

from diffusers import DDIMScheduler, DDPMScheduler

from cbfocus.config import DiffusionConfig

SAMPLERS = ("ddpm", "ddim")


def training_scheduler(cfg: DiffusionConfig) -> DDPMScheduler:
    return DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                         clip_sample=cfg.clip_sample, prediction_type=cfg.prediction_type)


class SchedulerCache:
    """One scheduler per (sampler, steps), with its timesteps set once. A scheduler's
    ``step`` does not change it afterwards, so requests may share it."""

    def __init__(self, cfg: DiffusionConfig) -> None:
        self.cfg = cfg
        self._cache: dict[tuple[str, int], DDPMScheduler | DDIMScheduler] = {}
        self._lock = threading.Lock()

    def get(self, sampler: str, steps: int):
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; choose one of {SAMPLERS}")
        if not 1 <= steps <= self.cfg.num_train_timesteps:
            raise ValueError(f"steps must be in [1, {self.cfg.num_train_timesteps}], got {steps}")
        key = (sampler, int(steps))
        with self._lock:
            s = self._cache.get(key)
            if s is None:
                c = self.cfg
                kw = dict(num_train_timesteps=c.num_train_timesteps, beta_schedule=c.beta_schedule,
                          clip_sample=c.clip_sample, prediction_type=c.prediction_type)
                s = DDPMScheduler(**kw) if sampler == "ddpm" else DDIMScheduler(**kw, set_alpha_to_one=True)
                s.set_timesteps(int(steps))
                self._cache[key] = s
            return s
