"""Scene helpers for tests: a look-at camera and a tiny ray-caster of boxes."""

import numpy as np


def look_at_camera(eye, target=(0, 0, 0), size=64, fov_deg=60.0):
    """An OpenCV-convention camera at ``eye`` looking at ``target`` (z up world)."""
    from cbfocus.perception.camera import Camera

    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0, 0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0, -1.0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    f = size / 2 / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    return Camera(K, T)


def render_boxes(camera, boxes, size=64):
    """Ray-cast axis-aligned boxes (and the table plane z=0): depth (m), seg ids, rgb.

    boxes: list of (id, lo, hi, rgb)."""
    K, T = camera.intrinsics, camera.cam2world
    v, u = np.mgrid[0:size, 0:size]
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d_world = d_cam @ T[:3, :3].T
    o = T[:3, 3]
    depth_t = np.full((size, size), np.inf)
    seg = np.zeros((size, size), np.int32)
    rgb = np.full((size, size, 3), 90, np.uint8)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -o[2] / d_world[..., 2]
    hit = (t_table > 0) & np.isfinite(t_table)
    depth_t[hit] = t_table[hit]
    seg[hit] = 1
    for bid, lo, hi, col in boxes:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d_world
            t2 = (hi - o) / d_world
        tmin = np.nanmax(np.minimum(t1, t2), -1)
        tmax = np.nanmin(np.maximum(t1, t2), -1)
        h = (tmax >= tmin) & (tmin > 0) & (tmin < depth_t)
        depth_t[h] = tmin[h]
        seg[h] = bid
        rgb[h] = col
    z = depth_t * 1.0  # d_cam has z = 1, so the ray parameter is the camera-frame depth
    z[~np.isfinite(z)] = 0.0
    seg[seg == 1] = 1
    rgb[seg == 1] = (120, 120, 120)
    return z.astype(np.float32), seg, rgb
