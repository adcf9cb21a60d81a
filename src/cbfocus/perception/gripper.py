"""Gripper points sampled on a parallel-jaw gripper model (Panda hand proportions) at the
end-effector pose, used when the hand links are not segmented."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# Panda hand, in the TCP frame (z along the approach direction, y across the fingers).
_PALM = (np.array([-0.01, -0.10, -0.065]), np.array([0.01, 0.10, -0.045]))
_FINGER = (np.array([-0.01, -0.0105, -0.045]), np.array([0.01, 0.0105, 0.0]))


@lru_cache(maxsize=16)
def _draws(n: int, seed: int) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
    """The random draws of the palm and the two fingers for ``n`` points and ``seed``, in the
    order they are taken from one generator: per box, (count, 3) uniforms, then the face's axis
    and side of each point. They do not depend on the pose or the width, so they are drawn once."""
    rng = np.random.default_rng(seed)
    n_palm = n // 3
    n_f = (n - n_palm) // 2
    out = []
    for count in (n_palm, n_f, n - n_palm - n_f):
        parts = (rng.random((count, 3)), rng.integers(0, 3, size=count), rng.integers(0, 2, size=count))
        for a in parts:
            a.flags.writeable = False
        out.append(parts)
    return tuple(out)


def _box_surface(lo: np.ndarray, hi: np.ndarray, draws: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    u, axis, side = draws
    p = lo + (hi - lo) * u    # what Generator.uniform(lo, hi) computes from the same draws
    p[np.arange(len(p)), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def gripper_model_points(tcp_pose: np.ndarray, width: float, n: int = 100, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 world points on the palm and both fingers.

    ``tcp_pose``: 4x4 TCP-to-world transform; ``width``: finger opening in metres.
    """
    T = np.asarray(tcp_pose, dtype=np.float64).reshape(4, 4)
    palm, left, right = _draws(int(n), int(seed))
    half = max(float(width), 0.0) / 2.0
    parts = [_box_surface(*_PALM, palm)]
    for sign, draws in ((1.0, left), (-1.0, right)):
        lo, hi = _FINGER[0].copy(), _FINGER[1].copy()
        lo[1] += sign * (half + 0.0105)
        hi[1] += sign * (half + 0.0105)
        parts.append(_box_surface(lo, hi, draws))
    p = np.concatenate(parts)
    return (np.c_[p, np.ones(len(p))] @ T.T)[:, :3].astype(np.float32)
