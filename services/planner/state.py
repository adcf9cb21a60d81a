"""Episode state in Redis (so planner replicas are interchangeable), with a process-memory
fallback while Redis is down. Every write bumps a version; a read takes the newer copy. The
state itself is the library's :class:`~cbfocus.runner.EpisodeState` (plan, sub-goal, history,
the node memory of hidden objects), so a planner restart loses nothing.

A write Redis did not take is also spilled to the planner's local folder (:class:`Spill`, one
file per episode, written atomically), so a planner that restarts while Redis is down finds the
episodes it held there; the file goes once Redis takes a later write of the episode.

The state a request writes is also kept decoded, once: the next ``/act`` of the episode
:meth:`~EpisodeStateStore.take` s it instead of decoding the Redis copy, when that copy is still the
bytes this process wrote (another replica's write, or a restart, means a decode). A request
that fails after taking it writes nothing back, so the next one decodes the stored bytes."""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from pathlib import Path

from cbfocus import wire
from cbfocus.runner import EpisodeState
from services.common.store import RedisStore

MAX_EPISODES = 10_000


class Spill:
    """Episode states Redis did not take, one file each under ``folder`` (named by a hash of the
    episode id, which is the client's text). Files older than the episode TTL are ignored and
    removed at start. ``folder=None``: no spill (memory only)."""

    def __init__(self, folder: str | os.PathLike | None, ttl_s: int) -> None:
        self.folder, self.ttl = (Path(folder) if folder else None), ttl_s
        self.held: set[str] = set()      # the file names present (checked without touching the disk)
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            now = time.time()
            for f in self.folder.glob("*.msgpack"):
                try:
                    if now - f.stat().st_mtime > ttl_s:
                        f.unlink()
                    else:
                        self.held.add(f.name)
                except OSError:
                    pass

    @staticmethod
    def name(eid: str) -> str:
        return hashlib.sha256(eid.encode()).hexdigest()[:32] + ".msgpack"

    def write(self, eid: str, raw: bytes) -> bool:
        if self.folder is None:
            return False
        try:
            fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                f.write(raw)
            os.replace(tmp, self.folder / self.name(eid))
        except OSError:
            return False
        self.held.add(self.name(eid))
        return True

    def read(self, eid: str) -> bytes | None:
        n = self.name(eid)
        if self.folder is None or n not in self.held:
            return None
        try:
            f = self.folder / n
            return f.read_bytes() if time.time() - f.stat().st_mtime <= self.ttl else None
        except OSError:
            return None

    def drop(self, eid: str) -> None:
        n = self.name(eid)
        if self.folder is not None and n in self.held:
            self.held.discard(n)
            try:
                (self.folder / n).unlink()
            except OSError:
                pass


class EpisodeStateStore:
    def __init__(self, redis: RedisStore, ttl_s: int, spill: str | os.PathLike | None = None) -> None:
        self.redis, self.ttl = redis, ttl_s
        self.spill = Spill(spill, ttl_s)
        self.memory: dict[str, bytes] = {}            # the bytes this process wrote last, per episode
        self.decoded: dict[str, EpisodeState] = {}    # ... and the state they encode, until a request takes it
        self.decodes = 0                              # states decoded from bytes (the rest were taken)

    @staticmethod
    def _key(eid: str) -> str:
        return f"episode:{eid}"

    def _load(self, raw: bytes | None) -> EpisodeState | None:
        if raw is None:
            return None
        self.decodes += 1
        return EpisodeState.model_validate(wire.unpackb(raw))

    async def _read(self, eid: str, take: bool) -> EpisodeState | None:
        raw, mine = await self.redis.get(self._key(eid)), self.memory.get(eid)
        if mine is None:   # not written by this process since it started: perhaps spilled before a restart
            mine = self.spill.read(eid)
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
        if ok:
            self.spill.drop(st.episode_id)
            return "redis"
        self.spill.write(st.episode_id, items[0][1])
        return "memory"


__all__ = ["EpisodeState", "EpisodeStateStore"]
