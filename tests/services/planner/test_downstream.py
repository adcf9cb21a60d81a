"""The HTTP planner's relations stage: with the geometric backend it runs in the planner and
gives the edges the relations service gives for the same nodes; a goal that names no focused
object is the same 422."""

import numpy as np
import pytest

from cbfocus.graph.scene_graph import Node, Role
from cbfocus.relations.base import GripperState
from cbfocus.relations.geometric import GeometricRelations
from cbfocus.runner import Observation
from services.common.protocol import ServiceError, parse
from services.common.settings import StackSettings
from services.planner.downstream import HttpStages
from services.relations.protocol import RelationsRequest
from services.relations.serving import RelationsServing


def box(lo, hi, n=80, seed=0):
    return np.random.default_rng(seed).uniform(lo, hi, (n, 3)).astype(np.float32)


def scene():
    cube = box([-0.02, -0.02, 0.10], [0.02, 0.02, 0.14], seed=1)           # held above the bin
    bin_ = box([-0.08, -0.08, 0.0], [0.08, 0.08, 0.06], seed=2)
    other = box([0.15, 0.10, 0.0], [0.19, 0.14, 0.04], seed=3)
    tcp = np.array([0.0, 0.0, 0.12], np.float32)
    nodes = [Node("gripper", Role.GRIPPER, box(tcp - 0.01, tcp + 0.01, 20, 4)),
             Node("red cube", Role.OBJECT, cube), Node("bin", Role.TARGET, bin_), Node("blue cube", Role.OBJECT, other)]
    gripper = GripperState(tcp, width=0.04, closing=True)
    return nodes, gripper


def service_edges(nodes, gripper, goals):
    body = {"objects": [{"name": n.name, "points": n.points} for n in nodes if n.role != Role.GRIPPER],
            "gripper": {"position": gripper.position.tolist(), "width": gripper.width, "closing": gripper.closing},
            "goals": {k: np.asarray(v).tolist() for k, v in goals.items()}}
    res = RelationsServing(StackSettings()).relations(parse(RelationsRequest, body))
    return sorted((e.src, e.relation.value, e.dst) for e in res.edges)


def test_planner_edges_equal_the_relations_services():
    nodes, gripper = scene()
    goals = {"blue cube": np.array([-0.2, -0.15, 0.02], np.float32)}   # its straight line crosses the bin
    obs = Observation([], np.zeros(9, np.float32), gripper, None, goals)
    stages = HttpStages(None, None, StackSettings(), None, relations=GeometricRelations())
    local = sorted((e.src, e.relation.value, e.dst) for e in stages.relate(nodes, obs))
    assert local == service_edges(nodes, gripper, goals)
    assert ("gripper", "grasping", "red cube") in local      # the gripper's edges survive
    assert any(r == "blocking" for _, r, _ in local), local   # the goal reached the relations


def test_planner_refuses_a_goal_of_no_focused_object():
    nodes, gripper = scene()
    obs = Observation([], np.zeros(9, np.float32), gripper, None, {"green cube": np.zeros(3, np.float32)})
    stages = HttpStages(None, None, StackSettings(), None, relations=GeometricRelations())
    with pytest.raises(ServiceError) as exc:
        stages.relate(nodes, obs)
    assert exc.value.status == 422 and exc.value.field == "goals.green cube"


class FakePolicyService:
    """The policy service's /metadata, restarted on the same weights with another step count."""

    def __init__(self):
        self.steps, self.reads, self.skill_texts, self.smoothing = 1, 0, None, None

    def call(self, service, method, path, body=None, request_id=None):
        assert (service, method, path) == ("policy", "GET", "/metadata")
        self.reads += 1
        return {"checkpoint_id": "abc", "state_dim": 9, "action_dim": 8, "n_obs_steps": 2, "n_action_steps": 8,
                "obs_stride": 8, "points_per_node": 100, "sampler": "ddim", "denoise_steps": self.steps,
                **({"skill_texts": self.skill_texts} if self.skill_texts is not None else {}),
                **({"action_smoothing": self.smoothing} if self.smoothing is not None else {})}


def test_policy_metadata_follows_a_new_default_step_count():
    from services.planner.downstream import PolicyMeta

    down, meta = FakePolicyService(), PolicyMeta()
    assert (meta.get(down).denoise_steps, down.reads) == (1, 1)
    meta.check_sampling("ddim", 1)                    # the same: the cache stays
    assert (meta.get(down).denoise_steps, down.reads) == (1, 1)
    down.steps = 2                                    # restarted: /predict now answers 2 steps
    meta.check_sampling("ddim", 2)
    assert (meta.get(down).denoise_steps, down.reads) == (2, 2)


def test_policy_metadata_follows_a_new_smoothing_of_the_chunks():
    """An older policy service names no smoothing (its chunks are as sampled); restarted with a
    filter, its /predict answers the width and the planner re-reads /metadata."""
    from services.planner.downstream import PolicyMeta

    down, meta = FakePolicyService(), PolicyMeta()
    info = meta.get(down)
    assert (info.action_smoothing, info.sampling) == (1, "ddim 1 step(s)")
    meta.check_sampling("ddim", 1, "", 1)             # the same: the cache stays
    assert (meta.get(down).action_smoothing, down.reads) == (1, 1)
    down.smoothing = 5
    meta.check_sampling("ddim", 1, "", 5)
    info = meta.get(down)
    assert down.reads == 2
    assert (info.action_smoothing, info.sampling) == (5, "ddim 1 step(s), joint targets smoothed over 5 actions")


def test_policy_metadata_follows_new_skill_texts_on_the_same_weights():
    """An older policy service names no skill texts: the sub-goal's own text. Re-released on the
    same weights with texts, its /predict answers their digest and the planner re-reads them."""
    from cbfocus.policy.info import texts_digest
    from services.planner.downstream import PolicyMeta

    down, meta = FakePolicyService(), PolicyMeta()
    assert meta.get(down).conditioning == "sub-goal text" and meta.get(down).skill_texts == {}
    meta.check_sampling("ddim", 1, "")                # the same: the cache stays
    assert down.reads == 1
    down.skill_texts = {"put_into_bin": "put the blue cube into the bin"}
    meta.check_sampling("ddim", 1, texts_digest(down.skill_texts))
    info = meta.get(down)
    assert down.reads == 2 and info.conditioning == "skill text" and info.skill_texts == down.skill_texts
    assert info.texts_digest == texts_digest(down.skill_texts) != ""
    meta.check_sampling("ddim", 1, info.texts_digest)
    assert down.reads == 2


def test_policy_metadata_is_read_back_as_the_library_describes_a_policy(caplog):
    """The planner reads /metadata into a PolicyInfo; a document that is none is a 502 naming the
    field; a policy trained on another segmenter's masks than the stack's is logged once."""
    import logging

    from services.common.protocol import ServiceError
    from services.planner.downstream import PolicyMeta

    class Learned(FakePolicyService):
        def call(self, *args, **kw):
            return {**super().call(*args, **kw), "masks": "learned d85ca6786fdeafcb"}

    down = Learned()
    with caplog.at_level(logging.WARNING, logger="cbfocus.services"):
        info = PolicyMeta("oracle").get(down)
        PolicyMeta("learned").get(down)
    assert info.masks == "learned d85ca6786fdeafcb" and info.checkpoint_id == "abc"
    warnings = [r.getMessage() for r in caplog.records if "CBF_SEGMENTER" in r.getMessage()]
    assert len(warnings) == 1 and "CBF_SEGMENTER=oracle" in warnings[0]

    class Broken(FakePolicyService):
        def call(self, *args, **kw):
            return {k: v for k, v in super().call(*args, **kw).items() if k != "points_per_node"}

    with pytest.raises(ServiceError) as err:
        PolicyMeta().get(Broken())
    assert err.value.status == 502 and "points_per_node" in err.value.message
