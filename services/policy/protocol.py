from __future__ import annotations

from typing import Literal

from pydantic import Field

from services.common.protocol import NDArray, StrictModel


class PredictRequest(StrictModel):
    features: NDArray = Field(description="(t, G) graph features of the last t <= T_o frames, oldest first")
    states: NDArray = Field(description="(t, S) robot states of the same frames")
    text: str = Field(min_length=1, max_length=1000, description="sub-goal text")
    sampler: Literal["ddpm", "ddim"] | None = None
    steps: int | None = Field(None, ge=1, le=1000)
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


class PredictResponse(StrictModel):
    actions: NDArray
    executable: NDArray
    sampler: str
    steps: int
    checkpoint_id: str
    action_smoothing: int = 1        # the filter's width along the joint targets (PolicyInfo.action_smoothing)
    texts_digest: str = ""           # of the skill texts the planner conditions on (PolicyInfo.skill_texts)
    timing_ms: dict[str, float] = {}
