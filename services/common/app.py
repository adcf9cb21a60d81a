"""The shared FastAPI shell: request ids, auth, body limits, errors, metrics, health, and a
bounded executor that keeps model calls off the event loop."""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager, contextmanager
from functools import partial
from typing import Any, Awaitable, Callable

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.datastructures import Headers, MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.common.protocol import ServiceError, body_schema, encode, parse, read_body
from services.common.settings import StackSettings

log = logging.getLogger("cbfocus.services")
OPEN_PATHS = {"/healthz", "/readyz", "/metrics", "/docs", "/openapi.json", "/docs/oauth2-redirect", "/redoc"}
BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self, service: str) -> None:
        self.registry = CollectorRegistry()
        kw = dict(namespace="cbf", subsystem=service, registry=self.registry)
        self.requests = Counter("requests_total", "HTTP requests", ["route", "method", "status"], **kw)
        self.latency = Histogram("request_seconds", "HTTP request latency", ["route"], buckets=BUCKETS, **kw)
        self.stage = Histogram("stage_seconds", "Latency per stage", ["stage"], buckets=BUCKETS, **kw)
        self.cache = Counter("cache_total", "Cache lookups", ["cache", "result"], **kw)
        self.degraded = Gauge("degraded", "1 while running degraded (a dependency such as Redis is down)", **kw)

    @contextmanager
    def time_stage(self, stage: str, timings: dict[str, float] | None = None):
        t = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t
            self.stage.labels(stage).observe(dt)
            if timings is not None:  # a stage may run more than once per request (sub-goal changes)
                timings[stage] = round(timings.get(stage, 0.0) + dt * 1e3, 3)


class InferenceExecutor:
    """At most ``workers`` calls run at once, ``queue`` more may wait; beyond that: 503."""

    def __init__(self, workers: int, queue: int) -> None:
        self.pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="inference")
        self.limit = max(1, workers) + max(0, queue)
        self.inflight = 0

    def refuse_if_full(self) -> None:
        """503 at once when no call may wait: checked before a body is read and decoded, so a
        refused request costs the server next to nothing."""
        if self.inflight >= self.limit:
            raise ServiceError(503, "busy: the inference queue is full, retry later")

    async def run(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        self.refuse_if_full()
        self.inflight += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self.pool, partial(fn, *args, **kwargs))
        finally:
            self.inflight -= 1


def add_model_route(router: APIRouter, path: str, model, handler: Callable[[Any], Any], *, settings: StackSettings,
                    metrics: Metrics, executor: InferenceExecutor, stage: str, tags: list[str]) -> None:
    """POST ``path``: decode the body (JSON or msgpack), validate it as ``model``, run
    ``handler`` in the bounded executor, time it as ``stage``, encode as the client accepts."""

    @router.post(path, openapi_extra=body_schema(model), tags=tags, name=stage)
    async def route(request: Request):
        executor.refuse_if_full()
        req = parse(model, await read_body(request, settings.max_body_bytes, settings.max_array_elements))
        timings: dict[str, float] = {}
        with metrics.time_stage(stage, timings):
            resp = await executor.run(handler, req)
        if hasattr(resp, "timing_ms"):
            resp.timing_ms = {**resp.timing_ms, **timings}
        return encode(resp, request)


def _error(status: int, message: str, field: str | None, request: Request) -> JSONResponse:
    rid = getattr(request.state, "request_id", None)
    return JSONResponse({"error": message, "field": field, "request_id": rid}, status_code=status,
                        headers={"X-Request-ID": rid} if rid else None)


def create_app(service: str, settings: StackSettings, router: APIRouter,
               ready: Callable[[], Awaitable[tuple[bool, dict[str, Any]]]],
               startup: Callable[[], Awaitable[None]] | None = None,
               shutdown: Callable[[], Awaitable[None]] | None = None,
               metrics: Metrics | None = None) -> FastAPI:
    metrics = metrics or Metrics(service)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if startup is not None:
            await startup()
        yield
        if shutdown is not None:
            await shutdown()

    app = FastAPI(title=f"Compose by Focus: {service}", version="0.1.0", lifespan=lifespan)
    app.state.metrics = metrics
    app.state.settings = settings

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError):
        return _error(exc.status, exc.message, exc.field, request)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        err = exc.errors()[0] if exc.errors() else {}
        field = ".".join(str(p) for p in err.get("loc", ())) or "body"
        return _error(422, err.get("msg", "invalid request"), field, request)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        return _error(exc.status_code, str(exc.detail), None, request)

    @app.get("/healthz", tags=["health"])
    async def healthz(request: Request):
        return encode({"status": "alive", "service": service}, request)

    @app.get("/readyz", tags=["health"])
    async def readyz(request: Request):
        ok, detail = await ready()
        degraded = bool(detail.get("degraded"))
        metrics.degraded.set(1 if degraded else 0)
        status = "degraded" if ok and degraded else ("ready" if ok else "not ready")
        return encode({"status": status, "service": service, **detail}, request, status=200 if ok else 503)

    @app.get("/metrics", tags=["health"])
    async def metrics_endpoint():
        ok, detail = await ready()
        degraded = bool(detail.get("degraded"))
        metrics.degraded.set(1 if degraded else 0)
        body = generate_latest(metrics.registry).decode()
        body += f"# service {service} status {'degraded' if degraded else ('ready' if ok else 'not_ready')}\n"
        return PlainTextResponse(body, media_type=CONTENT_TYPE_LATEST)

    app.include_router(router)
    app.add_middleware(RequestContext, service=service, settings=settings, metrics=metrics)
    return app


class RequestContext:
    """Request id, bearer-token check, metrics and the access log, as plain ASGI middleware
    (Starlette's ``BaseHTTPMiddleware`` re-streams every response through a task and a
    memory stream, which costs a large part of a millisecond per request)."""

    def __init__(self, app, service: str, settings: StackSettings, metrics: Metrics) -> None:
        self.app, self.service, self.settings, self.metrics = app, service, settings, metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        rid = headers.get("x-request-id") or uuid.uuid4().hex[:16]
        scope.setdefault("state", {})["request_id"] = rid
        t = time.perf_counter()
        method, url_path = scope["method"], scope["path"]
        token = self.settings.auth_token
        if token and url_path not in OPEN_PATHS and not hmac.compare_digest(
                headers.get("authorization", "").encode(), f"Bearer {token}".encode()):   # constant time
            await _error(401, "missing or wrong bearer token", "Authorization", Request(scope))(scope, receive, send)
            self.metrics.requests.labels("unauthorized", method, "401").inc()   # not the raw path: no series a client can mint
            return
        status = {"code": 500, "started": False}

        async def send_with_id(message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                MutableHeaders(scope=message).append("X-Request-ID", rid)
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:  # noqa: BLE001 - the last line of defence; handlers cover known errors
            log.exception("request %s failed", rid)
            status["code"] = 500
            if not status["started"]:
                await _error(500, "internal error", None, Request(scope))(scope, receive, send)
        route = scope.get("route")
        path = getattr(route, "path", "unmatched")
        dt = time.perf_counter() - t
        self.metrics.requests.labels(path, method, str(status["code"])).inc()
        self.metrics.latency.labels(path).observe(dt)
        log.info("%s rid=%s %s %s -> %d %.1fms", self.service, rid, method, url_path, status["code"], dt * 1e3)


def configure_logging(level: str = "info") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # the planner logs its own calls by request id
