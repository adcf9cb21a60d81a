"""Redis access that degrades instead of failing: on a connection error the cache is
bypassed (reads miss, writes are dropped) and a reconnect is tried every few seconds. Every key
is under the deployment's namespace (``CBF_REDIS_NAMESPACE``, default ``cbf``): two deployments
may share one Redis without reading each other's episodes, graphs or features."""

from __future__ import annotations

import hashlib
import time

import redis.asyncio as aioredis
from redis.exceptions import RedisError

RETRY_AFTER_S = 2.0


def graph_key(episode_id: str, frame: int, sub_goal: str, digest: str) -> str:
    """Where a focused graph is kept in Redis: its episode, frame, sub-goal and content digest (the graph
    service writes it, the planner hands the key on)."""
    sg = hashlib.sha256(sub_goal.encode()).hexdigest()[:8]
    return f"{episode_id}:{frame}:{sg}:{digest[:16]}"


class RedisStore:
    def __init__(self, url: str, timeout_s: float = 0.25, namespace: str = "cbf") -> None:
        self.url, self.namespace = url, namespace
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

    async def _guard(self, op, default, skip: bool = True):
        """Run a Redis call; on failure mark the store down and return ``default``."""
        if skip and self._skip():
            return default
        try:
            v = await op()
            self._ok()
            return v
        except (RedisError, OSError) as exc:
            self._fail(exc)
            return default

    def key(self, name: str) -> str:
        """The Redis key of ``name`` in this deployment's namespace."""
        return f"{self.namespace}:{name}"

    async def get(self, key: str) -> bytes | None:
        return await self._guard(lambda: self.client.get(self.key(key)), None)

    async def set(self, key: str, value: bytes, ttl_s: int) -> bool:
        return bool(await self._guard(lambda: self.client.set(self.key(key), value, ex=ttl_s), False))

    async def set_many(self, items: list[tuple[str, bytes, int]]) -> bool:
        """``(key, value, ttl_s)`` writes in one round trip (not a transaction)."""
        async def op():
            async with self.client.pipeline(transaction=False) as pipe:
                for key, value, ttl_s in items:
                    pipe.set(self.key(key), value, ex=ttl_s)
                return all(await pipe.execute())
        return bool(await self._guard(op, False))

    async def ping(self) -> bool:
        return bool(await self._guard(self.client.ping, False, skip=False))

    async def close(self) -> None:
        try:
            await self.client.aclose()
        except (RedisError, OSError):
            pass
