"""Policy types as plug-ins: the registry finds a type's package by name (the library's own, or
another package's through ``CBF_POLICY_TYPES``), checkpoints name their type and are built by it,
and a type of another package is trained by the CLI and served by a real planner process."""

import json
import os
import sys
import textwrap

import httpx
import pytest
import torch

from cbfocus import wire
from cbfocus.config import preset
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policies import (
    OBSERVATIONS, PolicyType, UnknownPolicyType, build_policy_net, get_policy_type, policy_types, register_policy_type,
)
from cbfocus.policy.checkpoint import CheckpointError, build_net, load_checkpoint, save_checkpoint
from cbfocus.policy.normalizer import PolicyNormalizer, RangeNormalizer
from cbfocus.policy.policy import FocusPolicy

# a package outside the library with two policy types: a graph-observation network (the paper's
# with one more parameter, so that only this type's network loads its weights) and an RGB one
TOY = textwrap.dedent('''
    import torch
    from torch import nn

    from cbfocus.models.policy_net import FocusPolicyNet
    from cbfocus.policies.registry import PolicyType


    class ShiftedNet(FocusPolicyNet):
        def __init__(self, cfg):
            super().__init__(cfg)
            self.shift = nn.Parameter(torch.zeros(cfg.gat.out_dim))

        def encode_graph(self, *args, **kwargs):
            return super().encode_graph(*args, **kwargs) + self.shift


    POLICY_TYPE = PolicyType("toy_graph", "graph", ShiftedNet, "the paper's network, its graph feature shifted")
''')
BROKEN = "raise RuntimeError('this package is broken')\n"
TOY_RGB = textwrap.dedent('''
    from cbfocus.models.policy_net import FocusPolicyNet
    from cbfocus.policies.registry import PolicyType

    POLICY_TYPE = PolicyType("toy_rgb", "rgb", FocusPolicyNet)
''')


@pytest.fixture
def toy_types(tmp_path, monkeypatch):
    """The toy package importable, and its types registered the way a user registers theirs."""
    (tmp_path / "toy_policies").mkdir()
    (tmp_path / "toy_policies" / "__init__.py").write_text(TOY)
    (tmp_path / "toy_policies" / "rgb.py").write_text(TOY_RGB)
    (tmp_path / "toy_policies" / "broken.py").write_text(BROKEN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), *filter(None, [os.environ.get("PYTHONPATH")])]))
    monkeypatch.setenv("CBF_POLICY_TYPES", "toy_graph=toy_policies, toy_rgb=toy_policies.rgb, "
                                           "toy_broken=toy_policies.broken")
    yield tmp_path
    for m in ("toy_policies", "toy_policies.rgb", "toy_policies.broken"):
        sys.modules.pop(m, None)


def _ones_normalizer(cfg):
    ones = lambda n: RangeNormalizer(-torch.ones(n).numpy(), torch.ones(n).numpy())  # noqa: E731
    return PolicyNormalizer(ones(cfg.state_dim), ones(cfg.action_dim))


def test_the_library_type_and_unknown_names(monkeypatch):
    monkeypatch.delenv("CBF_POLICY_TYPES", raising=False)
    assert policy_types() == ["dp3", "scene_graph"]
    sg = get_policy_type("scene_graph")
    assert sg.observation == "graph" and sg.observation in OBSERVATIONS
    assert type(build_policy_net(preset("tiny"))) is FocusPolicyNet
    with pytest.raises(UnknownPolicyType, match="known: dp3, scene_graph.*CBF_POLICY_TYPES"):
        get_policy_type("diffusion_policy")
    monkeypatch.setenv("CBF_POLICY_TYPES", "no_package")
    with pytest.raises(UnknownPolicyType, match="name=package"):
        policy_types()
    monkeypatch.setenv("CBF_POLICY_TYPES", "gone=not_a_module_anywhere")
    with pytest.raises(UnknownPolicyType, match="cannot import"):
        get_policy_type("gone")
    monkeypatch.setenv("CBF_POLICY_TYPES", "other=cbfocus.policies.scene_graph")   # defines scene_graph, not other
    with pytest.raises(UnknownPolicyType, match="does not define"):
        get_policy_type("other")
    monkeypatch.setenv("CBF_POLICY_TYPES", "scene_graph=somewhere_else")   # the library's own stay its own
    with pytest.raises(UnknownPolicyType, match="cannot redefine"):
        policy_types()
    monkeypatch.delenv("CBF_POLICY_TYPES")
    with pytest.raises(ValueError, match="library's own"):
        register_policy_type("dp3", "somewhere_else")
    with pytest.raises(ValueError, match="observation"):
        PolicyType("mine", "depth", FocusPolicyNet)
    with pytest.raises(ValueError, match="lower-case"):
        PolicyType("Mine", "graph", FocusPolicyNet)


def test_a_checkpoint_is_built_by_its_type(tmp_path, toy_types):
    cfg = preset("tiny", type="toy_graph")
    net = build_policy_net(cfg)
    assert type(net).__name__ == "ShiftedNet"
    with torch.no_grad():
        net.shift.fill_(0.5)
    save_checkpoint(tmp_path / "toy", net, cfg, _ones_normalizer(cfg))
    assert json.loads((tmp_path / "toy" / "config.json").read_text())["type"] == "toy_graph"
    ck = load_checkpoint(tmp_path / "toy")
    assert ck.config.type == "toy_graph"
    rebuilt = build_net(ck)
    assert type(rebuilt).__name__ == "ShiftedNet" and float(rebuilt.shift[0].detach()) == 0.5
    # the paper's network cannot take these weights (the extra parameter): the type is what builds them
    with pytest.raises(RuntimeError, match="shift"):
        FocusPolicyNet(cfg).load_state_dict(ck.state_dict)

    # a checkpoint from before types (no "type" anywhere) is the paper's
    doc = json.loads((tmp_path / "toy" / "config.json").read_text())
    save_checkpoint(tmp_path / "old", FocusPolicyNet(preset("tiny")), preset("tiny"), _ones_normalizer(cfg))
    old = json.loads((tmp_path / "old" / "config.json").read_text())
    old.pop("type")
    old["policy"].pop("type")
    (tmp_path / "old" / "config.json").write_text(json.dumps(old))
    assert load_checkpoint(tmp_path / "old").config.type == "scene_graph"

    # a type no registry names, and a config at odds with its checkpoint, are refused by name
    nowhere = {**doc, "type": "nowhere", "policy": {**doc["policy"], "type": "nowhere"}}
    at_odds = {**doc, "policy": {**doc["policy"], "type": "scene_graph"}}
    for bad, match in ((nowhere, "unknown policy type 'nowhere'"), (at_odds, "not the checkpoint's 'toy_graph'"),
                       ({**doc, "type": ["toy_graph"]}, "must be a name")):
        (tmp_path / "toy" / "config.json").write_text(json.dumps(bad))
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(tmp_path / "toy")


def test_a_package_that_fails_to_import_is_named(toy_types):
    with pytest.raises(UnknownPolicyType, match="toy_broken.*RuntimeError: this package is broken"):
        get_policy_type("toy_broken")


def test_a_type_served_another_observation_is_refused_by_the_graph_policy(tmp_path, toy_types):
    cfg = preset("tiny", type="toy_rgb")
    save_checkpoint(tmp_path / "rgb", build_policy_net(cfg), cfg, _ones_normalizer(cfg))
    with pytest.raises(CheckpointError, match="'rgb' observations"):
        FocusPolicy.from_checkpoint(tmp_path / "rgb")


def test_another_packages_type_trains_and_serves(tmp_path, toy_types, monkeypatch):
    """``--policy-type`` trains the toy type on a store; a planner process (every stage in it)
    started with ``CBF_POLICY_TYPES`` serves that checkpoint, says its type, and acts."""
    from cbfocus.scenes import bin_scene, default_cameras, observation
    from cbfocus.training.__main__ import main
    from cbfocus.training.synthetic import make_dataset, task_config
    from services.common.settings import StackSettings
    from services.launch import Stack
    from tests.stack import free_ports

    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    base = ["--store", str(tmp_path / "data"), "--preset", "tiny", "--steps", "2", "--batch-size", "4"]
    with pytest.raises(SystemExit):
        main([*base, "--out", str(tmp_path / "x"), "--policy-type", "nowhere"])
    assert main([*base, "--out", str(tmp_path / "run"), "--policy-type", "toy_graph"]) == 0
    ck = load_checkpoint(tmp_path / "run" / "checkpoint")
    assert ck.config.type == "toy_graph" and "shift" in ck.state_dict
    # a fine-tune keeps its start's type, and refuses another
    assert main([*base, "--out", str(tmp_path / "tuned"), "--init-from", str(tmp_path / "run" / "checkpoint")]) == 0
    assert load_checkpoint(tmp_path / "tuned" / "checkpoint").config.type == "toy_graph"
    with pytest.raises(SystemExit):
        main([*base, "--out", str(tmp_path / "y"), "--init-from", str(tmp_path / "run" / "checkpoint"),
              "--policy-type", "scene_graph"])

    # the served checkpoint must fit the stack's robot: the synthetic store's is smaller, so serve
    # a toy checkpoint of the benchmark's shapes
    cfg = preset("tiny", type="toy_graph")
    save_checkpoint(tmp_path / "served", build_policy_net(cfg), cfg, _ones_normalizer(cfg))
    p, r = free_ports(2)
    for k, v in {"CBF_PLANNER_PORT": p, "CBF_REDIS_PORT": r, "CBF_PLANNER_MODE": "embedded",
                 "CBF_CHECKPOINT": tmp_path / "served", "CBF_POINTS_PER_NODE": 32, "CBF_TORCH_THREADS": 1}.items():
        monkeypatch.setenv(k, str(v))
    for k in ("CBF_PERCEPTION_PORT", "CBF_RELATIONS_PORT", "CBF_GRAPH_PORT", "CBF_POLICY_PORT"):
        monkeypatch.setenv(k, str(free_ports(1)[0]))
    st = Stack(StackSettings(), log=open(tmp_path / "log", "w"))
    try:
        st.start_redis()
        st.start_service("planner")
        c = httpx.Client(base_url=st.s.url("planner"), timeout=60)
        meta = c.get("/metadata").json()
        assert (meta["type"], meta["observation"]) == ("toy_graph", "graph")
        eid = c.post("/episodes", json={"instruction": "put the blue cube into the bin"}).json()["episode_id"]
        obs = observation(bin_scene(), default_cameras(48), 48)
        d = wire.unpackb(c.post("/act", content=wire.packb({"episode_id": eid, "step": 0, "observation": obs}),
                                headers={"Content-Type": "application/msgpack", "Accept": "application/msgpack"}).content)
        assert d["actions"].shape == (8, 8)
    finally:
        st.stop()
