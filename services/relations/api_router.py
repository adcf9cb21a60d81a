from __future__ import annotations

from fastapi import APIRouter, Request

from services.common.app import InferenceExecutor, Metrics, create_app
from services.common.protocol import body_schema, encode, parse, read_body
from services.common.settings import StackSettings
from services.relations.protocol import RelationsRequest
from services.relations.serving import RelationsServing


def make_app(settings: StackSettings):
    serving = RelationsServing(settings)
    metrics = Metrics("relations")
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    @router.post("/relations", openapi_extra=body_schema(RelationsRequest), tags=["relations"])
    async def relations(request: Request):
        req = parse(RelationsRequest, await read_body(request, settings.max_body_bytes, settings.max_array_elements))
        timings: dict[str, float] = {}
        with metrics.time_stage("relations", timings):
            resp = await executor.run(serving.relations, req)
        resp.timing_ms = timings
        return encode(resp, request)

    async def ready():
        return True, {"backend": serving.backend.name}

    return create_app("relations", settings, router, ready, metrics=metrics)
