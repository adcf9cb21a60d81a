"""VLM relations, LLM decomposer and LLM completion against an OpenAI-compatible stand-in
server on loopback: good answers, invalid JSON, off-schema answers, timeouts, fallbacks."""

import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from cbfocus.graph.scene_graph import Node, Role, SceneGraph
from cbfocus.planner.completion import CompletionContext
from cbfocus.planner.decompose import make_sub_goal
from cbfocus.relations.base import ObjectCloud, RelationQuery
from cbfocus.relations.geometric import GeometricRelations
from services.common.openai_compat import ChatJSON
from services.planner.llm import LLMCompletion, LLMDecomposer
from services.common.vlm import VLMRelations
from tests.stack import free_ports


@pytest.fixture(scope="module")
def fake():
    port = free_ports(1)[0]
    p = subprocess.Popen([sys.executable, "-m", "tests.services.fake_openai", str(port)])
    url = f"http://127.0.0.1:{port}/v1"
    for _ in range(100):
        try:
            httpx.get(url + "/seen", timeout=0.5)
            break
        except httpx.HTTPError:
            time.sleep(0.1)
    yield url
    p.terminate()
    p.wait(10)


def query():
    cube = ObjectCloud("red cube", np.random.default_rng(0).uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.04], (50, 3)))
    pad = ObjectCloud("pad", np.random.default_rng(1).uniform([-0.1, -0.1, -0.01], [0.1, 0.1, 0.0], (50, 3)))
    return RelationQuery([cube, pad], rgb=np.zeros((16, 16, 3), np.uint8))


def test_vlm_relations(fake):
    good = VLMRelations(fake, "good", None, 2.0, GeometricRelations()).infer(query())
    assert good.backend == "vlm" and good.fallback_reason is None
    assert [(e.src, e.relation.value, e.dst) for e in good.edges] == [("red cube", "on", "pad")]
    seen = httpx.get(fake + "/seen").json()[-1]
    assert seen["response_format"]["type"] == "json_schema"
    assert seen["messages"][0]["content"][1]["image_url"]["url"].startswith("data:image/png;base64,")
    for model, why in (("invalid", "not valid JSON"), ("offschema", "answer invalid"), ("slow", "timed out")):
        t = time.time()
        r = VLMRelations(fake, model, None, 0.5, GeometricRelations()).infer(query())
        assert r.backend == "geometric" and why in r.fallback_reason, r.fallback_reason
        assert time.time() - t < 3
        assert ("red cube", "on", "pad") in {(e.src, e.relation.value, e.dst) for e in r.edges}  # geometric answer


def test_llm_decomposer(fake):
    instr = "put the blue cube into the bin so that only the blue cube remains inside"
    p = LLMDecomposer(ChatJSON(fake, "good", None, 2.0)).decompose(instr)
    assert p.decomposer == "llm" and [g.skill for g in p.sub_goals] == ["put_into_bin"]
    for model in ("invalid", "offschema", "slow"):
        p = LLMDecomposer(ChatJSON(fake, model, None, 0.5)).decompose(instr)
        assert p.decomposer.startswith("rule (llm fallback") and len(p.sub_goals) == 2
    # with a scene description (what POST /episodes makes from an observation), the model reads it
    scene = SceneGraph([Node("red cube", Role.OBJECT, np.full((4, 3), 0.02), color="red"),
                        Node("bin", Role.OBJECT, np.zeros((4, 3)))])
    LLMDecomposer(ChatJSON(fake, "good", None, 2.0)).decompose(instr, scene, image=np.zeros((8, 8, 3), np.uint8))
    content = httpx.get(fake + "/seen").json()[-1]["messages"][0]["content"]
    assert "red cube (red) at x=+0.02" in content[0]["text"] and "- bin at" in content[0]["text"]
    assert content[1]["image_url"]["url"].startswith("data:image/png;base64,")   # a VLM sees the first image


def test_llm_completion(fake):
    sg = make_sub_goal("put_into_bin", obj="blue cube", bin="bin")
    g = SceneGraph([Node("blue cube", Role.OBJECT, np.zeros((4, 3))), Node("bin", Role.TARGET, np.ones((4, 3)))])
    ctx = CompletionContext(sg, g, None, 3, rgb=np.zeros((8, 8, 3), np.uint8))
    r = LLMCompletion(ChatJSON(fake, "good", None, 2.0)).check(ctx)
    assert r.done and r.detector == "llm"
    for model in ("invalid", "offschema", "slow"):
        det = LLMCompletion(ChatJSON(fake, model, None, 0.5))
        assert det.check(ctx) is None and det.last_error  # geometric fallback: not inside -> not done


def test_relations_service_reports_the_fallback(fake, tmp_path, monkeypatch):
    from services.common.settings import StackSettings
    from services.launch import Stack

    port = free_ports(1)[0]
    for k, v in {"CBF_RELATIONS_PORT": str(port), "CBF_RELATIONS_BACKEND": "vlm", "CBF_VLM_BASE_URL": fake,
                 "CBF_VLM_MODEL": "invalid"}.items():
        monkeypatch.setenv(k, v)
    st = Stack(StackSettings(), with_redis=False, log=open(tmp_path / "log", "w"))
    st.start_service("relations")
    try:
        q = query()
        body = {"objects": [{"name": o.name, "points": o.points.tolist()} for o in q.objects]}
        from cbfocus import wire
        r = httpx.post(st.s.url("relations") + "/relations", content=wire.dumps_json(body),
                       headers={"Content-Type": "application/json"})
        assert r.status_code == 422  # points must be an ndarray, not a nested list
        body = {"objects": [{"name": o.name, "points": o.points} for o in q.objects]}
        r = httpx.post(st.s.url("relations") + "/relations", content=wire.dumps_json(body),
                       headers={"Content-Type": "application/json"})
        d = r.json()
        assert r.status_code == 200 and d["backend"] == "geometric" and "not valid JSON" in d["fallback_reason"]
    finally:
        st.stop()


def test_planner_sends_the_image_to_a_vlm_relations_service(fake, tmp_path, monkeypatch):
    """With the VLM backend the planner's relations stage sends the camera image, so the VLM
    judges from what it sees, not from names only."""
    from cbfocus.graph.builder import CameraFrame
    from cbfocus.perception.camera import Camera
    from cbfocus.relations.base import GripperState
    from cbfocus.runner import Observation
    from services.common.settings import StackSettings
    from services.launch import Stack
    from services.planner.downstream import Downstream, HttpStages, PolicyMeta

    port = free_ports(1)[0]
    for k, v in {"CBF_RELATIONS_PORT": str(port), "CBF_RELATIONS_BACKEND": "vlm", "CBF_VLM_BASE_URL": fake,
                 "CBF_VLM_MODEL": "good"}.items():
        monkeypatch.setenv(k, v)
    s = StackSettings()
    st = Stack(s, with_redis=False, log=open(tmp_path / "log", "w"))
    st.start_service("relations")
    try:
        q = query()
        nodes = [Node(o.name, Role.OBJECT, o.points) for o in q.objects]
        rgb = np.full((16, 16, 3), 7, np.uint8)
        frame = CameraFrame(np.ones((16, 16), np.float32), Camera(np.array([[8.0, 0, 8], [0, 8, 8], [0, 0, 1]]), np.eye(4)), rgb)
        obs = Observation([frame], np.zeros(9, np.float32), GripperState(np.array([0.3, 0, 0.3]), 0.08, False))
        stages = HttpStages(Downstream(s), None, s, PolicyMeta())
        edges = stages.relate(nodes, obs)
        assert [(e.src, e.relation.value, e.dst) for e in edges] == [("red cube", "on", "pad")]
        seen = httpx.get(fake + "/seen").json()[-1]
        assert seen["messages"][0]["content"][1]["image_url"]["url"].startswith("data:image/png;base64,")
    finally:
        st.stop()
