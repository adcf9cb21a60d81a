from __future__ import annotations

from pydantic import Field

from cbfocus.graph.scene_graph import Role
from cbfocus.relations.vocab import Relation
from services.common.protocol import NDArray, StrictModel


class NodeIn(StrictModel):
    name: str = Field(min_length=1, max_length=128)
    role: Role
    points: NDArray = Field(description="(P, 3) float world points")
    mask_area: int = Field(0, ge=0, le=2**31 - 1)


class EdgeIn(StrictModel):
    src: str
    dst: str
    relation: Relation


class OverlayIn(StrictModel):
    rgb: NDArray = Field(description="(H, W, 3) uint8")
    intrinsics: NDArray
    extrinsics: NDArray


class GraphRequest(StrictModel):
    episode_id: str = Field(min_length=1, max_length=128)
    frame: int = Field(ge=0, le=2**63 - 1)
    sub_goal: str = Field("", max_length=1000)
    nodes: list[NodeIn] = Field(min_length=1, max_length=32)
    edges: list[EdgeIn] = Field(default_factory=list, max_length=1024)
    robot_state: NDArray = Field(description="(S,) robot joint state")
    overlay: OverlayIn | None = Field(None, description="frame for GET /graphs/{key}.png")


class GraphResponse(StrictModel):
    key: str
    digest: str
    stored: bool          # False while Redis is down (the cache is bypassed)


class EncodeRequest(StrictModel):
    key: str | None = Field(None, description="a stored graph")
    graph: GraphRequest | None = Field(None, description="or the graph itself (it is stored too)")


class EncodeResponse(StrictModel):
    key: str
    digest: str
    feature: NDArray
    cached: bool
    checkpoint_id: str
    timing_ms: dict[str, float] = {}
