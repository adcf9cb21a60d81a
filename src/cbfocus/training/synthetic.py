"""A small synthetic 3D task for learning tests and the demo: "move the gripper to the
<colour> cube", with a second cube of another colour as distractor.

Point clouds carry geometry only, so the two cubes look alike to the network: only the
focused graph (gripper + the named cube) tells them apart. The unfocused graph has the
gripper and both cubes with the neutral role ``object``, and must rely on the text.
State is the gripper position (3-d) and the action is the next commanded position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbfocus.config import PolicyConfig, preset
from cbfocus.graph.scene_graph import Node, Role, SceneGraph
from cbfocus.perception.fps import farthest_point_sample
from cbfocus.perception.gripper import gripper_model_points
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


def make_dataset(path: str, n_episodes: int, focus: bool, cfg: PolicyConfig, seed: int = 0) -> EpisodeStore:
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
        store.add_episode(frames, EpisodeInfo(skill="reach", seed=ep, extra={"focus": focus}))
    return store


def evaluate(policy, n_episodes: int, focus: bool, seed: int = 1000, steps: int | None = None) -> dict[str, float]:
    """Closed-loop success rate: the gripper ends within SUCCESS_DIST of the named cube."""
    rng = np.random.default_rng(seed)
    cfg = policy.cfg
    succ, dists = 0, []
    for _ in range(n_episodes):
        scene = ReachScene.sample(rng)
        order = list(rng.permutation(COLORS))
        history = [scene.graph(focus, cfg.points_per_node, rng, order)]
        t = 0
        while t < MAX_STEPS + 8:
            chunk = policy.predict(history[-cfg.n_obs_steps:], scene.text, steps=steps, seed=int(rng.integers(1 << 30)))
            for a in chunk.executable:
                # the commanded position is tracked within twice the expert's speed
                d = np.asarray(a, np.float64) - scene.gripper
                n = np.linalg.norm(d)
                scene.gripper = scene.gripper + (d if n <= 2 * SPEED else d / n * 2 * SPEED)
                t += 1
            history = history[-1:] + [scene.graph(focus, cfg.points_per_node, rng, order)]
        dist = scene.distance()
        dists.append(dist)
        succ += dist < SUCCESS_DIST
    return {"success_rate": succ / n_episodes, "median_final_distance": float(np.median(dists))}
