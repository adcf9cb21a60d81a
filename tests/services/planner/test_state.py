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
        assert await a.put(st, [("graph:x", b"graph", 60)]) == "redis"
        assert await a.redis.get("graph:x") == b"graph"              # the extra write, same round trip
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


def test_a_restart_while_redis_is_down_finds_the_spilled_state(redis_url, tmp_path):
    """The write Redis did not take is on disk: a new store (the planner restarted) over the same
    folder reads it while Redis is still down, and prefers it to Redis's older copy once Redis is
    back; the file goes when Redis takes a later write."""
    url, stack = redis_url
    spill = tmp_path / "episodes"

    async def go():
        a = EpisodeStateStore(RedisStore(url), 60, spill)
        st = episode("robot/1 ü")                                     # any text: the file is named by its hash
        assert await a.put(st) == "redis" and not list(spill.iterdir())
        # Redis unreachable (not restarted: it keeps the older copy)
        a.redis.client = RedisStore("redis://127.0.0.1:1/0").client
        st2 = await a.take("robot/1 ü")
        st2.last_step = 5
        assert await a.put(st2) == "memory" and len(list(spill.glob("*.msgpack"))) == 1
        await a.redis.close()
        down = EpisodeStateStore(RedisStore("redis://127.0.0.1:1/0"), 60, spill)   # restarted, Redis still down
        got = await down.take("robot/1 ü")
        assert got is not None and got.last_step == 5 and got.version == 2
        await down.redis.close()
        back = EpisodeStateStore(RedisStore(url), 60, spill)                # restarted again, Redis back (v1)
        got = await back.take("robot/1 ü")
        assert got.last_step == 5 and got.version == 2                      # the spilled copy is newer
        got.last_step = 6
        assert await back.put(got) == "redis" and not list(spill.glob("*.msgpack"))
        assert (await EpisodeStateStore(RedisStore(url), 60).take("robot/1 ü")).last_step == 6
        await back.redis.close()
    asyncio.run(go())


def test_spilled_states_older_than_the_ttl_are_removed(tmp_path):
    import os

    from services.planner.state import Spill

    s = Spill(tmp_path, ttl_s=60)
    assert s.write("old", b"x") and s.write("new", b"y")
    old = tmp_path / Spill.name("old")
    os.utime(old, (old.stat().st_atime - 120, old.stat().st_mtime - 120))
    again = Spill(tmp_path, ttl_s=60)
    assert not old.exists() and again.read("old") is None and again.read("new") == b"y"
    assert Spill(None, 60).write("e", b"z") is False and Spill(None, 60).read("e") is None


def test_deployments_sharing_a_redis_keep_apart(redis_url):
    """Each deployment's keys are under its namespace (CBF_REDIS_NAMESPACE): another one's
    episode is not found, and the key in Redis says whose it is."""
    import redis
    from pydantic import ValidationError

    url, _ = redis_url

    async def go():
        a = EpisodeStateStore(RedisStore(url, namespace="cell-a"), 60)
        b = EpisodeStateStore(RedisStore(url, namespace="cell-b"), 60)
        await a.put(episode("e1"))
        assert await b.get("e1") is None and (await a.get("e1")).episode_id == "e1"
        await a.redis.close()
        await b.redis.close()
    asyncio.run(go())
    assert [k.decode() for k in redis.Redis.from_url(url).keys("*")] == ["cell-a:episode:e1"]
    assert StackSettings().redis_namespace == "cbf"
    for bad in ("", "a b", "x" * 65, "a:b"):
        with pytest.raises(ValidationError):
            StackSettings(redis_namespace=bad)
