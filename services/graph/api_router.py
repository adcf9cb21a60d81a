from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from services.common.app import InferenceExecutor, Metrics, create_app
from services.common.protocol import ServiceError, body_schema, encode, parse, read_body
from services.common.settings import StackSettings
from services.graph.protocol import EncodeRequest, GraphRequest
from services.graph.serving import GraphServing


def make_app(settings: StackSettings):
    metrics = Metrics("graph")
    serving = GraphServing(settings, metrics)
    executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
    router = APIRouter()

    async def body(request: Request):
        return await read_body(request, settings.max_body_bytes, settings.max_array_elements)

    @router.post("/graphs", openapi_extra=body_schema(GraphRequest), tags=["graph"])
    async def post_graph(request: Request):
        req = parse(GraphRequest, await body(request))
        with metrics.time_stage("store"):
            _, resp = await serving.store(req, field="body")
        return encode(resp, request, status=201)

    @router.post("/encode", openapi_extra=body_schema(EncodeRequest), tags=["graph"])
    async def post_encode(request: Request):
        req = parse(EncodeRequest, await body(request))
        if (req.key is None) == (req.graph is None):
            raise ServiceError(422, "give exactly one of 'key' and 'graph'", "key")
        timings: dict[str, float] = {}
        with metrics.time_stage("store", timings):
            if req.graph is not None:
                g, stored = await serving.store(req.graph)
                key = stored.key
            else:
                key = req.key
                g = await serving.load(key)
        with metrics.time_stage("encode", timings):
            feat, cached = await serving.feature(g, key, executor.run)
        resp = serving.encode_response(key, g, feat, cached)
        resp.timing_ms = timings
        return encode(resp, request)

    @router.get("/graphs/{key}.png", tags=["graph"], response_class=Response)
    async def get_png(key: str):
        return Response(await serving.png(key), media_type="image/png")

    @router.get("/graphs/{key}", tags=["graph"])
    async def get_graph(key: str, request: Request):
        return encode((await serving.load(key)).to_dict(), request)

    async def ready():
        redis_ok = await serving.redis.ping()
        return True, {"checkpoint_id": serving.policy.checkpoint_id, "fresh": serving.policy.untrained,
                      "redis": "up" if redis_ok else "down", "degraded": not redis_ok}

    async def shutdown():
        await serving.redis.close()

    return create_app("graph", settings, router, ready, shutdown=shutdown, metrics=metrics)
