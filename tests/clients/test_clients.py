"""The Python clients against a real stack, and their independence from torch."""

import asyncio
import subprocess
import sys

import numpy as np
import pytest

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation
from clients import ActionChunkBroker, AsyncFocusClient, FocusClient, FocusClientError
from clients.__main__ import main as cli_main

INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"


def test_clients_do_not_import_torch():
    code = ("import sys; sys.modules['torch'] = None; import clients, clients.__main__; "
            "from clients import FocusClient; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_sync_client_and_broker(stack):
    scene, cams = bin_scene(), default_cameras(48)
    with FocusClient(stack.s.url("planner")) as c:
        ep = c.new_episode(INSTRUCTION)
        broker = ActionChunkBroker(c, ep["episode_id"], seed=0)
        actions = [broker.action(t, lambda: observation(scene, cams, 48)) for t in range(20)]
        assert all(a is not None and a.shape == (8,) for a in actions)
        assert broker.requests == 3  # chunks of 8 actions: steps 0, 8, 16
        assert c.episode(ep["episode_id"])["last_step"] == 16
        with pytest.raises(FocusClientError) as e:
            c.act("nope", 0, observation(scene, cams, 48))
        assert e.value.status == 404 and e.value.field == "episode_id"


def test_async_client(stack):
    async def run():
        async with AsyncFocusClient(stack.s.url("planner")) as c:
            eps = [await c.new_episode(INSTRUCTION) for _ in range(3)]
            obs = observation(bin_scene(), default_cameras(48), 48)
            res = await asyncio.gather(*[c.act(e["episode_id"], 0, obs) for e in eps])
            return res
    res = asyncio.run(run())
    assert all(r.actions.shape == (8, 8) and r.sub_goal_index == 0 for r in res)


def test_cli_posts_recorded_files(stack, tmp_path, capsys):
    scene, cams = bin_scene(), default_cameras(48)
    f1 = tmp_path / "obs0.msgpack"
    f1.write_bytes(wire.packb(observation(scene, cams, 48)))
    f2 = tmp_path / "obs1.json"
    f2.write_bytes(wire.dumps_json(observation(scene, cams, 48)))
    assert cli_main(["--url", stack.s.url("planner"), "--instruction", INSTRUCTION, str(f1), str(f2)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 2 and "actions (8, 8)" in out[1]
    bad = tmp_path / "bad.msgpack"
    obs = observation(scene, cams, 48)
    obs["robot_state"] = np.zeros(3, np.float32)
    bad.write_bytes(wire.packb(obs))
    assert cli_main(["--url", stack.s.url("planner"), "--instruction", INSTRUCTION, str(bad)]) == 1
