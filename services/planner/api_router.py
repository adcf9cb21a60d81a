from __future__ import annotations

import asyncio

import httpx
from fastapi import APIRouter, Request

from services.common.app import Metrics, create_app
from services.common.protocol import body_schema, encode, parse, read_body
from services.common.settings import StackSettings
from services.planner.protocol import ActRequest, EpisodeRequest, EpisodeStatus, PlannerMetadata
from services.planner.downstream import SERVICES
from services.planner.serving import PlannerServing


READY_PROBE_S = 2.5
IN_PROCESS = "in process"   # a stage the planner runs itself (embedded mode, geometric relations)


def make_app(settings: StackSettings):
    metrics = Metrics("planner")
    serving = PlannerServing(settings, metrics)
    router = APIRouter()

    async def body(request: Request):
        return await read_body(request, settings.max_body_bytes, settings.max_array_elements)

    @router.post("/episodes", openapi_extra=body_schema(EpisodeRequest), tags=["planner"])
    async def episodes(request: Request):
        resp = await serving.create_episode(parse(EpisodeRequest, await body(request)), request.state.request_id)
        return encode(resp, request, status=201)

    @router.get("/episodes/{episode_id}", response_model=EpisodeStatus, tags=["planner"])
    async def status(episode_id: str, request: Request):
        return encode(await serving.status(episode_id), request)

    @router.get("/metadata", response_model=PlannerMetadata, tags=["planner"])
    async def metadata(request: Request):
        return encode(await serving.metadata(request.state.request_id), request)

    @router.post("/act", openapi_extra=body_schema(ActRequest), tags=["planner"])
    async def act(request: Request):
        serving.executor.refuse_if_full()
        req = parse(ActRequest, await body(request))
        return encode(await serving.act(req, request.state.request_id), request)

    # Readiness probes run concurrently, each allowed READY_PROBE_S: on a loaded machine a ready
    # dependency can take more than a second to answer, and the whole answer must still come
    # within the callers' timeouts (compose's healthcheck 3 s, the launcher 5 s).
    probe = httpx.AsyncClient(timeout=READY_PROBE_S, headers=serving.down.headers)

    async def probe_one(name: str) -> str:
        if serving.urls[name] == "embedded":
            return IN_PROCESS
        try:
            r = await probe.get(serving.urls[name] + "/readyz")
            return "ready" if r.status_code == 200 else f"status {r.status_code}"
        except Exception as exc:  # noqa: BLE001 - any failure means not ready
            return f"unreachable ({type(exc).__name__})"

    async def ready():
        redis_ok, *states = await asyncio.gather(serving.redis.ping(), *(probe_one(s) for s in SERVICES))
        deps = dict(zip(SERVICES, states))
        ok = all(v in ("ready", IN_PROCESS) for v in deps.values())
        return ok, {"dependencies": deps, "redis": "up" if redis_ok else "down", "degraded": not redis_ok}

    async def shutdown():
        await probe.aclose()
        await serving.close()

    return create_app("planner", settings, router, ready, shutdown=shutdown, metrics=metrics)
