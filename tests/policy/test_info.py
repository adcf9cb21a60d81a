"""``PolicyInfo``: the one description of a served policy, read back as it is served."""

import json
from types import SimpleNamespace

import pytest
from pydantic import ValidationError

from cbfocus.config import preset
from cbfocus.policy.info import PolicyInfo, masks_of
from cbfocus.policy.policy import FocusPolicy


def test_the_served_description_reads_back_as_it_is():
    cfg = preset("tiny", action_smoothing=3)
    info = PolicyInfo.of(cfg, "abc", {"put_into_bin": "put the blue cube into the bin"}, backend="onnx",
                         masks="learned d85ca6786fdeafcb")
    doc = json.loads(info.model_dump_json())
    # what an evaluation records is in the document, computed from the fields it derives from
    assert doc["sampling"] == "ddim 1 step(s), joint targets smoothed over 3 actions"
    assert doc["conditioning"] == "skill text"
    assert (doc["type"], doc["graph_feature_dim"], doc["n_obs_steps"]) == ("scene_graph", cfg.gat.out_dim, cfg.n_obs_steps)
    back = PolicyInfo.model_validate(doc)
    assert back == info and back.history_offsets() == cfg.history_offsets()
    assert back.conditioning_text(SimpleNamespace(skill="put_into_bin", text="put the green cube into the bin")) \
        == "put the blue cube into the bin"
    with pytest.raises(ValidationError, match="checkpoint_id"):
        PolicyInfo.model_validate({k: v for k, v in doc.items() if k != "checkpoint_id"})


def test_the_masks_a_policy_was_trained_on():
    assert masks_of({}) == "oracle"                     # a checkpoint that does not say: the simulator's ids
    seg = {"name": "learned", "checkpoint": "checkpoints/segmenter", "weights": "d85ca6786fdeafcb"}
    assert masks_of({"segmenter": seg}) == "learned d85ca6786fdeafcb"
    info = PolicyInfo.of(preset("tiny"), "abc", masks=masks_of({"segmenter": seg}))
    assert info.segmenter_mismatch("learned") == ""
    warning = info.segmenter_mismatch("oracle")
    assert "learned d85ca6786fdeafcb" in warning and "CBF_SEGMENTER=oracle" in warning and "abc" in warning
    assert PolicyInfo.of(preset("tiny"), "abc").segmenter_mismatch("learned") != ""


def test_a_policy_describes_itself(minilm):
    p = FocusPolicy.fresh("tiny", text_encoder=minilm)
    info = p.info()
    assert info.fresh is True and info.checkpoint_id == p.checkpoint_id and info.backend == "torch"
    assert info.masks == "oracle" and info.preset == "tiny" and info.points_per_node == p.cfg.points_per_node


def test_the_planner_extends_the_description_without_shadowing_it():
    """PlannerMetadata adds fields to PolicyInfo; none shadows one of its names (pydantic warns)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-W", "always", "-c", "import services.planner.protocol"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "shadows an attribute" not in r.stderr, r.stderr[-2000:]


def test_a_policy_service_from_before_the_description_is_read():
    """The document a policy service answered before PolicyInfo (its step count as "steps", no
    obs_stride, no type or masks) reads back with the defaults it implied."""
    old = {"checkpoint_id": "abc", "fresh": False, "preset": "cpu", "backend": "onnx", "sampler": "ddim", "steps": 1,
           "prediction_type": "sample", "state_dim": 9, "action_dim": 8, "graph_feature_dim": 512, "horizon": 16,
           "n_obs_steps": 2, "n_action_steps": 8, "max_nodes": 8, "points_per_node": 100, "text_encoder": "minilm"}
    info = PolicyInfo.model_validate(old)
    assert (info.denoise_steps, info.obs_stride, info.type, info.masks) == (1, 8, "scene_graph", "oracle")
    assert info.sampling == "ddim 1 step(s)" and info.conditioning == "sub-goal text"
    with pytest.raises(ValidationError, match="masks"):
        PolicyInfo.model_validate({**old, "masks": ""})
