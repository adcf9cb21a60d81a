from __future__ import annotations

from fastapi import APIRouter

from services.common.app import InferenceExecutor, Metrics, add_model_route, create_app
from services.common.settings import StackSettings
from services.relations.protocol import RelationsRequest
from services.relations.serving import RelationsServing


def make_app(settings: StackSettings):
    serving = RelationsServing(settings)
    metrics = Metrics("relations")
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    add_model_route(router, "/relations", RelationsRequest, serving.relations, settings=settings,
                    metrics=metrics, executor=executor, stage="relations", tags=["relations"])

    async def ready():
        return True, {"backend": serving.backend.name}

    return create_app("relations", settings, router, ready, metrics=metrics)
