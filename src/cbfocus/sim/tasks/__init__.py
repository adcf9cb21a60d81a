"""Registered ManiSkill tasks of the benchmark (``gymnasium.make("CBF-...-v1")``).

Importing points Vulkan at the CPU driver when it is unpacked (no subprocess, nothing
installed); preparing the driver is the explicit ``make sim-setup`` / ``python -m cbfocus.sim
setup`` step (see :mod:`cbfocus.sim.setup`).
"""

from cbfocus.sim.setup import prepare

prepare()   # before SAPIEN starts: environment variables only

from cbfocus.sim.tasks.base import FocusTableEnv, SceneVariation  # noqa: E402
from cbfocus.sim.tasks.cube_bin import CubeBinEnv  # noqa: E402  (registers the envs)
from cbfocus.sim.tasks.sort_color import SortColorEnv  # noqa: E402
from cbfocus.sim.tasks.stacking import StackingEnv  # noqa: E402
from cbfocus.sim.tasks.tools import ToolsEnv  # noqa: E402

__all__ = ["CubeBinEnv", "FocusTableEnv", "SceneVariation", "SortColorEnv", "StackingEnv", "ToolsEnv"]
