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


def test_a_full_queue_refuses_before_the_body_is_read():
    """With every worker and queue slot taken, a model route answers 503 at once, even to a body
    it would have refused as malformed or oversized: the body is neither read nor decoded."""
    from pydantic import BaseModel

    from services.common.app import InferenceExecutor, add_model_route

    class Req(BaseModel):
        x: int

    router, settings = APIRouter(), StackSettings(max_body_mb=0.001)
    executor = InferenceExecutor(workers=1, queue=0)
    add_model_route(router, "/model", Req, lambda r: {"x": r.x}, settings=settings, metrics=Metrics("m"),
                    executor=executor, stage="model", tags=["unit"])
    app, _ = app_with(router, max_body_mb=0.001)
    h = {"Content-Type": "application/json"}
    assert call(app, "POST", "/model", content=b'{"x": 1}', headers=h).status_code == 200
    assert call(app, "POST", "/model", content=b"\xff" * 4096, headers=h).status_code == 413   # read: too big
    executor.inflight = executor.limit            # every slot taken
    for body in (b'{"x": 1}', b"\xff" * 4096, b"{not json"):
        r = call(app, "POST", "/model", content=body, headers=h)
        assert r.status_code == 503 and "queue is full" in r.json()["error"], r.text
