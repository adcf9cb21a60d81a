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
    c = chosen[0] = rng.integers(m)
    # squared distances coordinate by coordinate, in place: no cancellation, few temporaries
    x, y, z = (np.ascontiguousarray(pts[:, k]) for k in range(3))
    dist = (x - x[c]) ** 2 + (y - y[c]) ** 2 + (z - z[c]) ** 2
    d, t = np.empty_like(dist), np.empty_like(dist)
    for i in range(1, n):
        c = chosen[i] = int(dist.argmax())
        np.subtract(x, x[c], out=d)
        d *= d
        np.subtract(y, y[c], out=t)
        t *= t
        d += t
        np.subtract(z, z[c], out=t)
        t *= t
        d += t
        np.minimum(dist, d, out=dist)
    return pts[chosen]
