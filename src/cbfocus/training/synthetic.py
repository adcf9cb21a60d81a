"""A small synthetic 3D task for learning tests and the demo: "move the gripper to the
<colour> cube", with a second cube of another colour as distractor.

Point clouds carry geometry only, so the two cubes look alike to the network: only the
focused graph (gripper + the named cube) tells them apart. The unfocused graph has the
gripper and both cubes with the neutral role ``object``, and must rely on the text.
State is the gripper position (3-d) and the action is the next commanded position. Episodes
run through the library's episode runner (:class:`ReachStages`), as the benchmark's do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbfocus.config import PolicyConfig, preset
from cbfocus.graph.scene_graph import Node, Role, SceneGraph
from cbfocus.perception.fps import farthest_point_sample
from cbfocus.perception.gripper import gripper_model_points
from cbfocus.planner.completion import CompletionResult
from cbfocus.planner.plan import FocusObjectSpec, Plan, SubGoal
from cbfocus.planner.predicates import RegionPredicate
from cbfocus.runner import Encoded, EpisodeRunner, Observation, PolicyInfo, PredictOptions, new_episode
from cbfocus.training.dataset import EpisodeInfo, EpisodeStore, Frame

COLORS = ("red", "blue")
CUBE = 0.04
SPEED = 0.025      # metres per step of the scripted expert
SUCCESS_DIST = 0.03
MAX_STEPS = 24


def task_config(**overrides) -> PolicyConfig:
    """The tiny preset sized for this task (3-d state and action)."""
    return preset("tiny", state_dim=3, action_dim=3, **overrides)


def cube_points(center: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    p = rng.uniform(-CUBE / 2, CUBE / 2, size=(4 * n, 3))
    axis = rng.integers(0, 3, size=len(p))
    p[np.arange(len(p)), axis] = np.sign(rng.uniform(-1, 1, size=len(p))) * CUBE / 2
    return farthest_point_sample(p + center, n, seed=int(rng.integers(1 << 30)))


@dataclass
class ReachScene:
    cubes: dict[str, np.ndarray]   # colour -> centre
    target: str                    # colour of the named cube
    gripper: np.ndarray            # TCP position

    @property
    def text(self) -> str:
        return f"move the gripper to the {self.target} cube"

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "ReachScene":
        while True:
            a, b = (np.r_[rng.uniform(-0.15, 0.15, 2), CUBE / 2] for _ in range(2))
            if np.linalg.norm(a[:2] - b[:2]) > 0.12:
                break
        g = np.r_[rng.uniform(-0.05, 0.05, 2), rng.uniform(0.15, 0.25)]
        return cls({"red": a, "blue": b}, str(rng.choice(COLORS)), g)

    def graph(self, focus: bool, n_points: int, rng: np.random.Generator, order: list[str] | None = None) -> SceneGraph:
        pose = np.eye(4)
        pose[:3, 3] = self.gripper
        nodes = [Node("gripper", Role.GRIPPER, gripper_model_points(pose, 0.04, n_points, seed=0))]
        names = [self.target] if focus else (order or list(COLORS))
        for c in names:
            role = Role.TARGET if focus else Role.OBJECT
            nodes.append(Node(f"{c} cube", role, cube_points(self.cubes[c], rng, n_points)))
        return SceneGraph(nodes=nodes, robot_state=self.gripper.astype(np.float32))

    def expert_action(self) -> np.ndarray:
        goal = self.cubes[self.target] + np.array([0, 0, CUBE / 2 + 0.01])
        d = goal - self.gripper
        dist = np.linalg.norm(d)
        return (goal if dist <= SPEED else self.gripper + d / dist * SPEED).astype(np.float32)

    def distance(self) -> float:
        goal = self.cubes[self.target] + np.array([0, 0, CUBE / 2 + 0.01])
        return float(np.linalg.norm(goal - self.gripper))


def make_dataset(path: str, n_episodes: int, focus: bool, cfg: PolicyConfig, seed: int = 0,
                 skill_per_target: bool = False) -> EpisodeStore:
    """``n_episodes`` expert reaches, all of the skill ``reach``, or with ``skill_per_target`` of one
    skill per target colour (``reach_red``, ``reach_blue``: each skill with its one text)."""
    store = EpisodeStore(path, "a", max_nodes=cfg.gat.max_nodes, points_per_node=cfg.points_per_node,
                         state_dim=cfg.state_dim, action_dim=cfg.action_dim)
    rng = np.random.default_rng(seed)
    for ep in range(n_episodes):
        scene = ReachScene.sample(rng)
        order = list(rng.permutation(COLORS))
        frames = []
        for _ in range(MAX_STEPS):
            g = scene.graph(focus, cfg.points_per_node, rng, order)
            a = scene.expert_action()
            frames.append(Frame(g, a, scene.text))
            scene.gripper = a.astype(np.float64)
            if scene.distance() < 1e-4:
                break
        # a few frames of holding still at the goal
        for _ in range(3):
            frames.append(Frame(scene.graph(focus, cfg.points_per_node, rng, order), scene.expert_action(), scene.text))
        skill = f"reach_{scene.target}" if skill_per_target else "reach"
        store.add_episode(frames, EpisodeInfo(skill=skill, seed=ep, extra={"focus": focus}))
    return store


class ReachStages:
    """The reach task's stages for the episode runner: nodes straight from the scene (no camera,
    no edges), the policy for features and chunks; the episode runs its fixed length."""

    def __init__(self, scene: ReachScene, policy, focus: bool, rng: np.random.Generator,
                 order: list[str] | None = None) -> None:
        self.scene, self.policy, self.focus, self.rng, self.order = scene, policy, focus, rng, order

    def info(self) -> PolicyInfo:
        return self.policy.info()

    def perceive(self, obs: Observation, objects, scene=None) -> list[Node]:
        return self.scene.graph(self.focus, self.policy.cfg.points_per_node, self.rng, self.order).nodes

    def relate(self, nodes, obs) -> list:
        return []

    def scene_points(self, obs: Observation) -> Node:
        raise NotImplementedError("the reach task has no camera: its policies are served focused graphs")

    def encode(self, graph: SceneGraph) -> Encoded:
        feature, cached = self.policy.graph_feature(graph)
        return Encoded(feature, cached=cached)

    def predict(self, features, states, text, options: PredictOptions) -> np.ndarray:
        return self.policy.predict_from_features(features, states, text, options.sampler, options.steps,
                                                 options.seed).executable

    def complete(self, ctx) -> CompletionResult:
        return CompletionResult(False, False, "runs its fixed length", "reach")


def reach_plan(scene: ReachScene) -> Plan:
    target = f"{scene.target} cube"
    return Plan(instruction=scene.text, decomposer="synthetic", sub_goals=[SubGoal(
        text=scene.text, skill="reach", objects=[FocusObjectSpec(name=target, role=Role.TARGET)],
        predicate=RegionPredicate(node=target, center=tuple(scene.cubes[scene.target][:2]), radius=SUCCESS_DIST))])


def rollout(policy, scene: ReachScene, focus: bool, rng: np.random.Generator, order: list[str] | None = None,
            steps: int | None = None, on_step=None) -> float:
    """One closed-loop episode through the episode runner (one request per chunk, the history at
    the training spacing); the commanded position is tracked within twice the expert's speed.
    ``on_step(scene)`` sees every step. Returns the final distance to the named cube."""
    runner = EpisodeRunner(ReachStages(scene, policy, focus, rng, order), decomposer=None)
    st = new_episode(scene.text, reach_plan(scene))
    t = 0
    while t < MAX_STEPS + 8:
        out = runner.act(st, t, Observation([], scene.gripper.astype(np.float32)),
                         PredictOptions(steps=steps, seed=int(rng.integers(1 << 30))))
        for a in out.actions:
            d = np.asarray(a, np.float64) - scene.gripper
            n = np.linalg.norm(d)
            scene.gripper = scene.gripper + (d if n <= 2 * SPEED else d / n * 2 * SPEED)
            t += 1
            if on_step is not None:
                on_step(scene)
    return scene.distance()


def evaluate(policy, n_episodes: int, focus: bool, seed: int = 1000, steps: int | None = None) -> dict[str, float]:
    """Closed-loop success rate: the gripper ends within SUCCESS_DIST of the named cube."""
    rng = np.random.default_rng(seed)
    dists = []
    for _ in range(n_episodes):
        scene = ReachScene.sample(rng)
        order = list(rng.permutation(COLORS))
        dists.append(rollout(policy, scene, focus, rng, order, steps))
    return {"success_rate": float(np.mean(np.asarray(dists) < SUCCESS_DIST)),
            "median_final_distance": float(np.median(dists))}
