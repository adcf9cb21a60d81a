from __future__ import annotations

from fastapi import APIRouter, Request

from cbfocus.policy.info import PolicyInfo
from services.common.app import InferenceExecutor, Metrics, add_model_route, create_app
from services.common.protocol import encode
from services.common.settings import StackSettings
from services.policy.protocol import PredictRequest
from services.policy.serving import PolicyServing


def make_app(settings: StackSettings):
    serving = PolicyServing(settings)
    metrics = Metrics("policy")
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    add_model_route(router, "/predict", PredictRequest, serving.predict, settings=settings, metrics=metrics,
                    executor=executor, stage="predict", tags=["policy"])

    @router.get("/metadata", response_model=PolicyInfo, tags=["policy"])
    async def metadata(request: Request):
        return encode(serving.metadata(), request)

    async def ready():
        return True, {"checkpoint_id": serving.policy.checkpoint_id, "fresh": serving.policy.untrained}

    return create_app("policy", settings, router, ready, metrics=metrics)
