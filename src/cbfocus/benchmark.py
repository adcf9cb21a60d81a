"""The benchmark's vocabulary, for every layer from the skills up to the results table: the
paper's five composition families, its published scores, the scenes held out of every
family's average, and the named scene variations and layouts. Plain data, no simulator."""

from __future__ import annotations

# the families of atomic skills and of the composition scenes, named as in the paper's tables
FAMILIES = ("cube_out_in", "sort_by_color", "blocks_stacking", "tools_usage", "obstacle_avoidance")

# the paper's composition success per family, per method (its results table)
PAPER_TABLE: dict[str, dict[str, float]] = {
    "scene_graph": {"cube_out_in": 0.78, "sort_by_color": 0.79, "blocks_stacking": 0.93, "tools_usage": 0.88,
                    "obstacle_avoidance": 0.90},
    "diffusion_policy": {"cube_out_in": 0.0, "sort_by_color": 0.04, "blocks_stacking": 0.47, "tools_usage": 0.0,
                         "obstacle_avoidance": 0.52},
    "dp3": {"cube_out_in": 0.27, "sort_by_color": 0.07, "blocks_stacking": 0.48, "tools_usage": 0.13,
            "obstacle_avoidance": 0.44},
}
# the scene-graph policy's row, the bar this project's policy is held to
PAPER_COMPOSITION: dict[str, float] = PAPER_TABLE["scene_graph"]

# composition scenes reported beside their family, not in its average: an obstacle shape no
# training scene has
HELD_OUT = ("CBF-ObstacleAvoidanceBricks-v1",)

# named scene variations (cbfocus.sim.tasks.base.SceneVariation.named): each scene's own default,
# none, or the compositions' variation with 4-6 distractors
VARIATIONS = ("scene", "plain", "clutter")
# where an atomic tool scene draws its cube (cbfocus.sim.tasks.tools): as in its training scene, or
# where its family's composition scene puts it
LAYOUTS = ("training", "composition")
