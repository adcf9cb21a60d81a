"""The whole scene's points, with no segmentation: the observation of a ``points`` policy type
(DP3). Every camera's valid pixels are lifted to world points, cropped to the workspace box and
farthest-point sampled, so nothing in it depends on knowing which pixel is which object."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cbfocus.perception.camera import Camera, depth_to_points
from cbfocus.perception.fps import farthest_point_sample

# before farthest point sampling, a cloud larger than this many times the count asked for is
# thinned by a seeded random subset: FPS costs a pass over the cloud per sampled point, and at
# this ratio its choice is still spread over the whole crop
FPS_POOL = 8


class EmptyWorkspace(ValueError):
    """No point of the observation lies in the workspace box."""


def crop(points: np.ndarray, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """The points (N, 3) inside the box [lo, hi] (bounds included)."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    keep = np.all((pts >= np.asarray(lo, np.float32)) & (pts <= np.asarray(hi, np.float32)), axis=1)
    return pts[keep]


def workspace_cloud(depths: Sequence[np.ndarray], cameras: Sequence[Camera], lo: Sequence[float],
                    hi: Sequence[float]) -> np.ndarray:
    """Every camera's valid depth pixels as world points (M, 3), those inside [lo, hi]."""
    if len(depths) != len(cameras) or not depths:
        raise ValueError(f"{len(depths)} depth images for {len(cameras)} cameras")
    cloud = np.concatenate([crop(depth_to_points(d, c), lo, hi) for d, c in zip(depths, cameras)])
    if len(cloud) == 0:
        raise EmptyWorkspace(f"no point of the observation lies in the workspace {tuple(lo)}..{tuple(hi)} "
                             "(is the camera looking at the table?)")
    return cloud


def sample_cloud(cloud: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points of a cropped cloud by farthest point sampling (after a seeded thinning of a
    cloud over :data:`FPS_POOL` times ``n``)."""
    if len(cloud) > FPS_POOL * n:
        rng = np.random.default_rng(seed)
        cloud = cloud[np.sort(rng.choice(len(cloud), FPS_POOL * n, replace=False))]
    return farthest_point_sample(cloud, n, seed)


def scene_points(depths: Sequence[np.ndarray], cameras: Sequence[Camera], lo: Sequence[float],
                 hi: Sequence[float], n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 world points of the cameras' depth images inside [lo, hi]; the same
    frames, bounds and seed give the same points."""
    return sample_cloud(workspace_cloud(depths, cameras, lo, hi), n, seed)
