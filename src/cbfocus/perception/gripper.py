"""Gripper points sampled on a parallel-jaw gripper model (Panda hand proportions) at the
end-effector pose, used when the hand links are not segmented."""

from __future__ import annotations

import numpy as np

# Panda hand, in the TCP frame (z along the approach direction, y across the fingers).
_PALM = (np.array([-0.01, -0.10, -0.065]), np.array([0.01, 0.10, -0.045]))
_FINGER = (np.array([-0.01, -0.0105, -0.045]), np.array([0.01, 0.0105, 0.0]))


def _box_surface(lo: np.ndarray, hi: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    p = rng.uniform(lo, hi, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    side = rng.integers(0, 2, size=n)
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def gripper_model_points(tcp_pose: np.ndarray, width: float, n: int = 100, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 world points on the palm and both fingers.

    ``tcp_pose``: 4x4 TCP-to-world transform; ``width``: finger opening in metres.
    """
    T = np.asarray(tcp_pose, dtype=np.float64).reshape(4, 4)
    rng = np.random.default_rng(seed)
    n_palm = n // 3
    n_f = (n - n_palm) // 2
    half = max(float(width), 0.0) / 2.0
    parts = [_box_surface(*_PALM, n_palm, rng)]
    for sign, count in ((1.0, n_f), (-1.0, n - n_palm - n_f)):
        lo, hi = _FINGER[0].copy(), _FINGER[1].copy()
        lo[1] += sign * (half + 0.0105)
        hi[1] += sign * (half + 0.0105)
        parts.append(_box_surface(lo, hi, count, rng))
    p = np.concatenate(parts)
    return (np.c_[p, np.ones(len(p))] @ T.T)[:, :3].astype(np.float32)
