"""The served checkpoint: the shipped one by default, a configured folder when given, and the
untrained stand-in only when asked for by name. The shipped one loads and knows all 13 skills."""

from services.common.settings import SHIPPED_CHECKPOINT, StackSettings


def test_checkpoint_choice(monkeypatch, tmp_path):
    monkeypatch.delenv("CBF_CHECKPOINT", raising=False)
    assert StackSettings().policy_checkpoint() == str(SHIPPED_CHECKPOINT)
    monkeypatch.setenv("CBF_CHECKPOINT", "")          # compose passes an empty value when unset
    assert StackSettings().policy_checkpoint() == str(SHIPPED_CHECKPOINT)
    monkeypatch.setenv("CBF_CHECKPOINT", "fresh")
    assert StackSettings().policy_checkpoint() is None
    monkeypatch.setenv("CBF_CHECKPOINT", str(tmp_path))
    assert StackSettings().policy_checkpoint() == str(tmp_path)


def test_the_shipped_checkpoint_loads():
    import torch

    from cbfocus.planner.skills import SKILLS
    from cbfocus.policy.checkpoint import build_net, load_checkpoint
    from cbfocus.sim.registry import TRAINING, bindings

    ck = load_checkpoint(SHIPPED_CHECKPOINT)
    assert ck.config.preset == "cpu" and ck.meta["step"] > 0
    assert set(ck.meta["texts"]) == {SKILLS[s].text(**bindings(s)) for s in TRAINING}   # the 13 skills' texts
    net = build_net(ck)
    assert all(p.dtype == torch.float32 for p in net.parameters())   # float16 on disk, float32 in use


def test_model_files_are_confined_to_the_model_folders(tmp_path, monkeypatch):
    """With CBF_MODEL_DIRS set, a checkpoint or segmenter path outside those folders, by name, by
    `..` or through a symlink, is refused naming its variable; inside, it is served as given."""
    import os

    import pytest

    from services.common.settings import ModelPathError

    inside, outside = tmp_path / "models", tmp_path / "elsewhere"
    (inside / "ck").mkdir(parents=True)
    outside.mkdir()
    (inside / "link").symlink_to(outside)
    for k in ("CBF_CHECKPOINT", "CBF_MODEL_DIRS", "CBF_SEGMENTER", "CBF_SEGMENTER_CHECKPOINT"):
        monkeypatch.delenv(k, raising=False)
    dirs = os.pathsep.join([str(inside), str(SHIPPED_CHECKPOINT.parent)])
    assert StackSettings(model_dirs=dirs, checkpoint=str(inside / "ck")).policy_checkpoint() == str(inside / "ck")
    assert StackSettings(model_dirs=dirs).policy_checkpoint() == str(SHIPPED_CHECKPOINT)
    for bad in (str(outside), str(inside / ".." / "elsewhere"), str(inside / "link"), "/etc"):
        with pytest.raises(ModelPathError, match="CBF_CHECKPOINT=.*outside the model folders"):
            StackSettings(model_dirs=dirs, checkpoint=bad).policy_checkpoint()
    with pytest.raises(ModelPathError, match="resolves to"):
        StackSettings(model_dirs=dirs, checkpoint=str(inside / "link")).policy_checkpoint()
    with pytest.raises(ModelPathError, match="CBF_SEGMENTER_CHECKPOINT"):
        StackSettings(model_dirs=dirs, segmenter="learned", segmenter_checkpoint=str(outside)).model_paths()
    with pytest.raises(ModelPathError, match="the shipped checkpoint"):
        StackSettings(model_dirs=str(inside)).policy_checkpoint()
    assert StackSettings(checkpoint=str(outside)).policy_checkpoint() == str(outside)   # unset: anywhere


def test_the_launcher_refuses_a_model_outside_the_folders_before_starting(tmp_path):
    import os
    import subprocess
    import sys

    from tests.stack import PORT_VARS, free_ports

    env = {**os.environ, **dict(zip(PORT_VARS, map(str, free_ports(len(PORT_VARS))))),
           "CBF_MODEL_DIRS": str(tmp_path / "models"), "CBF_CHECKPOINT": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "services.launch"], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "CBF_CHECKPOINT=" in r.stderr and "outside the model folders" in r.stderr, r.stderr
    assert "started" not in r.stdout   # nothing was started
