"""The planner's episode state on a real redis-server: the state a request wrote is taken back
by the next one without a decode; a request that failed after taking it, another replica's
newer write and Redis going down each mean the stored bytes decide, never a stale object."""

import asyncio

import pytest

from cbfocus.planner.decompose import RuleBasedDecomposer
from cbfocus.runner import new_episode
from services.common.settings import StackSettings
from services.common.store import RedisStore
from services.launch import Stack
from services.planner.state import EpisodeStateStore
from tests.stack import free_ports


@pytest.fixture
def redis_url(tmp_path):
    """A redis-server as the launcher starts it; yields its URL and the Stack that can stop it."""
    log = open(tmp_path / "stack.log", "w")
    st = Stack(StackSettings(redis_port=free_ports(1)[0]), log=log)
    url = st.s.redis()
    try:
        st.start_redis()

        async def up():
            store = RedisStore(url)
            for _ in range(100):
                if await store.ping():
                    break
                await asyncio.sleep(0.05)
            await store.close()
        asyncio.run(up())
        yield url, st
    finally:
        st.stop()
        log.close()


def episode(eid="e1"):
    plan = RuleBasedDecomposer().decompose("put the red cube into the bin", ["red cube", "bin"])
    return new_episode("put the red cube into the bin", plan, eid)


def test_take_hands_over_the_written_state_once(redis_url):
    async def go():
        a = EpisodeStateStore(RedisStore(redis_url[0]), 60)
        st = episode()
        assert await a.put(st, [("cbf:graph:x", b"graph", 60)]) == "redis"
        assert await a.redis.get("cbf:graph:x") == b"graph"          # the extra write, same round trip
        got = await a.take("e1")
        assert got is st and a.decodes == 0                          # no decode: the object written
        # the request fails after changing it: nothing is put back, so the next one decodes
        got.index, got.last_step = 1, 99
        again = await a.take("e1")
        assert a.decodes == 1 and again is not got
        assert (again.index, again.last_step, again.version) == (0, -1, 1)
        # reading (status) leaves the object for the next request to take
        await a.put(again)
        assert await a.get("e1") is again and await a.take("e1") is again and a.decodes == 1
        await a.redis.close()
    asyncio.run(go())


def test_another_replicas_newer_write_wins(redis_url):
    async def go():
        a, b = EpisodeStateStore(RedisStore(redis_url[0]), 60), EpisodeStateStore(RedisStore(redis_url[0]), 60)
        st = episode()
        await a.put(st)
        other = await b.take("e1")          # replica b decodes it, advances it and writes
        other.last_step = 7
        await b.put(other)
        got = await a.take("e1")            # a's kept object is older than what Redis holds
        assert got is not st and got.last_step == 7 and got.version == 2
        await a.redis.close()
        await b.redis.close()
    asyncio.run(go())


def test_redis_down_keeps_the_process_copy(redis_url):
    url, stack = redis_url

    async def go():
        a = EpisodeStateStore(RedisStore(url), 60)
        st = episode()
        await a.put(st)
        stack.stop("redis")
        st2 = await a.take("e1")
        assert st2 is st
        st2.last_step = 3
        assert await a.put(st2) == "memory"                           # the write is dropped, not lost here
        assert (await a.take("e1")).last_step == 3
        await a.redis.close()
    asyncio.run(go())
