"""Preparing SAPIEN's Vulkan driver is an explicit step: importing the scenes starts no
process of ours and never reaches apt-get; ``setup()`` and ``python -m cbfocus.sim setup`` do
the work."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cbfocus.sim import setup as S

ROOT = Path(__file__).resolve().parents[2]

# Records every process started in this interpreter and who started it: the innermost frame
# outside the standard library. Third-party imports start their own (sapien's ctypes
# find_library runs ldconfig -p): those are not ours; one started from src/cbfocus is.
IMPORT_SCENES = r"""
import json, os, subprocess, sys, sysconfig, traceback, warnings
src = os.path.join(sys.argv[1], "src", "cbfocus") + os.sep
stdlib = sysconfig.get_paths()["stdlib"] + os.sep
calls = []
def record(args):
    frames = [f.filename for f in traceback.extract_stack() if not f.filename.startswith(("<", stdlib))]
    caller = frames[-1] if frames else "?"
    calls.append({"args": args if isinstance(args, (str, list)) else str(args), "caller": caller,
                  "ours": caller.startswith(src)})
popen, system = subprocess.Popen.__init__, os.system
def spy_popen(self, args, *a, **k):
    record(args)
    return popen(self, args, *a, **k)
def spy_system(cmd):
    record(cmd)
    return system(cmd)
subprocess.Popen.__init__, os.system = spy_popen, spy_system
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    import cbfocus.sim.tasks
    from mani_skill.utils.registration import REGISTERED_ENVS
print(json.dumps({"calls": calls, "vk": os.environ.get("VK_ICD_FILENAMES"), "registered": "CBF-PutIntoBin-v1" in REGISTERED_ENVS,
                  "warnings": [str(x.message) for x in w if "Vulkan" in str(x.message)]}))
"""


def _import_scenes(tmp_path: Path, cache: Path, **env) -> dict:
    # apt-get and dpkg-deb first on PATH are tripwires: they leave a mark and fail
    bin_ = tmp_path / "bin"
    bin_.mkdir(exist_ok=True)
    for tool in ("apt-get", "dpkg-deb"):
        (bin_ / tool).write_text(f"#!/bin/sh\ntouch {tmp_path}/ran-{tool}\nexit 1\n")
        (bin_ / tool).chmod(0o755)
    e = {k: v for k, v in os.environ.items() if k != "VK_ICD_FILENAMES"}
    e.update(CBF_CACHE=str(cache), PATH=f"{bin_}{os.pathsep}{os.environ.get('PATH', '')}", OMP_NUM_THREADS="1", **env)
    out = subprocess.run([sys.executable, "-c", IMPORT_SCENES, str(ROOT)], capture_output=True, text=True,
                         timeout=300, env=e, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    assert not list(tmp_path.glob("ran-*")), "importing the scenes ran apt-get or dpkg-deb"
    assert rec["registered"]
    return rec


def test_import_without_the_driver_starts_nothing_and_warns(tmp_path):
    cache = tmp_path / "empty_cache"
    cache.mkdir()
    rec = _import_scenes(tmp_path, cache)
    assert [c for c in rec["calls"] if c["ours"]] == [], rec["calls"]
    assert not any("setup_vulkan" in json.dumps(c["args"]) or "apt-get" in json.dumps(c["args"]) for c in rec["calls"])
    assert rec["vk"] is None
    assert rec["warnings"] and "make sim-setup" in rec["warnings"][0]
    assert list(cache.iterdir()) == []            # nothing unpacked, nothing created


def test_import_with_the_driver_only_sets_the_environment(tmp_path):
    icd = tmp_path / "cache" / "vulkan" / "lvp_icd.json"
    icd.parent.mkdir(parents=True)
    icd.write_text("{}")
    rec = _import_scenes(tmp_path, tmp_path / "cache")
    assert [c for c in rec["calls"] if c["ours"]] == [], rec["calls"]
    assert rec["vk"] == str(icd) and rec["warnings"] == []


def test_prepare_keeps_a_given_driver(tmp_path, monkeypatch):
    monkeypatch.setenv("CBF_CACHE", str(tmp_path))
    monkeypatch.setenv("VK_ICD_FILENAMES", "/somewhere/nvidia_icd.json")
    assert S.prepare() is True and os.environ["VK_ICD_FILENAMES"] == "/somewhere/nvidia_icd.json"
    assert S.setup(script=tmp_path / "never_run.sh") is None


def _script(tmp_path: Path, body: str) -> Path:
    script = tmp_path / "setup_vulkan.sh"
    script.write_text("#!/usr/bin/env bash\nset -e\n" + body)
    return script


def test_setup_runs_the_script_once(tmp_path, monkeypatch):
    monkeypatch.setenv("CBF_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    script = _script(tmp_path, 'mkdir -p "$CBF_CACHE/vulkan"; echo run >> "$CBF_CACHE/runs"; '
                               'echo "{}" > "$CBF_CACHE/vulkan/lvp_icd.json"\n')
    icd = tmp_path / "cache" / "vulkan" / "lvp_icd.json"
    assert S.setup(script=script) == icd and os.environ["VK_ICD_FILENAMES"] == str(icd)
    monkeypatch.delenv("VK_ICD_FILENAMES")
    assert S.setup(script=script) == icd                      # unpacked already: the script does not run again
    assert (tmp_path / "cache" / "runs").read_text().split() == ["run"]


def test_setup_failure_names_the_fix(tmp_path, monkeypatch):
    monkeypatch.setenv("CBF_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    script = _script(tmp_path, 'echo "no Debian mirror found in /etc/apt" >&2; exit 1\n')
    with pytest.raises(RuntimeError, match="no Debian mirror found") as exc:
        S.setup(script=script)
    assert "VK_ICD_FILENAMES" in str(exc.value) and "VK_ICD_FILENAMES" not in os.environ


def test_cli_setup_step(tmp_path):
    icd = tmp_path / "vulkan" / "lvp_icd.json"
    icd.parent.mkdir(parents=True)
    icd.write_text("{}")
    env = {k: v for k, v in os.environ.items() if k != "VK_ICD_FILENAMES"}
    env.update(CBF_CACHE=str(tmp_path), OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-m", "cbfocus.sim", "setup"], capture_output=True, text=True,
                         timeout=120, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"VK_ICD_FILENAMES={icd}"
