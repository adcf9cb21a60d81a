"""Checkpoints: a folder with ``config.json`` and ``model.safetensors``. No pickle.

``config.json``::

    {"format": "cbfocus-policy", "version": 1, "type": "scene_graph", "library_version": "...",
     "policy": {...PolicyConfig...}, "relations": [...], "roles": [...],
     "checkpoint_id": "<sha256 prefix of the weights file>", "meta": {...}}

``model.safetensors`` holds the network weights under ``net.*`` and the normalizer under
``normalizer.state.{lo,hi}`` / ``normalizer.action.{lo,hi}`` (and ``normalizer.absolute.{lo,hi}``
for a policy with a per-skill action space: ``PolicyConfig.absolute_skills``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError
from safetensors import SafetensorError
from safetensors.numpy import load_file as np_load
from safetensors.torch import save_file

import cbfocus
from cbfocus.config import PolicyConfig
from cbfocus.graph.scene_graph import ROLES
from cbfocus.policies.registry import UnknownPolicyType, build_policy_net, get_policy_type
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.relations.vocab import RELATIONS

FORMAT = "cbfocus-policy"
VERSION = 1
DEFAULT_TYPE = "scene_graph"   # the policy type of a checkpoint that names none (one from before types)
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


class CheckpointError(RuntimeError):
    pass


@dataclass
class Checkpoint:
    config: PolicyConfig
    state_dict: dict[str, torch.Tensor]
    normalizer: PolicyNormalizer
    checkpoint_id: str
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _digest(path: Path) -> str:
    """A checkpoint's id: the start of its weights file's sha256."""
    return sha256_file(path)[:16]


def save_checkpoint(path: str | os.PathLike, net: torch.nn.Module, config: PolicyConfig,
                    normalizer: PolicyNormalizer, meta: dict[str, Any] | None = None,
                    weights_dtype: torch.dtype = torch.float32) -> str:
    """Write atomically (temp folder, then rename); returns the checkpoint id. ``weights_dtype``
    float16 halves the file (a checkpoint to ship); loading casts the weights back to float32.
    The normalizer stays float32."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-ckpt-", dir=path.parent))
    tensors = {f"net.{k}": (v.detach().cpu().to(weights_dtype) if v.is_floating_point() else v.detach().cpu()).contiguous()
               for k, v in net.state_dict().items()}
    tensors.update({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in normalizer.tensors().items()})
    save_file(tensors, str(tmp / WEIGHTS_FILE))
    cid = _digest(tmp / WEIGHTS_FILE)
    doc = {
        "format": FORMAT, "version": VERSION, "type": config.type, "library_version": cbfocus.__version__,
        "policy": json.loads(config.model_dump_json()),
        "relations": [r.value for r in RELATIONS], "roles": [r.value for r in ROLES],
        "checkpoint_id": cid, "meta": meta or {},
    }
    (tmp / CONFIG_FILE).write_text(json.dumps(doc, indent=2))
    replace_folder(tmp, path)
    return cid


def replace_folder(tmp: Path, path: Path) -> None:
    """Put the finished folder ``tmp`` where ``path`` is: renamed in, the old one (if any) moved
    aside first and removed after, so ``path`` is never half-written."""
    if path.exists():
        old = path.parent / f".old-{path.name}-{os.getpid()}"
        path.rename(old)
        tmp.rename(path)
        shutil.rmtree(old)
    else:
        tmp.rename(path)


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    path = Path(path)
    cfg_file, w_file = path / CONFIG_FILE, path / WEIGHTS_FILE
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {str(path)!r} is not a folder")
    for f in (cfg_file, w_file):
        if not f.is_file():
            raise CheckpointError(f"checkpoint {str(path)!r} lacks {f.name}")
    try:
        doc = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{cfg_file}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_file}: not a {FORMAT} checkpoint")
    if doc.get("version") != VERSION:
        raise CheckpointError(f"{cfg_file}: checkpoint version {doc.get('version')} is not supported "
                              f"(this library reads version {VERSION})")
    kind = doc.get("type", DEFAULT_TYPE)
    if not isinstance(kind, str):
        raise CheckpointError(f"{cfg_file}: the policy type must be a name, got {kind!r}")
    try:
        get_policy_type(kind)
    except UnknownPolicyType as exc:
        raise CheckpointError(f"{cfg_file}: {exc}") from None
    if doc.get("relations") != [r.value for r in RELATIONS] or doc.get("roles") != [r.value for r in ROLES]:
        raise CheckpointError(f"{cfg_file}: relation or role vocabulary differs from this library's")
    try:
        policy = doc["policy"]
        if isinstance(policy, dict) and policy.get("type", kind) != kind:
            raise CheckpointError(f"{cfg_file}: the policy config's type {policy['type']!r} is not the "
                                  f"checkpoint's {kind!r}")
        config = PolicyConfig.model_validate({**policy, "type": kind} if isinstance(policy, dict) else policy)
    except (KeyError, ValidationError) as exc:
        raise CheckpointError(f"{cfg_file}: invalid policy config: {exc}") from None
    try:
        arrays = np_load(str(w_file))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{w_file}: cannot read weights ({exc})") from None
    try:
        normalizer = PolicyNormalizer.from_tensors(arrays)
    except KeyError as exc:
        raise CheckpointError(f"{w_file}: missing normalizer tensor {exc.args[0]}") from None
    if bool(config.absolute_skills) != (normalizer.absolute is not None):
        raise CheckpointError(f"{w_file}: the absolute chunks' normalizer must be there exactly when the config "
                              f"names absolute_skills ({config.absolute_skills})")
    state = {k[4:]: torch.from_numpy(v).float() if np.issubdtype(v.dtype, np.floating) else torch.from_numpy(v)
             for k, v in arrays.items() if k.startswith("net.")}
    cid = doc.get("checkpoint_id") or _digest(w_file)
    return Checkpoint(config, state, normalizer, cid, doc.get("meta") or {}, path)


def build_net(ckpt: Checkpoint):
    """The checkpoint's network (its policy type's, :mod:`cbfocus.policies`), its weights loaded."""
    net = build_policy_net(ckpt.config)
    try:
        missing, unexpected = net.load_state_dict(ckpt.state_dict, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise CheckpointError(f"checkpoint weights do not match the config: {exc}") from None
    if missing or unexpected:
        raise CheckpointError(f"checkpoint weights do not match the config: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}")
    return net.eval()
