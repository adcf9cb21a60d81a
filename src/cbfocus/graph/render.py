"""Pictures of a scene graph: drawn over the RGB frame, and a top-down plot. PNG bytes."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from cbfocus.graph.scene_graph import Role, SceneGraph
from cbfocus.perception.camera import Camera, project_points

ROLE_COLORS = {  # RGB
    Role.GRIPPER: (255, 255, 255),
    Role.OBJECT: (255, 200, 0),
    Role.TARGET: (0, 220, 120),
    Role.TOOL: (80, 160, 255),
    Role.OBSTACLE: (255, 60, 60),
}


NAMED_COLORS = {"red": (230, 40, 40), "green": (40, 200, 60), "blue": (50, 90, 240), "yellow": (240, 220, 40),
                "purple": (160, 60, 220), "orange": (250, 140, 30), "pink": (250, 120, 190), "cyan": (40, 220, 230),
                "white": (235, 235, 235), "black": (60, 60, 60)}


def _node_color(i: int, node) -> tuple[int, int, int]:
    """Grey for the gripper, the colour a node's name says ("red cube"), else a golden-ratio hue."""
    if node.role == Role.GRIPPER:
        return (200, 200, 200)
    name = node.name
    for word in name.lower().replace("_", " ").split():
        if word in NAMED_COLORS:
            return NAMED_COLORS[word]
    r, g, b = colorsys.hsv_to_rgb((i * 0.618) % 1.0, 0.8, 1.0)
    return int(r * 255), int(g * 255), int(b * 255)


def _label(img: np.ndarray, text: str, at: tuple[int, int], color, scale: float = 0.45) -> None:
    """Text with a dark outline, kept inside the image."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), _ = cv2.getTextSize(text, font, scale, 1)
    x = int(min(max(at[0], 2), img.shape[1] - w - 2))
    y = int(min(max(at[1], h + 2), img.shape[0] - 2))
    cv2.putText(img, text, (x, y), font, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), font, scale, color, 1, cv2.LINE_AA)


def _png(img_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def overlay_image(graph: SceneGraph, rgb: np.ndarray, camera: Camera,
                  masks: dict[str, np.ndarray] | None = None, scale: int = 4) -> np.ndarray:
    """RGB image (upscaled by ``scale``) with tinted masks, node labels and relation arrows."""
    base = np.ascontiguousarray(np.asarray(rgb)[..., :3], dtype=np.uint8)
    h, w = base.shape[:2]
    img = cv2.resize(base, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST).astype(np.float32)
    for i, node in enumerate(graph.nodes):
        m = (masks or {}).get(node.name)
        if m is not None and np.asarray(m).any():
            big = cv2.resize(np.asarray(m, np.uint8), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST) > 0
            img[big] = 0.45 * img[big] + 0.55 * np.array(_node_color(i, node), np.float32)
    img = img.clip(0, 255).astype(np.uint8)
    centres = {}
    for node in graph.nodes:
        uv = project_points(node.centroid[None], camera)[0] * scale
        centres[node.name] = (int(round(uv[0])), int(round(uv[1])))
    for e in graph.edges:
        a, b = centres[e.src], centres[e.dst]
        cv2.arrowedLine(img, a, b, (255, 255, 0), 2, tipLength=0.08)
        _label(img, e.relation.value, ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2), (255, 255, 0), 0.4)
    for node in graph.nodes:
        c = centres[node.name]
        col = ROLE_COLORS[node.role]
        cv2.circle(img, c, 5, col, -1)
        _label(img, f"{node.name} [{node.role.value}]", (c[0] + 6, c[1] - 6), col)
    _label(img, (graph.meta.sub_goal or "scene graph")[:60], (6, 16), (255, 255, 255))
    return img


def topdown_image(graph: SceneGraph, size: int = 512, extent: float | None = None) -> np.ndarray:
    """Top-down (x right, y up) plot of the node clouds, centroids, roles and edges."""
    img = np.full((size, size, 3), 30, np.uint8)
    allp = np.concatenate([n.points for n in graph.nodes]) if graph.nodes else np.zeros((1, 3), np.float32)
    centre = (allp[:, :2].min(0) + allp[:, :2].max(0)) / 2
    ext = extent or max(float(np.max(allp[:, :2].max(0) - allp[:, :2].min(0))) * 1.3, 0.1)
    pad = 30

    def px(xy: np.ndarray) -> tuple[int, int]:
        u = (xy[0] - centre[0]) / ext * (size - 2 * pad) + size / 2
        v = size / 2 - (xy[1] - centre[1]) / ext * (size - 2 * pad)
        return int(round(u)), int(round(v))

    for i, node in enumerate(graph.nodes):
        col = _node_color(i, node)
        for p in node.points:
            cv2.circle(img, px(p), 2, col, -1)
    cents = {n.name: px(n.centroid) for n in graph.nodes}
    for e in graph.edges:
        a, b = cents[e.src], cents[e.dst]
        cv2.arrowedLine(img, a, b, (255, 255, 0), 1, tipLength=0.06)
        _label(img, e.relation.value, ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2 + 12), (255, 255, 0), 0.4)
    for node in graph.nodes:
        c = cents[node.name]
        cv2.circle(img, c, 5, ROLE_COLORS[node.role], -1)
        _label(img, f"{node.name} [{node.role.value}]", (c[0] + 7, c[1] - 7), ROLE_COLORS[node.role])
    bar = 0.1 / ext * (size - 2 * pad)
    cv2.line(img, (pad, size - 12), (pad + int(bar), size - 12), (255, 255, 255), 2)
    _label(img, "10 cm", (pad, size - 18), (255, 255, 255), 0.4)
    return img


def overlay_png(graph: SceneGraph, rgb: np.ndarray, camera: Camera, masks=None, scale: int = 4) -> bytes:
    return _png(overlay_image(graph, rgb, camera, masks, scale))


def topdown_png(graph: SceneGraph, size: int = 512) -> bytes:
    return _png(topdown_image(graph, size))
