from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from services.common.protocol import NDArray


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


class PredictRequest(_M):
    features: NDArray = Field(description="(t, G) graph features of the last t <= T_o frames, oldest first")
    states: NDArray = Field(description="(t, S) robot states of the same frames")
    text: str = Field(min_length=1, max_length=1000, description="sub-goal text")
    sampler: Literal["ddpm", "ddim"] | None = None
    steps: int | None = Field(None, ge=1, le=1000)
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


class PredictResponse(_M):
    actions: NDArray
    executable: NDArray
    sampler: str
    steps: int
    checkpoint_id: str
    action_smoothing: int = 1        # the filter's width along the joint targets (Metadata.action_smoothing)
    texts_digest: str = ""           # of the skill texts the planner conditions on (Metadata.skill_texts)
    timing_ms: dict[str, float] = {}


class Metadata(_M):
    checkpoint_id: str
    fresh: bool
    preset: str
    backend: str
    sampler: str
    steps: int
    prediction_type: str
    state_dim: int
    action_dim: int
    graph_feature_dim: int
    horizon: int
    n_obs_steps: int
    n_action_steps: int
    max_nodes: int
    points_per_node: int
    obs_stride: int
    text_encoder: str
    action_smoothing: int = Field(1, description=(
        "the width of the binomial filter run along each chunk's joint targets before it is answered (1: none)"))
    skill_texts: dict[str, str] = Field(default_factory=dict, description=(
        "the text each atomic skill was trained with; the planner conditions a sub-goal of that skill on it"))
