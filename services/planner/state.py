"""Episode state in Redis (so planner replicas are interchangeable), with a process-memory
fallback while Redis is down. Every write bumps a version; a read takes the newer copy. The
state itself is the library's :class:`~cbfocus.runner.EpisodeState` (plan, sub-goal, history,
the node memory of hidden objects), so a planner restart loses nothing.

The state a request writes is also kept decoded, once: the next ``/act`` of the episode
:meth:`~EpisodeStateStore.take` s it instead of decoding the Redis copy, when that copy is still the
bytes this process wrote (another replica's write, or a restart, means a decode). A request
that fails after taking it writes nothing back, so the next one decodes the stored bytes."""

from __future__ import annotations

from cbfocus import wire
from cbfocus.runner import EpisodeState
from services.common.store import RedisStore

MAX_EPISODES = 10_000


class EpisodeStateStore:
    def __init__(self, redis: RedisStore, ttl_s: int) -> None:
        self.redis, self.ttl = redis, ttl_s
        self.memory: dict[str, bytes] = {}            # the bytes this process wrote last, per episode
        self.decoded: dict[str, EpisodeState] = {}    # ... and the state they encode, until a request takes it
        self.decodes = 0                              # states decoded from bytes (the rest were taken)

    @staticmethod
    def _key(eid: str) -> str:
        return f"cbf:episode:{eid}"

    def _load(self, raw: bytes | None) -> EpisodeState | None:
        if raw is None:
            return None
        self.decodes += 1
        return EpisodeState.model_validate(wire.unpackb(raw))

    async def _read(self, eid: str, take: bool) -> EpisodeState | None:
        raw, mine = await self.redis.get(self._key(eid)), self.memory.get(eid)
        kept = self.decoded.pop(eid, None) if take else self.decoded.get(eid)   # set and dropped with ``mine``
        if raw is None or raw == mine:   # the usual case: Redis holds what this process wrote (or is down)
            return kept if kept is not None else self._load(raw if mine is None else mine)
        a, b = self._load(raw), self._load(mine)
        return b if b is not None and b.version > a.version else a

    async def get(self, eid: str) -> EpisodeState | None:
        """The episode's state, to read only (it may be the object a later request takes)."""
        return await self._read(eid, take=False)

    async def take(self, eid: str) -> EpisodeState | None:
        """The episode's state, to change and :meth:`put` back: no other request gets this object."""
        return await self._read(eid, take=True)

    def encode(self, st: EpisodeState) -> bytes:
        """Bump the version and keep ``st`` as this process's copy; the bytes to store."""
        st.version += 1
        raw = wire.packb(st.model_dump())
        self.memory[st.episode_id] = raw
        self.decoded[st.episode_id] = st
        if len(self.memory) > MAX_EPISODES:  # bounded: drop the oldest episodes
            for k in list(self.memory)[:MAX_EPISODES // 10]:
                del self.memory[k]
                self.decoded.pop(k, None)
        return raw

    async def put(self, st: EpisodeState, also: list[tuple[str, bytes, int]] | None = None) -> str:
        """Store ``st`` (and the ``also`` writes, ``(key, value, ttl_s)``, in the same round trip)."""
        items = [(self._key(st.episode_id), self.encode(st), self.ttl), *(also or [])]
        ok = await (self.redis.set_many(items) if len(items) > 1 else self.redis.set(*items[0]))
        return "redis" if ok else "memory"


__all__ = ["EpisodeState", "EpisodeStateStore"]
