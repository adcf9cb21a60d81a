"""The client distribution (clients/pyproject.toml) installs alone: its wheel holds only the
clients and cbfocus.wire, requires only httpx, msgpack and numpy, and imports without torch,
fastapi, pydantic or the rest of cbfocus."""

import email
import importlib.util
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
IGNORE = shutil.ignore_patterns("__pycache__", "build", "*.egg-info")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The client wheel, built offline from a copy of the checkout (the build writes build/ and
    an egg-info next to its pyproject; the copy keeps them out of the working tree)."""
    if importlib.util.find_spec("setuptools") is None:
        pytest.skip("setuptools is needed to build the client wheel offline")
    tmp = tmp_path_factory.mktemp("client_wheel")
    shutil.copytree(ROOT / "clients", tmp / "src_tree" / "clients", ignore=IGNORE)
    shutil.copytree(ROOT / "src", tmp / "src_tree" / "src", ignore=IGNORE)
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                          "-q", "-w", str(tmp / "dist"), str(tmp / "src_tree" / "clients")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    (whl,) = (tmp / "dist").glob("compose_by_focus_client-*.whl")
    return whl


def test_wheel_holds_only_the_clients_and_the_wire_module(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    code = sorted(n for n in names if ".dist-info/" not in n)
    clients = sorted(f"clients/{p.name}" for p in (ROOT / "clients").glob("*.py"))
    assert code == sorted(clients + ["cbfocus/__init__.py", "cbfocus/wire.py"])
    assert not any(n.startswith("harness/") for n in names)   # the evaluation harness needs the simulator
    # the wire module is the library's own file, not a copy
    assert zipfile.ZipFile(wheel).read("cbfocus/wire.py") == (ROOT / "src" / "cbfocus" / "wire.py").read_bytes()


def test_wheel_requires_only_httpx_msgpack_numpy(wheel):
    with zipfile.ZipFile(wheel) as z:
        (meta,) = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
        msg = email.message_from_bytes(z.read(meta))
    reqs = msg.get_all("Requires-Dist") or []
    base = sorted(r.split(">")[0].split("<")[0].split("=")[0].strip() for r in reqs if "extra ==" not in r)
    assert base == ["httpx", "msgpack", "numpy"]
    assert not any("extra ==" in r for r in reqs), reqs   # the simulator comes with the harness, in the main package
    assert msg["Name"] == "compose-by-focus-client"


BLOCKED = ("torch", "torchvision", "fastapi", "starlette", "pydantic", "pydantic_core", "uvicorn", "services", "harness",
           "cv2", "gymnasium", "mani_skill", "sapien")

IMPORT_CHECK = r"""
import sys, zipfile
site, blocked = sys.argv[1], set(sys.argv[2].split(","))
zipfile.ZipFile(sys.argv[3]).extractall(site)
# the checkout's editable finder and the working directory must not supply cbfocus or clients
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__module__", "")
                    and "editable" not in getattr(f, "__name__", "")]
sys.path[:] = [site] + [p for p in sys.path if p not in ("", ".")]


class Block:
    @staticmethod
    def find_spec(name, path=None, target=None):
        top = name.partition(".")[0]
        if top in blocked or (top == "cbfocus" and name not in ("cbfocus", "cbfocus.wire")):
            raise ImportError(f"the client imported {name}")
        return None


sys.meta_path.insert(0, Block)
import numpy as np
import clients, clients.__main__, clients.broker, clients.client
from clients import ActionChunkBroker, AsyncFocusClient, FocusClient
from cbfocus import wire

assert clients.__file__.startswith(site) and wire.__file__.startswith(site), (clients.__file__, wire.__file__)
a = np.arange(6, dtype=np.float32).reshape(2, 3)
assert (wire.unpackb(wire.packb({"a": a}))["a"] == a).all()
assert (wire.loads_json(wire.dumps_json(a)) == a).all()


def planner(request):   # a stand-in for the planner's /act, on the client's own httpx and wire
    body = wire.unpackb(request.content)
    assert request.url.path == "/act" and body["observation"]["q"].shape == (7,)
    out = {"episode_id": body["episode_id"], "step": body["step"], "actions": np.zeros((8, 7), np.float32),
           "sub_goal_index": 0, "sub_goal": "pick", "sub_goal_done": False, "episode_done": False}
    return httpx.Response(200, content=wire.packb(out), headers={"content-type": "application/msgpack"})


import httpx
with FocusClient("http://planner") as c:
    c.http = httpx.Client(base_url="http://planner", transport=httpx.MockTransport(planner))
    r = c.act("ep", 0, {"q": np.zeros(7, np.float32)})
assert r.actions.shape == (8, 7) and r.sub_goal == "pick", r
loaded = sorted(m for m in sys.modules if m.partition(".")[0] in blocked or m.startswith("cbfocus."))
assert loaded == ["cbfocus.wire"], loaded
print("ok")
"""


def test_client_imports_without_the_stack(wheel, tmp_path):
    out = subprocess.run([sys.executable, "-c", IMPORT_CHECK, str(tmp_path / "site"), ",".join(BLOCKED), str(wheel)],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stdout + out.stderr
