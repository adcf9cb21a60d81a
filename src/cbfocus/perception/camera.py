"""Depth to world-frame points.

Conventions: intrinsics ``K`` are OpenCV's (x right, y down, z forward; pixel centres at
integer coordinates), extrinsics ``cam2world`` is the 4x4 pose of that OpenCV camera frame
in the world. Depth is either metres (float) or millimetres (integer dtypes). Pixels with
depth 0, NaN, inf, negative, or beyond ``far`` are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Camera:
    intrinsics: np.ndarray  # (3, 3)
    cam2world: np.ndarray   # (4, 4)
    far: float = 10.0       # metres; farther depth is invalid
    name: str = "camera"

    def __post_init__(self) -> None:
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64).reshape(3, 3)
        self.cam2world = np.asarray(self.cam2world, dtype=np.float64).reshape(4, 4)
        if not (np.isfinite(self.intrinsics).all() and np.isfinite(self.cam2world).all()):
            raise ValueError(f"camera {self.name!r}: intrinsics/extrinsics contain NaN or inf")
        if self.intrinsics[0, 0] <= 0 or self.intrinsics[1, 1] <= 0:
            raise ValueError(f"camera {self.name!r}: focal lengths must be positive")


def _depth_2d(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W) or (H, W, 1), got {depth.shape}")
    if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise ValueError(f"depth dtype {depth.dtype} is neither float metres nor integer millimetres")
    return depth


def _metres(values: np.ndarray) -> np.ndarray:
    if np.issubdtype(values.dtype, np.integer):
        return values.astype(np.float32) / 1000.0
    return values.astype(np.float32, copy=False)


def depth_in_metres(depth: np.ndarray) -> np.ndarray:
    return _metres(_depth_2d(depth))


def valid_depth(depth_m: np.ndarray, far: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0) & (depth_m <= far)


def depth_to_points(depth: np.ndarray, camera: Camera, mask: np.ndarray | None = None) -> np.ndarray:
    """World-frame points (N, 3) float32 of the valid pixels (inside ``mask`` if given), in
    row-major pixel order. With a mask, only its pixels are converted and checked."""
    d = _depth_2d(depth)
    if mask is None:
        m = _metres(d)
        v, u = np.nonzero(valid_depth(m, camera.far))
        z = m[v, u]
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise ValueError(f"mask shape {mask.shape} differs from depth shape {d.shape}")
        v, u = np.nonzero(mask)
        z = _metres(d[v, u])
        ok = valid_depth(z, camera.far)
        v, u, z = v[ok], u[ok], z[ok]
    z = z.astype(np.float64)
    K = camera.intrinsics
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    pc = np.stack([x, y, z, np.ones_like(z)], axis=1)
    return (pc @ camera.cam2world.T)[:, :3].astype(np.float32)


def fuse_points(depths: list[np.ndarray], cameras: list[Camera], masks: list[np.ndarray | None] | None = None) -> np.ndarray:
    """One world-frame cloud from several cameras."""
    if len(depths) != len(cameras):
        raise ValueError(f"{len(depths)} depth images for {len(cameras)} cameras")
    masks = masks if masks is not None else [None] * len(depths)
    parts = [depth_to_points(d, c, m) for d, c, m in zip(depths, cameras, masks)]
    return np.concatenate(parts, axis=0) if parts else np.zeros((0, 3), np.float32)


def project_points(points: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixel coordinates (N, 2) of world points, for drawing overlays."""
    w2c = np.linalg.inv(camera.cam2world)
    p = np.c_[np.asarray(points, np.float64), np.ones(len(points))] @ w2c.T
    z = np.where(np.abs(p[:, 2]) < 1e-9, 1e-9, p[:, 2])
    K = camera.intrinsics
    return np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
