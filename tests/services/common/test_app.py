"""The shared service shell's request middleware, on a real ASGI app (in process)."""

import asyncio

import httpx
from fastapi import APIRouter

from services.common.app import Metrics, create_app
from services.common.settings import StackSettings


def app_with(router: APIRouter, **settings):
    async def ready():
        return True, {}

    metrics = Metrics("unit")
    return create_app("unit", StackSettings(**settings), router, ready, metrics=metrics), metrics


def call(app, method, path, **kw):
    async def go():
        # raise_app_exceptions=False: see what a client sees, as through uvicorn
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://unit") as c:
            return await c.request(method, path, **kw)
    return asyncio.run(go())


def test_request_id_errors_metrics_and_auth():
    router = APIRouter()

    @router.get("/boom")
    async def boom():
        raise RuntimeError("a bug, not bad input")

    @router.get("/fine")
    async def fine():
        return {"ok": True}

    app, metrics = app_with(router)
    r = call(app, "GET", "/fine", headers={"X-Request-ID": "abc123"})
    assert r.status_code == 200 and r.headers["X-Request-ID"] == "abc123"
    r = call(app, "GET", "/boom")
    assert r.status_code == 500 and r.json()["error"] == "internal error"
    assert r.json()["request_id"] == r.headers["X-Request-ID"] and len(r.headers["X-Request-ID"]) == 16
    r = call(app, "GET", "/nowhere")
    assert r.status_code == 404 and "X-Request-ID" in r.headers
    counted = {(s.labels["route"], s.labels["status"]): s.value for m in metrics.requests.collect()
               for s in m.samples if s.name.endswith("_total")}
    assert counted[("/fine", "200")] == 1 and counted[("/boom", "500")] == 1 and counted[("unmatched", "404")] == 1

    app, _ = app_with(router, auth_token="s3cret")
    assert call(app, "GET", "/fine").status_code == 401
    r = call(app, "GET", "/fine", headers={"Authorization": "Bearer s3cret"})
    assert r.status_code == 200 and "X-Request-ID" in r.headers
    assert call(app, "GET", "/healthz").status_code == 200
