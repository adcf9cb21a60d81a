"""Where each atomic skill is trained and each composition is evaluated: the benchmark's index.

``TRAINING`` maps every atomic skill to its training scene (a plain table with only that
skill's objects); ``COMPOSITIONS`` maps every composition scene to its family. The object
names bound to each skill's slots, the sub-skill order and the instruction live on the env
classes (:class:`~cbfocus.sim.tasks.base.FocusTableEnv`).
"""

from __future__ import annotations

from cbfocus.planner.skills import SKILLS

TRAINING: dict[str, str] = {
    "take_out_of_bin": "CBF-TakeOutOfBin-v1",
    "put_into_bin": "CBF-PutIntoBin-v1",
    "place_apple_on_ellipse": "CBF-PlaceAppleOnEllipse-v1",
    "place_banana_on_ellipse": "CBF-PlaceBananaOnEllipse-v1",
    "place_cube_on_ellipse": "CBF-PlaceCubeOnEllipse-v1",
    "push_stack_to_center": "CBF-PushStackToCenter-v1",
    "lift_cube_to_center": "CBF-LiftCubeToCenter-v1",
    "stack_cube": "CBF-StackCube-v1",
    "pull_cube_with_tool": "CBF-PullCubeWithTool-v1",
    "push_cube_with_stick": "CBF-PushCubeWithStick-v1",
    "pull_around_obstacle_left": "CBF-PullAroundObstacleLeft-v1",
    "pull_around_obstacle_right": "CBF-PullAroundObstacleRight-v1",
    "push_past_obstacle": "CBF-PushPastObstacle-v1",
}
COMPOSITIONS: dict[str, str] = {
    "CBF-CubeOutAndIn-v1": "cube_out_in",
    "CBF-SortByColor-v1": "sort_by_color",
    "CBF-StackingGame-v1": "blocks_stacking",
    "CBF-ToolsUsage-v1": "tools_usage",
    "CBF-ObstacleAvoidance-v1": "obstacle_avoidance",
    "CBF-ObstacleAvoidanceBricks-v1": "obstacle_avoidance",   # held out: an obstacle shape no training scene has
}


def env_class(env_id: str):
    import cbfocus.sim.tasks  # noqa: F401  (registers the envs)
    from mani_skill.utils.registration import REGISTERED_ENVS

    return REGISTERED_ENVS[env_id].cls


def bindings(skill: str) -> dict[str, str]:
    """Slot -> object name of ``skill`` in its scenes."""
    return dict(env_class(TRAINING[skill]).bindings[skill])


def scenes(family: str | None = None) -> list[tuple[str, str, str]]:
    """(env id, kind, family) of every scene, ``kind`` being "training" or "composition"."""
    out = [(e, "training", SKILLS[s].family) for s, e in TRAINING.items()]
    out += [(e, "composition", f) for e, f in COMPOSITIONS.items()]
    return [r for r in out if family in (None, r[2])]
