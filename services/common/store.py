"""Redis access that degrades instead of failing: on a connection error the cache is
bypassed (reads miss, writes are dropped) and a reconnect is tried every few seconds."""

from __future__ import annotations

import time

import redis.asyncio as aioredis
from redis.exceptions import RedisError

RETRY_AFTER_S = 2.0


class RedisStore:
    def __init__(self, url: str, timeout_s: float = 0.25) -> None:
        self.url = url
        self.client = aioredis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self._down_until = 0.0
        self.last_error: str | None = None

    @property
    def degraded(self) -> bool:
        return self.last_error is not None

    def _skip(self) -> bool:
        return self.degraded and time.monotonic() < self._down_until

    def _fail(self, exc: Exception) -> None:
        self.last_error = f"{type(exc).__name__}: {exc}"
        self._down_until = time.monotonic() + RETRY_AFTER_S

    def _ok(self) -> None:
        self.last_error = None

    async def get(self, key: str) -> bytes | None:
        if self._skip():
            return None
        try:
            v = await self.client.get(key)
            self._ok()
            return v
        except (RedisError, OSError) as exc:
            self._fail(exc)
            return None

    async def set(self, key: str, value: bytes, ttl_s: int) -> bool:
        if self._skip():
            return False
        try:
            await self.client.set(key, value, ex=ttl_s)
            self._ok()
            return True
        except (RedisError, OSError) as exc:
            self._fail(exc)
            return False

    async def ping(self) -> bool:
        try:
            await self.client.ping()
            self._ok()
            return True
        except (RedisError, OSError) as exc:
            self._fail(exc)
            return False

    async def close(self) -> None:
        try:
            await self.client.aclose()
        except (RedisError, OSError):
            pass
