"""The served checkpoint: the shipped one by default, a configured folder when given, and the
untrained stand-in only when asked for by name."""

from services.common.settings import SHIPPED_CHECKPOINT, StackSettings


def test_checkpoint_choice(monkeypatch, tmp_path):
    monkeypatch.delenv("CBF_CHECKPOINT", raising=False)
    shipped = (SHIPPED_CHECKPOINT / "config.json").is_file()
    assert StackSettings().policy_checkpoint() == (str(SHIPPED_CHECKPOINT) if shipped else None)
    monkeypatch.setenv("CBF_CHECKPOINT", "fresh")
    assert StackSettings().policy_checkpoint() is None
    monkeypatch.setenv("CBF_CHECKPOINT", str(tmp_path))
    assert StackSettings().policy_checkpoint() == str(tmp_path)
