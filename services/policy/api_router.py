from __future__ import annotations

from fastapi import APIRouter, Request

from services.common.app import InferenceExecutor, Metrics, create_app
from services.common.protocol import body_schema, encode, parse, read_body
from services.common.settings import StackSettings
from services.policy.protocol import Metadata, PredictRequest
from services.policy.serving import PolicyServing


def make_app(settings: StackSettings):
    serving = PolicyServing(settings)
    metrics = Metrics("policy")
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    @router.post("/predict", openapi_extra=body_schema(PredictRequest), tags=["policy"])
    async def predict(request: Request):
        req = parse(PredictRequest, await read_body(request, settings.max_body_bytes, settings.max_array_elements))
        with metrics.time_stage("predict"):
            resp = await executor.run(serving.predict, req)
        return encode(resp, request)

    @router.get("/metadata", response_model=Metadata, tags=["policy"])
    async def metadata():
        return serving.metadata()

    async def ready():
        return True, {"checkpoint_id": serving.policy.checkpoint_id, "fresh": serving.fresh}

    return create_app("policy", settings, router, ready, metrics=metrics)
