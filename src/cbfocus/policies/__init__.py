"""Policy types as plug-ins. A checkpoint's ``config.json`` names its ``type``; each type lives in
its own package (``cbfocus/policies/<type>/``) and :mod:`cbfocus.policies.registry` maps the
name to it, as LeRobot's policy factory does. The trainer, the checkpoints, the release and the
services find a type's network and observation there, with no ``if type ==`` elsewhere."""

from cbfocus.policies.registry import (
    OBSERVATIONS, PolicyType, UnknownPolicyType, build_policy_net, get_policy_type, policy_types, register_policy_type,
)

__all__ = ["OBSERVATIONS", "PolicyType", "UnknownPolicyType", "build_policy_net", "get_policy_type", "policy_types",
           "register_policy_type"]
