"""The policy types this library knows: one line per type in :data:`BUILTIN`, types of other
packages through ``CBF_POLICY_TYPES`` or :func:`register_policy_type`.

A type's package exposes ``POLICY_TYPE``, a :class:`PolicyType`: its name, the observation it is
served (:data:`OBSERVATIONS`) and how its network is built from a
:class:`~cbfocus.config.PolicyConfig`. A package is imported only when its type is asked for.
"""

from __future__ import annotations

import importlib
import os
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from torch import nn

    from cbfocus.config import PolicyConfig

# what the stack hands a policy type each frame: the focused scene graph (the perception and
# graph services build it), the camera's RGB, or the whole scene's points (no segmentation)
OBSERVATIONS = ("graph", "rgb", "points")

# type name -> the package that defines it (one line per policy type)
BUILTIN: dict[str, str] = {
    "scene_graph": "cbfocus.policies.scene_graph",
    "dp3": "cbfocus.policies.dp3",
}
ENV = "CBF_POLICY_TYPES"   # "name=package[,name=package...]": types of packages outside this library
NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")   # PolicyConfig.type's pattern
_REGISTERED: dict[str, str] = {}


class UnknownPolicyType(ValueError):
    """A policy type no registry entry names, or whose package does not define it."""


@dataclass(frozen=True)
class PolicyType:
    name: str
    observation: str                                  # one of OBSERVATIONS
    build_net: Callable[["PolicyConfig"], "nn.Module"]  # the network of a config (seeded by the caller)
    description: str = ""
    # the type's own settings on a config the trainer made from a preset and a store (e.g. DP3's
    # one node, no edges); the identity for a type that takes the config as it is
    configure: Callable[["PolicyConfig"], "PolicyConfig"] | None = None

    def configured(self, cfg: "PolicyConfig") -> "PolicyConfig":
        """``cfg`` with this type's name and own settings."""
        cfg = cfg.model_copy(update={"type": self.name}) if cfg.type != self.name else cfg
        return self.configure(cfg) if self.configure is not None else cfg

    def __post_init__(self) -> None:
        if not NAME.match(self.name):
            raise ValueError(f"a policy type's name is lower-case letters, digits and _, got {self.name!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"policy type {self.name!r}: observation must be one of {OBSERVATIONS}, "
                             f"got {self.observation!r}")


def _from_env() -> dict[str, str]:
    out = {}
    for item in filter(None, (s.strip() for s in os.environ.get(ENV, "").split(","))):
        name, sep, module = item.partition("=")
        if not sep or not NAME.match(name.strip()) or not module.strip():
            raise UnknownPolicyType(f"{ENV} entries are name=package, got {item!r}")
        if name.strip() in BUILTIN:
            raise UnknownPolicyType(f"{ENV} cannot redefine this library's policy type {name.strip()!r}")
        out[name.strip()] = module.strip()
    return out


def _table() -> dict[str, str]:
    return {**BUILTIN, **_from_env(), **_REGISTERED}


def policy_types() -> list[str]:
    """The names of every policy type known here (none of their packages is imported)."""
    return sorted(_table())


def register_policy_type(name: str, module: str) -> None:
    """Make the policy type ``name`` of package ``module`` known to this process."""
    if not NAME.match(name):
        raise ValueError(f"a policy type's name is lower-case letters, digits and _, got {name!r}")
    if name in BUILTIN:
        raise ValueError(f"{name!r} is this library's own policy type: register another name")
    _REGISTERED[name] = module


def get_policy_type(name: str) -> PolicyType:
    """The policy type ``name``, its package imported; :class:`UnknownPolicyType` names the known ones."""
    table = _table()
    if name not in table:
        raise UnknownPolicyType(f"unknown policy type {name!r}; known: {', '.join(sorted(table))} "
                                f"(register another with {ENV}=name=package)")
    try:
        module = importlib.import_module(table[name])
    except Exception as exc:   # noqa: BLE001 - whatever a package's import raises, said as this type's
        raise UnknownPolicyType(f"policy type {name!r}: cannot import its package {table[name]!r} "
                                f"({type(exc).__name__}: {exc})") from None
    pt = getattr(module, "POLICY_TYPE", None)
    if not isinstance(pt, PolicyType) or pt.name != name:
        raise UnknownPolicyType(f"policy type {name!r}: package {table[name]!r} does not define POLICY_TYPE "
                                f"as a PolicyType named {name!r}")
    return pt


def build_policy_net(cfg: "PolicyConfig") -> "nn.Module":
    """The network of ``cfg``'s policy type (``cfg.type``), built from ``cfg``."""
    return get_policy_type(cfg.type).build_net(cfg)
