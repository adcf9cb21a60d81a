"""The policy the graph and policy services share: the configured checkpoint, or a seeded
untrained one (announced loudly) when none is configured."""

from __future__ import annotations

import logging

from cbfocus.policy.policy import FocusPolicy
from services.common.settings import StackSettings

log = logging.getLogger("cbfocus.services")


def load_policy(s: StackSettings) -> FocusPolicy:
    """The configured checkpoint's policy, or a seeded untrained one (its ``untrained`` set)."""
    policy = _load(s)
    clip = policy.cfg.text.open_clip_checkpoint   # a file the checkpoint's config names: confined too
    if clip:
        s.confined(clip, "the checkpoint's text.open_clip_checkpoint")
    policy.serve_batched(s.policy_batch)
    return policy


def _load(s: StackSettings) -> FocusPolicy:
    path = s.policy_checkpoint()
    if path:
        return FocusPolicy.from_checkpoint(path, backend=s.policy_backend, device=s.device)
    log.warning("=" * 72)
    log.warning("NO CHECKPOINT (CBF_CHECKPOINT=%s): using a freshly initialised, UNTRAINED %r policy. "
                "Its actions are meaningless.", s.checkpoint or "unset, none shipped", s.policy_preset)
    log.warning("=" * 72)
    return FocusPolicy.fresh(s.policy_preset, backend=s.policy_backend, device=s.device)
