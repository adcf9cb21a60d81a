from __future__ import annotations

from fastapi import APIRouter, Request

from services.common.app import InferenceExecutor, Metrics, create_app
from services.common.protocol import body_schema, encode, parse, read_body
from services.common.settings import StackSettings
from services.perception.protocol import SegmentRequest
from services.perception.serving import PerceptionServing


def make_app(settings: StackSettings):
    serving = PerceptionServing(settings)
    metrics = Metrics("perception")
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    @router.post("/segment", openapi_extra=body_schema(SegmentRequest), tags=["perception"])
    async def segment(request: Request):
        req = parse(SegmentRequest, await read_body(request, settings.max_body_bytes, settings.max_array_elements))
        timings: dict[str, float] = {}
        with metrics.time_stage("segment", timings):
            resp = await executor.run(serving.segment, req)
        resp.timing_ms = timings
        return encode(resp, request)

    async def ready():
        return True, {"segmenter": settings.segmenter}

    return create_app("perception", settings, router, ready, metrics=metrics)
