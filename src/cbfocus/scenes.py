"""Synthetic RGB-D scenes of axis-aligned boxes, ray-cast with numpy: for tests, benchmarks
and examples that need camera frames without a simulator.

World frame: z up, table plane z = 0 (segmentation id 1). Cameras use the OpenCV
convention, as everywhere in the project.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cbfocus.perception.camera import Camera

TABLE_ID = 1


def look_at_camera(eye, target=(0, 0, 0), size: int = 64, fov_deg: float = 60.0) -> Camera:
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0, 0, 1.0]))
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0, -1.0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    f = size / 2 / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    return Camera(K, T)


def render_boxes(camera: Camera, boxes, size: int = 64):
    """Ray-cast boxes ``(id, lo, hi, rgb)`` and the table: depth (m, 0 = no hit), ids, rgb."""
    K, T = camera.intrinsics, camera.cam2world
    v, u = np.mgrid[0:size, 0:size]
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d_world = d_cam @ T[:3, :3].T
    o = T[:3, 3]
    depth = np.full((size, size), np.inf)
    seg = np.zeros((size, size), np.int32)
    rgb = np.full((size, size, 3), 90, np.uint8)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -o[2] / d_world[..., 2]
    hit = (t_table > 0) & np.isfinite(t_table)
    depth[hit] = t_table[hit]
    seg[hit] = TABLE_ID
    rgb[hit] = (120, 120, 120)
    for bid, lo, hi, col in boxes:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d_world, (hi - o) / d_world
        tmin = np.nanmax(np.minimum(t1, t2), -1)
        tmax = np.nanmin(np.maximum(t1, t2), -1)
        h = (tmax >= tmin) & (tmin > 0) & (tmin < depth)
        depth[h] = tmin[h]
        seg[h] = bid
        rgb[h] = col
    depth[~np.isfinite(depth)] = 0.0  # d_cam has z = 1: the ray parameter is the camera depth
    return depth.astype(np.float32), seg, rgb


@dataclass
class BoxScene:
    """Named objects made of boxes; each object one segmentation id."""

    objects: dict[str, list[tuple[list[float], list[float]]]] = field(default_factory=dict)
    colors: dict[str, tuple[int, int, int]] = field(default_factory=dict)

    def add(self, name: str, lo, hi, color=(200, 200, 200)) -> "BoxScene":
        self.objects.setdefault(name, []).append((list(lo), list(hi)))
        self.colors[name] = tuple(color)
        return self

    def move(self, name: str, delta) -> None:
        d = np.asarray(delta, float)
        self.objects[name] = [((np.asarray(lo) + d).tolist(), (np.asarray(hi) + d).tolist()) for lo, hi in self.objects[name]]

    def id_to_name(self) -> dict[int, str]:
        return {TABLE_ID: "table", **{i + 2: n for i, n in enumerate(self.objects)}}

    def render(self, camera: Camera, size: int):
        ids = {n: i + 2 for i, n in enumerate(self.objects)}
        boxes = [(ids[n], lo, hi, self.colors[n]) for n, parts in self.objects.items() for lo, hi in parts]
        return render_boxes(camera, boxes, size)


def bin_scene() -> BoxScene:
    """The cube-out-and-in scene: a bin (floor + 4 walls), a red cube inside, a blue cube outside."""
    s = BoxScene()
    for lo, hi in [([-0.08, -0.08, 0.0], [0.08, 0.08, 0.005]), ([-0.08, -0.08, 0.0], [-0.07, 0.08, 0.05]),
                   ([0.07, -0.08, 0.0], [0.08, 0.08, 0.05]), ([-0.08, -0.08, 0.0], [0.08, -0.07, 0.05]),
                   ([-0.08, 0.07, 0.0], [0.08, 0.08, 0.05])]:
        s.add("bin", lo, hi, (140, 90, 40))
    s.add("red cube", [-0.02, -0.02, 0.005], [0.02, 0.02, 0.045], (220, 20, 20))
    s.add("blue cube", [0.15, 0.10, 0.0], [0.19, 0.14, 0.04], (20, 30, 220))
    return s


def default_cameras(size: int = 96) -> list[Camera]:
    return [look_at_camera([0.45, 0.05, 0.5], size=size), look_at_camera([-0.3, -0.35, 0.55], size=size)]


def observation(scene: BoxScene, cameras: list[Camera], size: int, tcp=(0.0, 0.0, 0.25), width: float = 0.08,
                closing: bool = False, robot_state: np.ndarray | None = None) -> dict:
    """An ``/act`` observation (wire-ready dict) of the scene."""
    frames = []
    for cam in cameras:
        d, seg, rgb = scene.render(cam, size)
        frames.append({"depth": d, "rgb": rgb, "segmentation": seg, "id_to_name": scene.id_to_name(),
                       "intrinsics": cam.intrinsics, "extrinsics": cam.cam2world})
    pose = np.eye(4)
    pose[:3, 3] = tcp
    return {"frames": frames, "robot_state": np.zeros(9, np.float32) if robot_state is None else robot_state,
            "gripper": {"tcp_pose": pose, "width": width, "closing": closing}}
