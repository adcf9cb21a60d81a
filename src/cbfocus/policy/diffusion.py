"""Noise schedulers from diffusers (DDPM for training, DDPM or DDIM at inference).

Inference timesteps are spaced "trailing": sampling starts at the last training timestep
(``num_train_timesteps - 1``), where the pure noise it starts from belongs, e.g. t = [99, 49]
for DDIM-2 with 100 training timesteps. (diffusers' default "leading" spacing would run DDIM-2
at t = [50, 0] and DDIM-1 at t = [0], labelling pure noise as half or fully denoised.)
"""

from __future__ import annotations

import threading

from diffusers import DDIMScheduler, DDPMScheduler

from cbfocus.config import DiffusionConfig

SAMPLERS = ("ddpm", "ddim")
TIMESTEP_SPACING = "trailing"


def _scheduler_kwargs(cfg: DiffusionConfig) -> dict:
    return dict(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                clip_sample=cfg.clip_sample, prediction_type=cfg.prediction_type,
                timestep_spacing=TIMESTEP_SPACING)


def training_scheduler(cfg: DiffusionConfig) -> DDPMScheduler:
    return DDPMScheduler(**_scheduler_kwargs(cfg))


def inference_scheduler(cfg: DiffusionConfig, sampler: str, steps: int) -> DDPMScheduler | DDIMScheduler:
    """A ``sampler`` scheduler with its ``steps`` timesteps set: from ``num_train_timesteps - 1``
    down, strictly decreasing, all within the training timesteps (so within the backends'
    step FiLM table)."""
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; choose one of {SAMPLERS}")
    if not 1 <= steps <= cfg.num_train_timesteps:
        raise ValueError(f"steps must be in [1, {cfg.num_train_timesteps}], got {steps}")
    kw = _scheduler_kwargs(cfg)
    s = DDPMScheduler(**kw) if sampler == "ddpm" else DDIMScheduler(**kw, set_alpha_to_one=True)
    s.set_timesteps(int(steps))
    # diffusers' float "trailing" range adds a step at t = -1 for some counts (29, 31, 58, 62, 97
    # of 100), which would index the last row of the step FiLM table and of the noise schedule
    s.timesteps = s.timesteps[s.timesteps >= 0]
    return s


class SchedulerCache:
    """One scheduler per (sampler, steps), with its timesteps set once. A scheduler's
    ``step`` does not change it afterwards, so requests may share it."""

    def __init__(self, cfg: DiffusionConfig) -> None:
        self.cfg = cfg
        self._cache: dict[tuple[str, int], DDPMScheduler | DDIMScheduler] = {}
        self._lock = threading.Lock()

    def get(self, sampler: str, steps: int):
        key = (sampler, int(steps))
        with self._lock:
            s = self._cache.get(key)
            if s is None:
                s = self._cache[key] = inference_scheduler(self.cfg, sampler, int(steps))
            return s
