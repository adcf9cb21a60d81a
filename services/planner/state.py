"""Episode state in Redis (so planner replicas are interchangeable), with a process-memory
fallback while Redis is down. Every write bumps a version; a read takes the newer copy. The
state itself is the library's :class:`~cbfocus.runner.EpisodeState` (plan, sub-goal, history,
the node memory of hidden objects), so a planner restart loses nothing."""

from __future__ import annotations

from cbfocus import wire
from cbfocus.runner import EpisodeState
from services.common.store import RedisStore


class EpisodeStore:
    def __init__(self, redis: RedisStore, ttl_s: int) -> None:
        self.redis, self.ttl = redis, ttl_s
        self.memory: dict[str, bytes] = {}

    @staticmethod
    def _key(eid: str) -> str:
        return f"cbf:episode:{eid}"

    @staticmethod
    def _load(raw: bytes | None) -> EpisodeState | None:
        return None if raw is None else EpisodeState.model_validate(wire.unpackb(raw))

    async def get(self, eid: str) -> EpisodeState | None:
        raw, mine = await self.redis.get(self._key(eid)), self.memory.get(eid)
        if raw is None or raw == mine:   # the usual case: one copy to decode
            return self._load(raw if mine is None else mine)
        a, b = self._load(raw), self._load(mine)
        return b if b is not None and b.version > a.version else a

    async def put(self, st: EpisodeState) -> str:
        st.version += 1
        raw = wire.packb(st.model_dump())
        self.memory[st.episode_id] = raw
        if len(self.memory) > 10_000:  # bounded: drop the oldest episodes
            for k in list(self.memory)[:1000]:
                del self.memory[k]
        ok = await self.redis.set(self._key(st.episode_id), raw, self.ttl)
        return "redis" if ok else "memory"


__all__ = ["EpisodeState", "EpisodeStore"]
