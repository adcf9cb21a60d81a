"""The library's backends that services build from the settings: the focus path (segmenter,
relations, point count) and the relation backend. The perception, relation and planner services
(its embedded mode) build theirs here, so that each reads the settings the same way."""

from __future__ import annotations

import logging

from cbfocus.graph.builder import GraphBuilder
from cbfocus.perception.factory import make_segmenter
from cbfocus.relations.base import RelationBackend
from cbfocus.relations.geometric import GeometricRelations
from services.common.settings import StackSettings

log = logging.getLogger("cbfocus.services")


def make_builder(s: StackSettings) -> GraphBuilder:
    if s.segmenter == "oracle":
        log.warning("CBF_SEGMENTER=oracle: object masks come from the simulator's segmentation ids, which no real "
                    "camera has; a robot needs CBF_SEGMENTER=learned (or color, onnx)")
    kw, paths = {}, s.model_paths()   # each confined to the model folders (CBF_MODEL_DIRS)
    if s.segmenter == "onnx":
        kw = {"encoder_path": paths.get("CBF_SAM_ENCODER", ""), "decoder_path": paths.get("CBF_SAM_DECODER", "")}
    elif s.segmenter == "learned":
        kw = {"checkpoint": paths["CBF_SEGMENTER_CHECKPOINT"]}
    return GraphBuilder(make_segmenter(s.segmenter, **kw), GeometricRelations(), points_per_node=s.points_per_node)


def make_backend(s: StackSettings) -> RelationBackend:
    if s.relations_backend == "vlm":
        from services.common.vlm import VLMRelations
        return VLMRelations(s.vlm_base_url or "", s.vlm_model or "", s.vlm_api_key, s.vlm_timeout_s, GeometricRelations())
    return GeometricRelations()
