"""No pickle anywhere: not on the wire, not in caches, not in checkpoints or results. The code is
scanned for every way Python pickles (the pickle family of modules, ``torch.save``, ``torch.load``
without ``weights_only=True``, numpy's ``allow_pickle``), and every tracked file for pickle's
bytes (a pickle stream, or a zip holding one, as ``torch.save`` writes)."""

import re
import subprocess
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE = ("src", "services", "clients", "bench", "scripts")
# every way a Python program pickles; torch.load is allowed only as the restricted unpickler
# (weights_only=True: tensors and plain containers, no code), for a user's open_clip weights
FORBIDDEN = [
    (re.compile(r"^\s*(from\s+(c?pickle|dill|cloudpickle|joblib|shelve|marshal)\b|import\s+[\w\s,.]*\b"
                r"(c?pickle|dill|cloudpickle|joblib|shelve|marshal)\b)", re.M), "a pickling module"),
    (re.compile(r"(__import__|import_module)\(\s*[\"'](c?pickle|dill|cloudpickle|joblib|shelve)"), "a pickling module"),
    (re.compile(r"\btorch\.save\("), "torch.save (a pickle)"),
    (re.compile(r"allow_pickle\s*=\s*True"), "numpy's allow_pickle"),
    (re.compile(r"\bpickle\.(dumps?|loads?)\("), "pickle"),
    (re.compile(r"\.to_pickle\(|read_pickle\("), "pandas pickles"),
]
TORCH_LOAD = re.compile(r"\btorch\.load\(")
PICKLE_PROTOCOL = re.compile(rb"^\x80[\x02-\x05]")   # a pickle stream's first bytes (protocols 2-5)


def _tracked() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [ROOT / p for p in out.decode().split("\0") if p]


def test_the_code_never_pickles():
    found = []
    for f in (p for d in CODE for p in (ROOT / d).rglob("*.py")):
        text = f.read_text()
        found += [f"{f.relative_to(ROOT)}: {why}" for rx, why in FORBIDDEN if rx.search(text)]
        found += [f"{f.relative_to(ROOT)}: torch.load without weights_only=True"   # within the call's first lines
                  for m in TORCH_LOAD.finditer(text) if "weights_only=True" not in text[m.end():m.end() + 300]]
    assert not found, found


def test_no_tracked_file_is_a_pickle():
    found = []
    for f in _tracked():
        if not f.is_file():
            continue
        with open(f, "rb") as fh:
            head = fh.read(4)
        if PICKLE_PROTOCOL.match(head):
            found.append(f"{f.relative_to(ROOT)}: a pickle stream")
        elif head == b"\x93NUM":   # numpy's .npy, which pickles object arrays
            found.append(f"{f.relative_to(ROOT)}: a .npy file (object arrays inside are pickles)")
        elif head == b"PK\x03\x04" and zipfile.is_zipfile(f):   # torch.save's zip: data.pkl inside
            with zipfile.ZipFile(f) as z:
                if any(n.endswith((".pkl", ".npy")) for n in z.namelist()):
                    found.append(f"{f.relative_to(ROOT)}: a zip holding a pickle or .npy (torch.save, np.savez)")
    assert not found, found


def test_the_scan_finds_what_it_looks_for(tmp_path):
    """The patterns match the forms they forbid (a scan that can fail)."""
    bad = ["import pickle", "import os, pickle", "from joblib import dump", "torch.save(net.state_dict(), 'x.pt')",
           "np.load(p, allow_pickle=True)", "pickle.loads(b)", "__import__('pickle')"]
    for line in bad:
        assert any(rx.search(line) for rx, _ in FORBIDDEN), line
    assert not any(rx.search("import picklerick_free_module") for rx, _ in FORBIDDEN)
    assert TORCH_LOAD.search("torch.load(f, map_location='cpu')")
    import pickle

    assert PICKLE_PROTOCOL.match(pickle.dumps({"a": 1}, protocol=4)[:4])
    assert not PICKLE_PROTOCOL.match(b"{\"fo")
