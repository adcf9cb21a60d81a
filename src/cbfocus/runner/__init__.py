"""The composition loop: an episode runner over a typed interface of stages.

Above the planner, graph and policy packages, which never import it; the planner service, the
benchmark's closed-loop evaluation, the synthetic task and the demo use it.
"""

from cbfocus.runner.episode import (ActOutcome, EpisodeRunner, EpisodeState, RunnerError, StepOrderError,
                                    SubGoalResult, history_window, new_episode)
from cbfocus.runner.stages import Encoded, LocalStages, Observation, PolicyInfo, PredictOptions, Stages

__all__ = ["ActOutcome", "Encoded", "EpisodeRunner", "EpisodeState", "LocalStages", "Observation", "PolicyInfo",
           "PredictOptions", "RunnerError", "Stages", "StepOrderError", "SubGoalResult", "history_window", "new_episode"]
