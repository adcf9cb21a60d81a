"""The benchmark's own objects as distractors, under their own names.

A training scene holds only its skill's objects, so a segmenter trained on its frames sees the
banana only beside the yellow ellipse and the yellow tool only beside a cube: it can learn the
scene, not the object, and in a composition scene (every family's objects together) call the
banana a tool. :attr:`SceneVariation.lookalikes` turns some of a scene's random distractors into
copies of objects the scene lacks (an apple, a banana, a cube of a benchmark colour, a tool, an
ellipse, a block), named as the benchmark names them, so that the simulator's ids label them by
name. Only the segmenter's frames use them (:data:`cbfocus.sim.segframes.SEG_VARIATION`); a policy
never trains on such a scene. The bin is left out: it is the size of a training scene's workspace.
"""

from __future__ import annotations

import functools
from typing import Callable

from cbfocus.sim.tasks.shapes import (APPLE_R, BANANA_ARC, BANANA_R, BLUE, CUBE_HALF, ELLIPSE_A, ELLIPSE_B, GREEN,
                                      OBSTACLE_HALF, PURPLE, RED, TOOL_HALF_H, TOOL_LEN, YELLOW, build_apple,
                                      build_banana, build_flat_ellipse, build_l_tool, build_obstacle, build_stick, cube)

# name -> (build(scene, actor name), resting height of its origin, reach from its origin in the table plane)
_Builder = Callable[[object, str], object]


@functools.cache
def _table() -> dict[str, tuple[_Builder, float, float]]:
    def ellipse(color):
        return lambda scene, name: build_flat_ellipse(scene, name, color, ELLIPSE_A, ELLIPSE_B)

    def colored_cube(color):
        return lambda scene, name: cube(scene, name, color)

    table = {
        "apple": (lambda scene, name: build_apple(scene), APPLE_R, APPLE_R),
        "banana": (lambda scene, name: build_banana(scene), BANANA_R, BANANA_ARC),
        "red tool": (lambda scene, name: build_l_tool(scene, name, RED), TOOL_HALF_H, TOOL_LEN),
        "yellow tool": (lambda scene, name: build_stick(scene, name, YELLOW), TOOL_HALF_H, TOOL_LEN),
        "pull obstacle": (lambda scene, name: build_obstacle(scene, name, bricks=False), 0.0, OBSTACLE_HALF[1]),
        "push obstacle": (lambda scene, name: build_obstacle(scene, name, bricks=False), 0.0, OBSTACLE_HALF[1]),
    }
    for word, color in (("red", RED), ("green", GREEN), ("blue", BLUE), ("purple", PURPLE)):
        table[f"{word} cube"] = (colored_cube(color), CUBE_HALF, CUBE_HALF * 1.5)
    for word, color in (("red", RED), ("green", GREEN), ("yellow", YELLOW)):
        table[f"{word} ellipse"] = (ellipse(color), 0.0, ELLIPSE_A)
    return table


def lookalike_names() -> list[str]:
    """The objects a distractor may copy, sorted."""
    return sorted(_table())


def build_lookalike(scene, name: str):
    """A copy of the benchmark's ``name`` (one of :func:`lookalike_names`), named so that the
    simulator's ids label it ``name``; it carries its resting height and its reach for placing."""
    build, rest_z, reach = _table()[name]
    actor = build(scene, name.replace(" ", "_"))
    actor._cbf_rest_z = rest_z
    actor._cbf_reach = reach
    return actor
