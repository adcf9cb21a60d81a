from __future__ import annotations

from fastapi import APIRouter

from services.common.app import InferenceExecutor, Metrics, add_model_route, create_app
from services.common.settings import StackSettings
from services.perception.protocol import ScenePointsRequest, SegmentRequest
from services.perception.serving import PerceptionServing


def make_app(settings: StackSettings):
    serving = PerceptionServing(settings)
    metrics = Metrics("perception")
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    add_model_route(router, "/segment", SegmentRequest, serving.segment, settings=settings,
                    metrics=metrics, executor=executor, stage="segment", tags=["perception"])
    add_model_route(router, "/scene_points", ScenePointsRequest, serving.scene_points, settings=settings,
                    metrics=metrics, executor=executor, stage="scene_points", tags=["perception"])

    async def ready():
        return True, {"segmenter": settings.segmenter}

    return create_app("perception", settings, router, ready, metrics=metrics)
