"""The README stays true: every setting is in its config table, its commands exist."""

import re
from pathlib import Path

from services.common.settings import StackSettings

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_every_setting_is_documented():
    missing = [f"CBF_{k.upper()}" for k in StackSettings.model_fields if f"`CBF_{k.upper()}`" not in README]
    assert not missing, missing


def test_make_targets_exist():
    targets = set(re.findall(r"^([a-z][a-z-]*):", (ROOT / "Makefile").read_text(), re.M))
    assert {"demo", "test", "up", "bench"} <= targets
    named = set(re.findall(r"`(?:[A-Z_]+=\S+ )*make ([a-z][a-z-]*)", README))
    assert named and named <= targets, named - targets
    assert "make demo" in README and "make test" in README
    assert "make test" in (ROOT / ".ci" / "run").read_text()
