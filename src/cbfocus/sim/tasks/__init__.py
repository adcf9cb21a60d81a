"""Registered ManiSkill tasks of the benchmark (``gymnasium.make("CBF-...-v1")``)."""

from cbfocus.sim.setup import prepare

prepare()

from cbfocus.sim.tasks.base import FocusTableEnv, SceneVariation  # noqa: E402
from cbfocus.sim.tasks.cube_bin import CubeBinEnv  # noqa: E402  (registers the envs)
from cbfocus.sim.tasks.sort_color import SortColorEnv  # noqa: E402
from cbfocus.sim.tasks.stacking import StackingEnv  # noqa: E402
from cbfocus.sim.tasks.tools import ToolsEnv  # noqa: E402

__all__ = ["CubeBinEnv", "FocusTableEnv", "SceneVariation", "SortColorEnv", "StackingEnv", "ToolsEnv"]
