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
