"""The stages of one composed step, as a typed interface, and their in-process implementation.

perceive (segment, lift, sample: nodes) -> relate (typed edges) -> encode (GAT feature of the
focused graph; for a policy type served the whole scene's points, of ``scene_points``' one node)
-> predict (action chunk from the feature history, the robot states and the
atomic skill's text) -> complete (is the sub-goal achieved?). :class:`~cbfocus.runner.episode.EpisodeRunner`
runs them; :class:`LocalStages` calls the library in this process, and the planner service has
an implementation that calls the other services over HTTP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from cbfocus.graph.builder import (
    CameraFrame, FocusObject, GraphBuilder, ScenePointsBuilder, infer_edges, perceive_scene,
)
from cbfocus.graph.scene_graph import Edge, Node, SceneGraph
from cbfocus.planner.completion import CompletionContext, CompletionDetector, CompletionResult, default_detector
from cbfocus.policy.info import PolicyInfo
from cbfocus.relations.base import GripperState


@dataclass
class Observation:
    """One observation of the robot: camera frames, joint state and gripper."""

    frames: list[CameraFrame]
    robot_state: np.ndarray                        # (S,) joint state
    gripper: GripperState | None = None
    tcp_pose: np.ndarray | None = None             # (4, 4) TCP-to-world
    goals: dict[str, np.ndarray] = field(default_factory=dict)   # object -> straight-line goal ("blocking")

    @property
    def rgb(self) -> np.ndarray | None:
        return self.frames[0].rgb if self.frames else None


@dataclass
class Encoded:
    feature: np.ndarray              # (G,) GAT feature of the focused graph
    key: str | None = None           # where the graph was stored, when a stage stores it
    cached: bool = False


@dataclass
class PredictOptions:
    sampler: str | None = None
    steps: int | None = None
    seed: int | None = None


@runtime_checkable
class Stages(Protocol):
    def info(self) -> PolicyInfo: ...

    def perceive(self, obs: Observation, objects: list[FocusObject] | None,
                 scene: list[str] | None = None) -> list[Node]:
        """Nodes of ``objects`` (gripper first); an object no camera sees comes back with no
        points. ``objects=None``: every object of the scene, with colours, leaving out unseen ones.
        ``scene``: the other objects the episode's plan names (the segmenter's prompt)."""

    def relate(self, nodes: list[Node], obs: Observation) -> list[Edge]: ...

    def scene_points(self, obs: Observation) -> Node:
        """The whole scene's points inside the policy's workspace box, as one node, with no
        segmentation: the observation of a ``points`` policy type (DP3)."""

    def encode(self, graph: SceneGraph) -> Encoded: ...

    def predict(self, features: np.ndarray, states: np.ndarray, text: str, options: PredictOptions) -> np.ndarray:
        """The executable actions (n_action_steps, action_dim) for a (T_o, G) feature history."""

    def complete(self, ctx: CompletionContext) -> CompletionResult: ...


def scene_points_builder(info: PolicyInfo) -> ScenePointsBuilder:
    """The ``points`` observation of the policy ``info`` describes: its workspace box and point count."""
    if info.workspace is None:
        raise ValueError(f"the {info.type!r} policy is not served points: it names no workspace")
    return ScenePointsBuilder(info.workspace.lo, info.workspace.hi, info.points_per_node)


class LocalStages:
    """Every stage in this process: a :class:`GraphBuilder` for perception and relations, a
    :class:`~cbfocus.policy.policy.FocusPolicy` for encoding and prediction."""

    def __init__(self, builder: GraphBuilder, policy, detector: CompletionDetector | None = None) -> None:
        if builder.points_per_node != policy.cfg.points_per_node:
            raise ValueError(f"the builder samples {builder.points_per_node} points per node, the policy was "
                             f"trained on {policy.cfg.points_per_node}")
        self.builder, self.policy = builder, policy
        self.detector = detector or default_detector()

    def info(self) -> PolicyInfo:
        return self.policy.info()

    def perceive(self, obs: Observation, objects: list[FocusObject] | None,
                 scene: list[str] | None = None) -> list[Node]:
        width = obs.gripper.width if obs.gripper is not None else 0.08
        if objects is None:
            return perceive_scene(self.builder, obs.frames, tcp_pose=obs.tcp_pose, gripper_width=width).nodes
        return self.builder.perceive(obs.frames, objects, tcp_pose=obs.tcp_pose, gripper_width=width,
                                     missing="empty", scene=scene).nodes

    def relate(self, nodes: list[Node], obs: Observation) -> list[Edge]:
        gripper = obs.gripper if self.builder.include_gripper else None
        return infer_edges(self.builder.relations, nodes, gripper, obs.goals, obs.rgb).edges

    def scene_points(self, obs: Observation) -> Node:
        return scene_points_builder(self.info()).node(obs.frames)

    def encode(self, graph: SceneGraph) -> Encoded:
        feature, cached = self.policy.graph_feature(graph)
        return Encoded(feature, cached=cached)

    def predict(self, features: np.ndarray, states: np.ndarray, text: str, options: PredictOptions) -> np.ndarray:
        return self.policy.predict_from_features(features, states, text, options.sampler, options.steps,
                                                 options.seed).executable

    def complete(self, ctx: CompletionContext) -> CompletionResult:
        return self.detector.check(ctx)
