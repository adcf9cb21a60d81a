"""Registered ManiSkill tasks of the benchmark (``gymnasium.make("CBF-...-v1")``)."""

from cbfocus.sim.setup import prepare

prepare()

from cbfocus.sim.tasks.cube_bin import CubeBinEnv  # noqa: E402  (registers the envs)

__all__ = ["CubeBinEnv"]
