"""The stages of one composed step, as a typed interface, and their in-process implementation.

perceive (segment, lift, sample: nodes) -> relate (typed edges) -> encode (GAT feature of the
focused graph) -> predict (action chunk from the feature history, the robot states and the
atomic skill's text) -> complete (is the sub-goal achieved?). :class:`~cbfocus.runner.episode.EpisodeRunner`
runs them; :class:`LocalStages` calls the library in this process, and the planner service has
an implementation that calls the other services over HTTP.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Mapping, Protocol, runtime_checkable

import numpy as np

from cbfocus.config import history_offsets
from cbfocus.graph.builder import CameraFrame, FocusObject, GraphBuilder, infer_edges, perceive_scene
from cbfocus.graph.scene_graph import Edge, Node, SceneGraph
from cbfocus.planner.completion import CompletionContext, CompletionDetector, CompletionResult, default_detector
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


@dataclass(frozen=True)
class PolicyInfo:
    """What the runner needs to know of the policy behind the stages."""

    checkpoint_id: str
    state_dim: int
    action_dim: int
    n_obs_steps: int
    n_action_steps: int
    obs_stride: int
    points_per_node: int
    sampler: str                   # the served reverse diffusion: sampler and step count
    denoise_steps: int
    # the text each atomic skill was trained with; a sub-goal of a skill found here is
    # conditioned on it, whatever objects the sub-goal binds (the focus carries the binding)
    skill_texts: Mapping[str, str] = field(default_factory=dict)
    action_smoothing: int = 1      # the binomial filter's width along the chunk's joint targets (1: none)

    @property
    def sampling(self) -> str:
        """How a chunk is made, in the words an evaluation records (``clients.evaluate``)."""
        return sampling_label(self.sampler, self.denoise_steps, self.action_smoothing)

    def history_offsets(self) -> tuple[int, ...]:
        return history_offsets(self.n_obs_steps, self.obs_stride)   # the training sampler's

    @property
    def texts_digest(self) -> str:
        return texts_digest(self.skill_texts)

    @property
    def conditioning(self) -> str:
        """What the policy's text input is: ``"skill text"`` or ``"sub-goal text"``."""
        return "skill text" if self.skill_texts else "sub-goal text"

    def conditioning_text(self, sub_goal) -> str:
        """The text the policy is conditioned on for ``sub_goal``: its atomic skill's training
        text when the policy knows the skill, else the sub-goal's own text."""
        return self.skill_texts.get(sub_goal.skill, sub_goal.text)

    @classmethod
    def of(cls, cfg, checkpoint_id: str, skill_texts: Mapping[str, str] | None = None) -> "PolicyInfo":
        return cls(checkpoint_id, cfg.state_dim, cfg.action_dim, cfg.n_obs_steps, cfg.n_action_steps, cfg.obs_stride,
                   cfg.points_per_node, cfg.diffusion.sampler, cfg.diffusion.num_inference_steps,
                   dict(skill_texts or {}), cfg.action_smoothing)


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

    def encode(self, graph: SceneGraph) -> Encoded: ...

    def predict(self, features: np.ndarray, states: np.ndarray, text: str, options: PredictOptions) -> np.ndarray:
        """The executable actions (n_action_steps, action_dim) for a (T_o, G) feature history."""

    def complete(self, ctx: CompletionContext) -> CompletionResult: ...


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
        return PolicyInfo.of(self.policy.cfg, self.policy.checkpoint_id, self.policy.skill_texts)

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

    def encode(self, graph: SceneGraph) -> Encoded:
        feature, cached = self.policy.graph_feature(graph)
        return Encoded(feature, cached=cached)

    def predict(self, features: np.ndarray, states: np.ndarray, text: str, options: PredictOptions) -> np.ndarray:
        return self.policy.predict_from_features(features, states, text, options.sampler, options.steps,
                                                 options.seed).executable

    def complete(self, ctx: CompletionContext) -> CompletionResult:
        return self.detector.check(ctx)
