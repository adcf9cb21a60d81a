"""The planner's stages in its own process: the library's :class:`~cbfocus.runner.LocalStages`
over the segmenter and relation backend the services would use and one loaded policy (no HTTP,
no encoding). Its builder samples the checkpoint's points per node."""

from __future__ import annotations

from cbfocus.graph.builder import GraphBuilder
from cbfocus.runner import LocalStages
from services.common.model import load_policy
from services.common.settings import StackSettings
from services.common.backends import make_backend, make_builder


def embedded_stages(settings: StackSettings, detector) -> LocalStages:
    policy = load_policy(settings)
    seg = make_builder(settings).segmenter
    builder = GraphBuilder(seg, make_backend(settings), points_per_node=policy.cfg.points_per_node)
    policy.text_encoder  # noqa: B018 - load the text encoder now, not on the first request
    return LocalStages(builder, policy, detector)
