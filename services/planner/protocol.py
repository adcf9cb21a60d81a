from __future__ import annotations

from pydantic import Field

from cbfocus.planner.plan import Plan
from cbfocus.policy.info import PolicyInfo
from cbfocus.runner import SubGoalResult
from services.common.protocol import NDArray, StrictModel
from services.common.observation import CameraFrameIn, GripperIn


class EpisodeRequest(StrictModel):
    instruction: str = Field(min_length=1, max_length=2000)
    episode_id: str | None = Field(None, min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.\-]+$")
    observation: "ObservationIn | None" = Field(None, description=(
        "the first observation: the plan is made from its scene (every object, its colour, the relations)"))
    scene_objects: list[str] | None = Field(None, max_length=64, description=(
        "names of the objects in the scene, when no observation is given (a plan from names alone)"))
    return_to_start: bool | None = Field(None, description=(
        "between sub-goals, drive the arm back to the joints of the episode's first observation before the next "
        "sub-goal starts; unset: the planner's setting (CBF_RETURN_TO_START)"))


class EpisodeResponse(StrictModel):
    episode_id: str
    plan: Plan
    scene: dict | None = Field(None, description=(
        "the scene the plan was made from: {objects: [{name, color, centroid}], edges: [[src, relation, dst]]}"))


class ObservationIn(StrictModel):
    frames: list[CameraFrameIn] = Field(min_length=1, max_length=8)
    robot_state: NDArray = Field(description="(S,) joint state")
    gripper: GripperIn
    goals: dict[str, list[float]] = Field(default_factory=dict, description="object -> straight-line goal, for 'blocking'")


class ActRequest(StrictModel):
    episode_id: str = Field(min_length=1, max_length=128)
    step: int = Field(ge=0, le=2**63 - 1)
    observation: ObservationIn
    sampler: str | None = None
    steps: int | None = Field(None, ge=1, le=1000)
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


class PlannerMetadata(PolicyInfo):
    """The served policy's :class:`~cbfocus.policy.info.PolicyInfo`, as the policy service
    describes it, and what this planner adds."""

    mode: str                        # "http" or "embedded"
    decomposer: str
    return_to_start: bool = True     # the arm goes back to the episode's first joint positions between sub-goals
    # and opens the hand on the way back after a failed sub-goal (an older planner that does not
    # name it held the hand)
    release_after_failure: bool = False
    retry_failed: bool = False       # each failed sub-goal tried once more after the plan's last (not the paper's)
    segmenter: str = "oracle"        # where the object masks come from (CBF_SEGMENTER): oracle ids or a model
    masks_warning: str = Field("", description=(
        "set when the served segmenter is another kind than the one whose masks the policy was trained on"))


class FocusNode(StrictModel):
    name: str
    role: str
    centroid: list[float] | None     # world frame, metres; None when the node has no points
    points: int
    mask_area: int
    from_memory: bool = False        # no camera showed it in this frame: node memory carried its points


class FocusEdge(StrictModel):
    src: str
    relation: str
    dst: str


class ActResponse(StrictModel):
    episode_id: str
    step: int
    actions: NDArray                 # (n_action_steps, action_dim); (0, action_dim) once the episode is done
    sub_goal_index: int
    sub_goal: str | None
    sub_goal_done: bool              # a sub-goal ended at this step
    episode_done: bool
    policy_text: str | None = None   # the text the policy was conditioned on: the atomic skill's training text
    graph_key: str | None = None
    completion: str | None = None    # why the last sub-goal ended
    history_steps: list[int] = []    # the steps of the frames the policy saw (oldest first)
    feature_cached: bool | None = None   # the focused graph's GAT feature was a cache hit
    focus: list[FocusNode] = []      # the focused graph's nodes the chunk was predicted from (what to draw)
    focus_edges: list[FocusEdge] = []
    timing_ms: dict[str, float] = {}


class EpisodeStatus(StrictModel):
    episode_id: str
    instruction: str
    plan: Plan
    sub_goal_index: int
    episode_done: bool
    last_step: int
    results: list[SubGoalResult]
    score: float                     # fraction of sub-goals achieved
    state_backend: str
    return_to_start: bool = True     # the arm goes back to its first pose between this episode's sub-goals


EpisodeRequest.model_rebuild()
__all__ = ["ActRequest", "ActResponse", "EpisodeRequest", "EpisodeResponse", "EpisodeStatus", "ObservationIn",
           "SubGoalResult"]
