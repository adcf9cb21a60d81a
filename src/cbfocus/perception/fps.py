"""Farthest point sampling, vectorized over the candidate points."""

from __future__ import annotations

import numpy as np


def farthest_point_sample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Return ``n`` points of ``points`` (M, 3) chosen by farthest point sampling.

    The first point is drawn with ``seed``, so the result is deterministic for a seed.
    With fewer than ``n`` points, all points are kept and the rest is padded by repeating
    them in order (``M`` must be > 0). Returns (n, 3) float32.

    Squared distances are float32 sums ``(dx² + dy²) + dz²`` in that order and ties go to the
    lowest index, so the choice is reproducible point for point (the stored data sets were
    sampled this way). Each of the ``n - 1`` steps is four numpy calls and an argmax over a
    (3, M) copy of the cloud: the loop's cost is mostly their call overhead.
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
    cloud = np.ascontiguousarray(pts.T)       # (3, M): one row per coordinate
    cols = pts[:, :, None]                    # (M, 3, 1): a point as a column, broadcast over the cloud
    sq = np.square(cloud - cols[c])
    dist = np.add.reduce(sq, axis=0)          # rows added in order: (dx² + dy²) + dz²
    d = np.empty_like(dist)
    sub, square, add, minimum = np.subtract, np.square, np.add.reduce, np.minimum
    for i in range(1, n):
        c = chosen[i] = dist.argmax()
        sub(cloud, cols[c], out=sq)
        square(sq, out=sq)
        add(sq, axis=0, out=d)
        minimum(dist, d, out=dist)
    return pts[chosen]
