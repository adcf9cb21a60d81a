"""``PolicyInfo``: the one description of a served policy.

The policy service answers ``GET /metadata`` with it as it is, the planner reads it back with
``PolicyInfo.model_validate`` and extends it with its own fields (``PlannerMetadata``), and the
episode runner takes from it what it needs of the policy behind its stages: the history spacing,
the point count, the skill texts, the sampling. No field is copied by hand anywhere else.
"""

from __future__ import annotations

import hashlib
import json
from functools import cached_property
from typing import Any, Mapping

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, computed_field, model_validator

from cbfocus.config import PolicyConfig, WorkspaceConfig, history_offsets

ORACLE_MASKS = "oracle"


def texts_digest(skill_texts: Mapping[str, str]) -> str:
    """A short digest of a policy's skill texts ("" for none): the planner compares it with the
    policy's answers, so a policy re-released on the same weights with other texts is noticed."""
    if not skill_texts:
        return ""
    doc = json.dumps(dict(sorted(skill_texts.items())), ensure_ascii=False, separators=(",", ":"))
    return hashlib.sha256(doc.encode()).hexdigest()[:12]


def sampling_label(sampler: str, steps: int, action_smoothing: int = 1) -> str:
    """``"ddim 1 step(s)"``, with ``", joint targets smoothed over K actions"`` when they are."""
    label = f"{sampler} {steps} step(s)"
    return label + (f", joint targets smoothed over {action_smoothing} actions" if action_smoothing > 1 else "")


def masks_of(meta: Mapping[str, Any]) -> str:
    """The segmenter whose masks a checkpoint's training frames had, from its ``meta``:
    ``"oracle"`` (the simulator's ids, also for a checkpoint that does not say) or the learned
    segmenter's name and weights id (``"learned d85ca6786fdeafcb"``)."""
    seg = meta.get("segmenter")
    if not isinstance(seg, Mapping) or not seg.get("name"):
        return ORACLE_MASKS
    return " ".join(str(seg[k]) for k in ("name", "weights") if seg.get(k))


class PolicyInfo(BaseModel):
    """What a served policy is: its checkpoint, its shapes, how it samples, the texts it was
    trained with and the masks its training frames had."""

    # fields added later are read with their defaults from a service that does not send them, and
    # a policy service from before this description (its step count under "steps", perhaps no
    # obs_stride) is read too; the planner's extension (PlannerMetadata) reads back as a PolicyInfo
    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True)

    type: str = Field("scene_graph", description="the policy type (the checkpoint's config.json names it)")
    observation: str = Field("graph", description=(
        "what the stack serves this policy type each frame: 'graph' (the focused scene graph), 'rgb' or 'points'"))
    workspace: WorkspaceConfig | None = Field(None, description=(
        "a 'points' policy's crop of the whole scene (world metres), which perception repeats at serving"))
    checkpoint_id: str = Field(description="the start of the sha256 of the checkpoint's weights file")
    fresh: bool = Field(False, description="untrained, seeded weights: no checkpoint was given")
    preset: str = "cpu"
    backend: str = "torch"
    state_dim: int
    action_dim: int
    graph_feature_dim: int = 0
    horizon: int = 0
    n_obs_steps: int
    n_action_steps: int
    obs_stride: int
    max_nodes: int = 0
    points_per_node: int
    sampler: str = Field(description="the served reverse diffusion (a request may ask for another)")
    denoise_steps: int = Field(validation_alias=AliasChoices("denoise_steps", "steps"))
    prediction_type: str = "sample"
    text_encoder: str = "minilm"
    action_smoothing: int = Field(1, description=(
        "the width of the binomial filter run along each chunk's joint targets before it is answered (1: none)"))
    skill_texts: dict[str, str] = Field(default_factory=dict, description=(
        "the text each atomic skill was trained with; a sub-goal of one of these skills is conditioned on it, "
        "whatever objects it binds (the focus carries the binding)"))
    masks: str = Field(ORACLE_MASKS, min_length=1, description=(
        "the segmenter whose masks the training frames had: 'oracle' (the simulator's ids) or a learned "
        "segmenter's name and weights id"))

    @model_validator(mode="before")
    @classmethod
    def _stride_of_older_services(cls, data):
        if isinstance(data, dict) and data.get("obs_stride") is None and "n_action_steps" in data:
            data = {**data, "obs_stride": data["n_action_steps"]}   # the spacing before it was configurable
        return data

    @classmethod
    def of(cls, cfg: PolicyConfig, checkpoint_id: str, skill_texts: Mapping[str, str] | None = None, *,
           backend: str = "torch", fresh: bool = False, masks: str = ORACLE_MASKS) -> "PolicyInfo":
        from cbfocus.policies.registry import get_policy_type

        observation = get_policy_type(cfg.type).observation
        return cls(type=cfg.type, observation=observation, checkpoint_id=checkpoint_id,
                   workspace=cfg.workspace if observation == "points" else None, fresh=fresh, preset=cfg.preset, backend=backend,
                   state_dim=cfg.state_dim, action_dim=cfg.action_dim, graph_feature_dim=cfg.gat.out_dim,
                   horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps,
                   obs_stride=cfg.obs_stride, max_nodes=cfg.gat.max_nodes, points_per_node=cfg.points_per_node,
                   sampler=cfg.diffusion.sampler, denoise_steps=cfg.diffusion.num_inference_steps,
                   prediction_type=cfg.diffusion.prediction_type, text_encoder=cfg.text.encoder,
                   action_smoothing=cfg.action_smoothing, skill_texts=dict(skill_texts or {}), masks=masks)

    @computed_field(description="how a chunk is made, in the words an evaluation records ('ddim 1 step(s)')")
    @property
    def sampling(self) -> str:
        return sampling_label(self.sampler, self.denoise_steps, self.action_smoothing)

    @computed_field(description="'skill text' when skill_texts is not empty, else 'sub-goal text'")
    @property
    def conditioning(self) -> str:
        return "skill text" if self.skill_texts else "sub-goal text"

    @cached_property
    def texts_digest(self) -> str:
        return texts_digest(self.skill_texts)   # checked on every chunk: computed once

    def history_offsets(self) -> tuple[int, ...]:
        return history_offsets(self.n_obs_steps, self.obs_stride)   # the training sampler's

    def conditioning_text(self, sub_goal) -> str:
        """The text the policy is conditioned on for ``sub_goal``: its atomic skill's training
        text when the policy knows the skill, else the sub-goal's own text."""
        return self.skill_texts.get(sub_goal.skill, sub_goal.text)

    def segmenter_mismatch(self, segmenter: str) -> str:
        """A warning when the stack's segmenter (``CBF_SEGMENTER``: oracle, learned, …) is another
        kind than the one whose masks this policy was trained on ("" when they agree). Only the
        kind is compared: the planner does not see a learned segmenter's weights."""
        if self.observation == "points":   # no masks: the whole scene's points, whatever segments the focus
            return ""
        trained = (self.masks.split() or [ORACLE_MASKS])[0]
        if trained == segmenter:
            return ""
        return (f"the policy {self.checkpoint_id} was trained on masks from the {self.masks} segmenter, and the "
                f"stack segments with CBF_SEGMENTER={segmenter}: its focus differs from the one it learned, so "
                f"expect lower scores; serve a policy trained on this segmenter's masks")
