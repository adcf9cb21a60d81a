"""Farthest point sampling, vectorized over the candidate points."""

from __future__ import annotations

import numpy as np


def farthest_point_sample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Return ``n`` points of ``points`` (M, 3) chosen by farthest point sampling.

    The first point is drawn with ``seed``, so the result is deterministic for a seed.
    With fewer than ``n`` points, all points are kept and the rest is padded by repeating
    them in order (``M`` must be > 0). Returns (n, 3) float32.
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    m = len(pts)
    if n <= 0:
        raise ValueError("n must be positive")
    if m == 0:
        raise ValueError("cannot sample points from an empty cloud")
    if m <= n:
        idx = np.resize(np.arange(m), n)
        return pts[idx]
    rng = np.random.default_rng(seed)
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = rng.integers(m)
    # |p - q|^2 = |p|^2 - 2 p.q + |q|^2: one matrix-vector product per pick (float64 against cancellation)
    p64 = pts.astype(np.float64)
    sq = np.einsum("ij,ij->i", p64, p64)
    dist = sq - 2.0 * (p64 @ p64[chosen[0]]) + sq[chosen[0]]
    tmp = np.empty_like(dist)
    for i in range(1, n):
        c = int(np.argmax(dist))
        chosen[i] = c
        np.matmul(p64, p64[c], out=tmp)
        tmp *= -2.0
        tmp += sq
        tmp += sq[c]
        np.minimum(dist, tmp, out=dist)
    return pts[chosen]
