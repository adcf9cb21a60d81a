"""Conditional 1D U-Net of Diffusion Policy (Chi et al.), with FiLM conditioning.

The conditioning of every residual block is ``Linear(Mish([step_emb, global_cond]))``. That
linear map splits into a part on the step embedding and a part on the global condition, so
:meth:`ConditionalUnet1D.project_global` computes the global part of every block once per
action chunk, :meth:`ConditionalUnet1D.step_film` the step part (a table over the training
timesteps, in the backends) and :meth:`ConditionalUnet1D.denoise_film` runs the network on
their sum. ``forward`` is the plain one-shot form used in training.

With ``cond_rank`` r the global condition first goes through one linear map to r entries, without
bias or activation, that every block's FiLM reads instead of the whole condition: a rank-r
factor of the same linear map, so everything above holds of its product (the caches, the split
by input) while a training step multiplies far fewer weights.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from cbfocus.config import UNetConfig


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, k: int, groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, k, padding=k // 2)
        self.norm = nn.GroupNorm(groups, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(self.norm(self.conv(x)))


class CondResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, step_dim: int, cond_dim: int, k: int, groups: int, scale: bool) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, k, groups)
        self.block2 = Conv1dBlock(c_out, c_out, k, groups)
        self.c_out, self.scale, self.step_dim = c_out, scale, step_dim
        self.film_dim = c_out * 2 if scale else c_out
        self.cond = nn.Linear(step_dim + cond_dim, self.film_dim)
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def project_step(self, step_feat: torch.Tensor) -> torch.Tensor:
        """The FiLM parameters' part on Mish(step_emb) (no bias: that is in the global part)."""
        return F.linear(step_feat, self.cond.weight[:, : self.step_dim])

    def project_global(self, g: torch.Tensor) -> torch.Tensor:
        return F.linear(g, self.cond.weight[:, self.step_dim:], self.cond.bias)

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, c_in, T) and this block's whole FiLM (B, film_dim) -> (B, c_out, T)."""
        out = self.block1(x)
        if self.scale:
            s, b = film[:, : self.c_out, None], film[:, self.c_out:, None]
            out = s * out + b
        else:
            out = out + film[:, :, None]
        return self.block2(out) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim: int, global_cond_dim: int, cfg: UNetConfig) -> None:
        super().__init__()
        dims = [input_dim, *cfg.down_dims]
        sd = cfg.diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(SinusoidalPosEmb(sd), nn.Linear(sd, sd * 4), nn.Mish(), nn.Linear(sd * 4, sd))
        k, g, sc = cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale
        pairs = list(zip(dims[:-1], dims[1:]))
        r = cfg.cond_rank
        # the shared low-rank factor of the global condition's FiLM map (None: full rank)
        self.cond_down = nn.Linear(global_cond_dim, r, bias=False) if r else None
        blk = lambda a, b: CondResBlock(a, b, sd, r or global_cond_dim, k, g, sc)  # noqa: E731
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([blk(a, b), blk(b, b),
                                             nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity()]))
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList([blk(mid, mid), blk(mid, mid)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):  # one upsample per downsample
            self.up.append(nn.ModuleList([blk(b * 2, a), blk(a, a), nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        start = cfg.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, input_dim, 1))
        # registration order, which is also the order ``denoise_film`` calls them in
        self.blocks: list[CondResBlock] = [m for m in self.modules() if isinstance(m, CondResBlock)]
        self.global_cond_dim = global_cond_dim

    @property
    def cache_dim(self) -> int:
        return sum(b.film_dim for b in self.blocks)

    def project_global(self, global_cond: torch.Tensor) -> torch.Tensor:
        """(B, G) -> (B, cache_dim): the global part of every block's FiLM, Mish applied first."""
        g = F.mish(global_cond)
        if self.cond_down is not None:
            g = self.cond_down(g)
        return torch.cat([b.project_global(g) for b in self.blocks], dim=-1)

    def global_columns(self, columns: list[tuple[int, int]]) -> torch.Tensor:
        """Every block's FiLM weight on the global-condition entries ``start:stop`` of each of
        ``columns``, stacked: (cache_dim, total width). Mish is elementwise and the projection
        linear, so :meth:`project_global` is the sum of such parts over a partition of the
        entries (plus :meth:`global_bias`). With ``cond_rank`` the weights are the product of the
        blocks' and the shared factor's."""
        if self.cond_down is None:
            return torch.cat([torch.cat([b.cond.weight[:, b.step_dim + a: b.step_dim + z] for a, z in columns], dim=1)
                              for b in self.blocks], dim=0)
        blocks = torch.cat([b.cond.weight[:, b.step_dim:] for b in self.blocks], dim=0)
        return blocks @ torch.cat([self.cond_down.weight[:, a:z] for a, z in columns], dim=1)

    def global_bias(self) -> torch.Tensor:
        return torch.cat([b.cond.bias for b in self.blocks])

    def step_film(self, timestep: torch.Tensor) -> torch.Tensor:
        """(B,) -> (B, cache_dim): the diffusion step's part of every block's FiLM. It depends on
        the timestep only, so backends tabulate it once for all training timesteps."""
        step = F.mish(self.step_encoder(timestep))
        return torch.cat([b.project_step(step) for b in self.blocks], dim=-1)

    def denoise(self, sample: torch.Tensor, timestep: torch.Tensor, cache: torch.Tensor) -> torch.Tensor:
        """sample (B, T, A), timestep (B,), cache from :meth:`project_global` -> (B, T, A)."""
        return self.denoise_film(sample, cache + self.step_film(timestep))

    def denoise_film(self, sample: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """sample (B, T, A) and every block's whole FiLM (B, cache_dim) -> (B, T, A)."""
        films = iter(film.split([b.film_dim for b in self.blocks], dim=1))  # in the order of self.blocks
        x = sample.transpose(1, 2)
        skips = []
        for r1, r2, ds in self.down:
            x = r1(x, next(films))
            x = r2(x, next(films))
            skips.append(x)
            x = ds(x)
        for r in self.mid:
            x = r(x, next(films))
        for r1, r2, us in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = r1(x, next(films))
            x = r2(x, next(films))
            x = us(x)
        return self.final(x).transpose(1, 2)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        if timestep.dim() == 0:
            timestep = timestep.expand(sample.shape[0])
        return self.denoise(sample, timestep, self.project_global(global_cond))
