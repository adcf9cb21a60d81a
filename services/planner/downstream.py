"""The planner's calls to the other services: msgpack, timeouts, bounded retries of
connection failures, request-id propagation. A service that cannot be reached gives a 503
naming it; a 4xx from a service is passed on with its message and field."""

from __future__ import annotations

import asyncio
from typing import Any

import httpx

from cbfocus import wire
from services.common.protocol import MSGPACK_TYPES, ServiceError
from services.common.settings import StackSettings

MSGPACK = MSGPACK_TYPES[0]


class Downstream:
    def __init__(self, settings: StackSettings) -> None:
        headers = {"Accept": MSGPACK}
        if settings.auth_token:
            headers["Authorization"] = f"Bearer {settings.auth_token}"
        self.client = httpx.AsyncClient(timeout=settings.request_timeout_s, headers=headers)
        self.urls = {s: settings.url(s) for s in ("perception", "relations", "graph", "policy")}
        self.retries = settings.retries

    async def call(self, service: str, method: str, path: str, body: Any = None, request_id: str | None = None) -> Any:
        url = self.urls[service] + path
        headers = {"X-Request-ID": request_id} if request_id else {}
        content = None
        if body is not None:
            content = wire.packb(body)
            headers["Content-Type"] = MSGPACK
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                r = await self.client.request(method, url, content=content, headers=headers)
            except (httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError, httpx.TimeoutException) as exc:
                last = exc
                await asyncio.sleep(0.05 * (2 ** attempt))
                continue
            if r.status_code >= 500:
                detail = _detail(r)
                if r.status_code == 503 and attempt < self.retries:
                    await asyncio.sleep(0.05 * (2 ** attempt))
                    continue
                raise ServiceError(503, f"{service} service failed ({r.status_code}): {detail.get('error')}")
            if r.status_code >= 400:
                d = _detail(r)
                raise ServiceError(r.status_code, f"{service}: {d.get('error')}", d.get("field"))
            return wire.unpackb(r.content) if r.headers.get("content-type", "").startswith(MSGPACK) else r.json()
        raise ServiceError(503, f"{service} service unavailable at {self.urls[service]}: {type(last).__name__}: {last}")

    async def close(self) -> None:
        await self.client.aclose()


def _detail(r: httpx.Response) -> dict:
    try:
        d = r.json()
        return d if isinstance(d, dict) else {"error": str(d)}
    except ValueError:
        return {"error": r.text[:200]}
