"""The benchmark's objects and the primitives they are built of: colours, cubes, flat ellipses,
boxes, the apple and the banana, the tools and the obstacles. The scenes place them
(:mod:`~cbfocus.sim.tasks.base` and the families' modules), and a scene's distractors copy them
(:mod:`~cbfocus.sim.tasks.lookalikes`)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import sapien

from mani_skill.utils.building import actors


# ---- primitives --------------------------------------------------------------------------------
CUBE_HALF = 0.02


def rgba(r: int, g: int, b: int) -> np.ndarray:
    return np.array([r, g, b, 255]) / 255


RED, GREEN, BLUE = rgba(220, 30, 30), rgba(30, 170, 60), rgba(30, 60, 220)
YELLOW, PURPLE, BROWN = rgba(235, 200, 30), rgba(140, 50, 200), rgba(140, 90, 40)


def paint(actor, color) -> None:
    """Set the base colour of every render part of ``actor`` (drops its texture)."""
    for obj in actor._objs:
        for comp in obj.components:
            if isinstance(comp, sapien.render.RenderBodyComponent):
                for shape in comp.render_shapes:
                    for part in shape.parts:
                        part.material.base_color_texture = None
                        part.material.set_base_color(list(color))


def disc_mesh() -> str:
    """A unit cylinder (radius 1, height 1, axis z) as an OBJ, scaled into ellipses."""
    from cbfocus.sim.setup import cache_dir

    path = Path(cache_dir()) / "meshes" / "unit_disc.obj"
    if not path.is_file():
        import trimesh

        path.parent.mkdir(parents=True, exist_ok=True)
        # a file of this call's own: workers that start together on a fresh cache each write a
        # whole file, and the last rename wins (the files are the same)
        fd, name = tempfile.mkstemp(prefix="unit_disc.", suffix=".tmp.obj", dir=path.parent)
        os.close(fd)
        trimesh.creation.cylinder(radius=1.0, height=1.0, sections=48).export(name)
        os.chmod(name, 0o644)   # mkstemp's file is the owner's only; the cache is shared
        Path(name).replace(path)
    return str(path)


def build_flat_ellipse(scene, name: str, color, a: float, b: float, thickness: float = 0.002):
    """A flat, visual-only ellipse on the table (semi-axes ``a`` along x, ``b`` along y)."""
    bld = scene.create_actor_builder()
    bld.add_visual_from_file(disc_mesh(), sapien.Pose([0, 0, thickness / 2]), scale=(a, b, thickness),
                             material=sapien.render.RenderMaterial(base_color=list(color)))
    bld.initial_pose = sapien.Pose([0, 0, 0])
    return bld.build_kinematic(name=name)


def build_boxes(scene, name: str, parts, color, initial_z: float = 1.0, kinematic: bool = False,
                density: float | None = None):
    """An actor of boxes ``(pose, half sizes)``, each with the same collision and visual shape."""
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=list(color))
    for pose, half in parts:
        if density is None:
            b.add_box_collision(pose, half)
        else:
            b.add_box_collision(pose, half, density=density)
        b.add_box_visual(pose, half, material=mat)
    b.initial_pose = sapien.Pose([0, 0, initial_z])
    return b.build_kinematic(name=name) if kinematic else b.build(name=name)


def cube(scene, name: str, color, half: float = CUBE_HALF):
    return actors.build_cube(scene, half, color=color, name=name, initial_pose=sapien.Pose(p=[0, 0, half + 1.0]))


# ---- sort by colour: the apple, the banana and the ellipses ------------------------------------
ELLIPSE_A, ELLIPSE_B = 0.06, 0.04
APPLE_R = 0.025
BANANA_R, BANANA_ARC, BANANA_SEGMENTS = 0.013, 0.08, 4   # capsule radius, arc radius, segments over 90 degrees
STEM = rgba(90, 60, 20)


def banana_points() -> np.ndarray:
    """Centre line of the banana in its own frame: the middle at the origin, tangent +x, bending to +y."""
    th = np.linspace(-np.pi / 4, np.pi / 4, BANANA_SEGMENTS + 1)
    return np.stack([BANANA_ARC * np.sin(th), BANANA_ARC * (1 - np.cos(th)), np.zeros_like(th)], 1)


def build_apple(scene):
    b = scene.create_actor_builder()
    b.add_sphere_collision(radius=APPLE_R)
    # a flat base (invisible, inside the sphere but for its bottom 1 mm), as real apples have:
    # a lone sphere would roll away after release, since PhysX has no rolling friction
    b.add_box_collision(sapien.Pose([0, 0, -APPLE_R + 0.003]), [0.01, 0.01, 0.003])
    b.add_sphere_visual(radius=APPLE_R, material=sapien.render.RenderMaterial(base_color=list(RED)))
    # the stem is visual only, so that it never props the hand open
    b.add_capsule_visual(sapien.Pose([0, 0, APPLE_R + 0.004], [0.7071068, 0, -0.7071068, 0]), radius=0.003,
                         half_length=0.005, material=sapien.render.RenderMaterial(base_color=list(STEM)))
    b.initial_pose = sapien.Pose([0, 0, APPLE_R + 1.0])
    return b.build(name="apple")


def build_banana(scene):
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=list(YELLOW))
    pts = banana_points()
    for p0, p1 in zip(pts[:-1], pts[1:]):
        mid, d = (p0 + p1) / 2, p1 - p0
        yaw = np.arctan2(d[1], d[0])
        pose = sapien.Pose(mid, [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])   # capsules lie along their x axis
        half = float(np.linalg.norm(d)) / 2
        b.add_capsule_collision(pose, radius=BANANA_R, half_length=half)
        b.add_capsule_visual(pose, radius=BANANA_R, half_length=half, material=mat)
    b.initial_pose = sapien.Pose([0, 0, BANANA_R + 1.0])
    return b.build(name="banana")


# ---- tools usage and obstacle avoidance: the tools and the blocks ------------------------------
TOOL_LEN, TOOL_HALF_W, TOOL_HALF_H = 0.2, 0.0125, 0.0125     # handle (and stick) length, half width, half height
HOOK_LEN = 0.07                                              # how far the hook sticks out sideways
OBSTACLE_HALF = (0.015, 0.04, 0.02)      # a block lying across the path
BRICK_HALF = 0.012                       # the held-out shape: three bricks in a row
# the blocks' colours: the pull obstacle charcoal, the push obstacle ivory, so that a segmenter
# told their names can tell the two apart in the composition scenes, which hold both; both grey
# enough to carry no colour word (cbfocus.perception.segment.color_name)
OBSTACLE_COLORS = {"pull_obstacle": rgba(60, 60, 65), "push_obstacle": rgba(225, 220, 205)}


def build_obstacle(scene, name: str, bricks: bool):
    """A loose block (it moves when hit, which the predicates check), or three bricks in a row."""
    if bricks:
        h = BRICK_HALF
        parts = [(sapien.Pose([0, y, h]), [h, h, h]) for y in (-OBSTACLE_HALF[1] + h, 0.0, OBSTACLE_HALF[1] - h)]
    else:
        parts = [(sapien.Pose([0, 0, OBSTACLE_HALF[2]]), list(OBSTACLE_HALF))]
    return build_boxes(scene, name, parts, OBSTACLE_COLORS[name], density=2000)


HANDLE = (sapien.Pose([TOOL_LEN / 2, 0, 0]), [TOOL_LEN / 2, TOOL_HALF_W, TOOL_HALF_H])
HOOK = (sapien.Pose([TOOL_LEN - TOOL_HALF_W, TOOL_HALF_W + HOOK_LEN / 2, 0]), [TOOL_HALF_W, HOOK_LEN / 2, TOOL_HALF_H])


def build_l_tool(scene, name: str, color):
    return build_boxes(scene, name, [HANDLE, HOOK], color, initial_z=TOOL_HALF_H + 1.0)


def build_stick(scene, name: str, color):
    return build_boxes(scene, name, [HANDLE], color, initial_z=TOOL_HALF_H + 1.0)
