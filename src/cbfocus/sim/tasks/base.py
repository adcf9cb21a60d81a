"""What every task of the benchmark shares: the table scene, the camera, the robot, seeded
scene variation, sub-skill success, the fraction-of-sub-skills score and the step limits.

A task declares its atomic skills in order (``skills``) with the object names bound to each
skill's slots (``bindings``), builds its objects in ``_load_objects`` and places them in
``_place_objects``; it implements ``sub_skill_success``. Training scenes hold one skill and
only its objects; composition scenes hold several skills, all objects and, by default, the
variations of :class:`SceneVariation`.

Step limits: every sub-skill has the step budget of its :class:`~cbfocus.planner.skills.AtomicSkill`.
The env tracks the first sub-skill not yet completed and the step it began. What a spent budget
does is the env's ``on_budget``:

- ``"next"`` (the default, the paper's scoring): the env never fails an episode on a budget. The
  planner gives each sub-goal its budget from the step it starts, moves on to the next when it
  is spent, and ends the episode after the last one; the episode limit below is the backstop.
  A sorting episode whose apple slips still tries the banana and the cube. The env's tracker
  still moves past a spent sub-skill (:attr:`FocusTableEnv.budget_spent` lists them).
- ``"end"`` (the rule before): ``info["fail"]`` is true, and the episode terminates, as soon as
  the first sub-skill not yet completed has run past its budget (counted from the step the one
  before it first held).

Either way the score is the fraction of sub-skills whose predicate holds at the end (or when
they first all hold): a later sub-goal can undo an earlier one.

The episode limit (``max_episode_steps`` at registration, the largest over the scene's episodes;
:meth:`FocusTableEnv.step_limit` for the reset episode) is the sum of the budgets plus
:data:`BETWEEN_SUB_SKILLS` steps between each two sub-skills (a planner may move the arm back to its
start pose there) and :data:`AFTER_LAST_SUB_SKILL` after the last.
"""

from __future__ import annotations

import colorsys

import numpy as np
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Pose
from pydantic import Field

from cbfocus.config import _Cfg
from cbfocus.planner.skills import SKILLS
from cbfocus.benchmark import VARIATIONS
from cbfocus.sim.robot import FocusPanda
from cbfocus.sim.tasks.lookalikes import build_lookalike, lookalike_names
from cbfocus.sim.tasks.shapes import paint

CAMERA_EYE, CAMERA_TARGET = (0.35, 0.0, 0.45), (-0.05, 0.0, 0.0)
# what a spent sub-skill budget does (FocusTableEnv's on_budget): go on with the next sub-skill, or
# end the episode
BUDGET_RULES = ("next", "end")
# steps between two sub-skills in the episode limit: a planner's return to the start pose takes at
# most 96 (cbfocus.config.ReturnToStartConfig.max_steps), and a sub-goal runs whole chunks, so up to
# one chunk (8 steps) past its budget
BETWEEN_SUB_SKILLS = 110
# steps after the last sub-skill's budget: one chunk past it and the 10 steps the loop lets the
# scene settle once the planner ends the episode (cbfocus.sim.episodes.drive)
AFTER_LAST_SUB_SKILL = 20
# the region where objects may be placed (world frame; the robot base is at x = -0.615)
TABLE_REGION = ((-0.22, 0.22), (-0.3, 0.3))


class SceneVariation(_Cfg):
    """Seeded variation of a scene; each part switches on and off on its own.

    Drawn from the episode seed at every reset (the env reconfigures when any part is on)."""

    distractors: tuple[int, int] = (0, 0)   # how many random primitives, min and max
    table_color: bool = False               # random table colour
    background_color: bool = False          # random floor colour
    lighting: bool = False                  # random ambient level, light direction and intensity
    camera_jitter: float = 0.0              # metres of uniform jitter of the camera eye and target
    # the chance that a reset keeps the default look (the textured table, the floor and the light
    # as the training scenes have them) with the colour and light parts on; 0: never drawn
    default_look: float = Field(0.0, ge=0.0, le=1.0)
    # the chance that a distractor is a copy of one of the benchmark's objects the scene lacks,
    # under that object's name (cbfocus.sim.tasks.lookalikes); 0: never drawn
    lookalikes: float = Field(0.0, ge=0.0, le=1.0)

    @property
    def active(self) -> bool:
        return self.distractors[1] > 0 or self.table_color or self.background_color or self.lighting \
            or self.camera_jitter > 0

    @classmethod
    def composition(cls) -> "SceneVariation":
        return cls(distractors=(1, 3), table_color=True, background_color=True, lighting=True, camera_jitter=0.02)

    @classmethod
    def clutter(cls) -> "SceneVariation":
        """The composition scenes' variation with 4-6 distractors: what clutter costs."""
        return cls.composition().model_copy(update={"distractors": (4, 6)})

    @classmethod
    def named(cls, name: str) -> "SceneVariation | None":
        """``scene`` (None: each scene's own default), ``plain`` (none) or ``clutter``."""
        if name not in VARIATIONS:
            raise ValueError(f"variation must be one of {VARIATIONS}, got {name!r}")
        return {"scene": None, "plain": cls(), "clutter": cls.clutter()}[name]


def set_xy(actor, xy: torch.Tensor, z: float, yaw: torch.Tensor | None = None) -> None:
    p = torch.zeros((xy.shape[0], 3))
    p[:, :2], p[:, 2] = xy, z
    if yaw is None:
        q = torch.tensor([[1.0, 0, 0, 0]]).expand(xy.shape[0], 4)
    else:
        q = torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], 1)
    actor.set_pose(Pose.create_from_pq(p=p, q=q))


class FocusTableEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["panda"]
    family: str = ""
    skills: tuple[str, ...] = ()                 # sub-skills in order
    bindings: dict[str, dict[str, str]] = {}     # skill -> slot -> object name
    instruction: str = ""
    default_variation = SceneVariation()

    def __init__(self, *args, robot_uids="panda", robot_init_qpos_noise=0.02, variation=None,
                 robot_visuals: str = "decimated", on_budget: str = "next", **kwargs):
        if robot_visuals not in ("decimated", "original"):
            raise ValueError(f"robot_visuals must be 'decimated' or 'original', got {robot_visuals!r}")
        if on_budget not in BUDGET_RULES:
            raise ValueError(f"on_budget must be one of {BUDGET_RULES}, got {on_budget!r}")
        self.on_budget = on_budget
        self.robot_visuals = robot_visuals
        self.robot_init_qpos_noise = robot_init_qpos_noise
        v = self.default_variation if variation is None else variation
        self.variation = v if isinstance(v, SceneVariation) else SceneVariation(**v)
        self._camera_offset = np.zeros(2 * 3)
        self._distractors: list = []
        self._sub_index = self._sub_start = 0   # the sub-skill in progress, and the step it began
        self._budget_spent: list[str] = []      # sub-skills that spent their budget (rule "next")
        kwargs.setdefault("control_mode", "pd_joint_pos")
        if self.variation.active:
            kwargs.setdefault("reconfiguration_freq", 1)   # new distractors, colours and light each reset
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ---- what a task provides ----------------------------------------------------------------
    def _load_objects(self) -> dict:
        """Build the task's actors; returns object name -> actor (names as in ``bindings``)."""
        raise NotImplementedError

    def _place_objects(self, n: int) -> None:
        raise NotImplementedError

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def episode_skills(self) -> list[str]:
        """The sub-skills of this episode, in order (a task may choose them per episode)."""
        return list(self.skills)

    def episode_bindings(self) -> dict[str, dict[str, str]]:
        """Slot -> object name of every sub-skill of this episode (a task may vary them)."""
        return {s: dict(self.bindings[s]) for s in self.episode_skills()}

    # ---- scene -------------------------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        eye = np.asarray(CAMERA_EYE) + self._camera_offset[:3]
        target = np.asarray(CAMERA_TARGET) + self._camera_offset[3:]
        pose = sapien_utils.look_at(eye=eye.tolist(), target=target.tolist())
        return [CameraConfig("base_camera", pose=pose, width=128, height=128, fov=np.pi / 2.5, near=0.01, far=10)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.6, -0.4, 0.5], [0.0, 0.0, 0.05])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1, near=0.01, far=100)

    def _load_agent(self, options: dict):
        """The Panda, drawn with decimated visual meshes unless ``robot_visuals="original"``
        (:mod:`cbfocus.sim.robot`: same physics, a camera picture at a third of the cost)."""
        uids = self.robot_uids
        if uids == "panda" and self.robot_visuals == "decimated":
            self.robot_uids = FocusPanda      # ManiSkill builds an agent class given in place of a uid
        try:
            super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))
        finally:
            self.robot_uids = uids            # the table scene picks the robot's start pose by this uid

    def _rng(self) -> np.random.RandomState:
        return self._batched_episode_rng[0]

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.objects = self._load_objects()
        v, rng = self.variation, self._rng()
        self._camera_offset = rng.uniform(-v.camera_jitter, v.camera_jitter, 6) if v.camera_jitter > 0 else np.zeros(6)
        # drawn only where asked for, so that every other variation's stream stays as it was
        self._default_look = v.default_look > 0 and rng.uniform() < v.default_look
        if v.table_color and not self._default_look:
            paint(self.table_scene.table, [*colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0, 0.4), rng.uniform(0.4, 0.95)), 1])
        if v.background_color and not self._default_look:
            paint(self.table_scene.ground, [*colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0, 0.6), rng.uniform(0.2, 0.9)), 1])
        self._distractors = []
        for i in range(rng.randint(v.distractors[0], v.distractors[1] + 1) if v.distractors[1] > 0 else 0):
            self._distractors.append(self._build_distractor(i, rng))

    def _build_distractor(self, i: int, rng: np.random.RandomState):
        if self.variation.lookalikes > 0 and rng.uniform() < self.variation.lookalikes:
            from cbfocus.perception.segment import normalize_name

            taken = set(self.objects) | {normalize_name(d.name) for d in self._distractors}
            free = [n for n in lookalike_names() if n not in taken]
            if free:
                return build_lookalike(self.scene, free[rng.randint(len(free))])
        color = [*colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0)), 1]
        kind, s = rng.choice(["box", "sphere", "cylinder"]), rng.uniform(0.012, 0.025)
        b = self.scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=color)
        if kind == "box":
            half = [s, rng.uniform(0.6, 1.4) * s, rng.uniform(0.6, 1.4) * s]
            b.add_box_collision(half_size=half)
            b.add_box_visual(half_size=half, material=mat)
            z = half[2]
        elif kind == "sphere":
            b.add_sphere_collision(radius=s)
            b.add_sphere_visual(radius=s, material=mat)
            z = s
        else:   # a capsule lying on the table
            b.add_capsule_collision(radius=s * 0.7, half_length=s)
            b.add_capsule_visual(radius=s * 0.7, half_length=s, material=mat)
            z = s * 0.7
        b.initial_pose = sapien.Pose([0, 0, z + 1.0 + 0.1 * i])
        actor = b.build(name=f"distractor_{i}")
        actor._cbf_rest_z = z
        return actor

    def _load_lighting(self, options: dict):
        if not self.variation.lighting or self._default_look:   # _load_scene drew it
            return super()._load_lighting(options)
        rng = self._rng()
        self.scene.set_ambient_light([rng.uniform(0.15, 0.45)] * 3)
        d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -1.0])
        self.scene.add_directional_light(d.tolist(), [rng.uniform(0.6, 1.4)] * 3, shadow=self.enable_shadow,
                                         shadow_scale=5, shadow_map_size=2048)
        self.scene.add_directional_light([0, 0, -1], [rng.uniform(0.4, 1.0)] * 3)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            n = len(env_idx)
            self.table_scene.initialize(env_idx)
            self._place_objects(n)
            self._place_distractors(n)
        self._sub_index = 0
        self._sub_start = 0
        self._budget_spent = []

    def keepout(self, name: str) -> float:
        """Radius around a task object that distractors keep clear of (its reach plus the hand)."""
        return 0.08

    def _place_distractors(self, n: int, clearance: float = 0.05) -> None:
        """Rejection-sample free table spots, clear of the task's objects and of each other."""
        taken = [(a.pose.p[0, :2].clone(), self.keepout(k)) for k, a in self.objects.items()]
        (x0, x1), (y0, y1) = TABLE_REGION
        for d in self._distractors:
            reach = getattr(d, "_cbf_reach", None)   # a lookalike's size; a primitive's is in the 3 cm
            for _ in range(100):
                xy = torch.tensor([x0, y0]) + torch.rand(2) * torch.tensor([x1 - x0, y1 - y0])
                if all(float(torch.linalg.norm(xy - t)) > r + clearance + (reach or 0.0) for t, r in taken):
                    break
            taken.append((xy, 0.03 if reach is None else reach))
            set_xy(d, xy[None].expand(n, 2), d._cbf_rest_z, torch.rand(n) * np.pi)

    # ---- predicates, score, step limits --------------------------------------------------------
    def released(self, actor) -> torch.Tensor:
        return ~self.agent.is_grasping(actor) & actor.is_static(lin_thresh=1e-2, ang_thresh=0.5)

    def sub_skill_budgets(self) -> dict[str, int]:
        return {s: SKILLS[s].step_budget for s in self.episode_skills()}

    def step_limit(self) -> int:
        """This episode's step limit: :func:`episode_limit` of the sub-skills it drew (the
        registered ``max_episode_steps`` is the largest over the scene's episodes)."""
        return episode_limit(self.episode_skills())

    def evaluate(self):
        subs = self.sub_skill_success()
        order = self.episode_skills()
        done = torch.stack([subs[s] for s in order], dim=1)
        steps = int(self.elapsed_steps[0]) if hasattr(self, "elapsed_steps") else 0
        over = False   # the first sub-skill not yet completed has spent its budget
        while self._sub_index < len(order):
            skill = order[self._sub_index]
            if bool(done[0, self._sub_index]):
                pass
            elif steps - self._sub_start >= SKILLS[skill].step_budget:
                over = True
                if self.on_budget == "end":
                    break
                self._budget_spent.append(skill)
            else:
                break
            self._sub_index += 1
            self._sub_start = steps
        idx = self._sub_index
        fail = torch.full((done.shape[0],), over and self.on_budget == "end", dtype=torch.bool, device=done.device)
        return {**subs, "score": done.float().mean(dim=1), "success": done.all(dim=1), "fail": fail & ~done.all(dim=1),
                "sub_skill_index": torch.full_like(fail, idx, dtype=torch.int32)}

    @property
    def budget_spent(self) -> list[str]:
        """The sub-skills of this episode that spent their step budget so far on the env's own clock
        (rule ``"next"``): each sub-skill's clock starts when the one before first held or spent its
        budget, so it runs ahead of a planner's by the return between them and the planner's
        chunk rounding; a sub-skill listed here may still hold at the end. The planner's own
        verdicts are in its sub-goal results."""
        return list(self._budget_spent)

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp.pose.raw_pose)

    def compute_dense_reward(self, obs, action, info):
        return info["score"].float()

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info)


def spread(k: int, min_dist: float, region=((-0.15, 0.15), (-0.25, 0.25)), fixed=()) -> torch.Tensor:
    """``k`` random xy spots in ``region``, pairwise at least ``min_dist`` apart and from the
    spots in ``fixed`` (rejection sampling on the seeded torch RNG; one env)."""
    (x0, x1), (y0, y1) = region
    lo, span = torch.tensor([x0, y0]), torch.tensor([x1 - x0, y1 - y0])
    out = [torch.as_tensor(f, dtype=torch.float32) for f in fixed]
    start = len(out)
    for _ in range(k):
        for _ in range(200):
            xy = lo + torch.rand(2) * span
            if all(float(torch.linalg.norm(xy - o)) >= min_dist for o in out):
                break
        out.append(xy)
    return torch.stack(out[start:])


def episode_limit(skills) -> int:
    """The episode step limit of a task: the sum of its sub-skills' budgets,
    :data:`BETWEEN_SUB_SKILLS` steps between each two and :data:`AFTER_LAST_SUB_SKILL` after the
    last, so that the limit never ends an episode before the planner has given every sub-goal its
    whole budget."""
    skills = list(skills)
    return (sum(SKILLS[s].step_budget for s in skills) + BETWEEN_SUB_SKILLS * max(0, len(skills) - 1)
            + AFTER_LAST_SUB_SKILL)


