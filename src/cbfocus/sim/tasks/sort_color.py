"""Family 2, "sort by color": an apple, a banana and a cube, and flat ellipses of their colours.

The apple (red sphere with a stem) and the banana (yellow arc of capsules) are built from
primitives here, since YCB meshes cannot be downloaded offline. The cube is green.

Atomic skills and their training scenes (one object and its ellipse on a plain table):

* ``CBF-PlaceAppleOnEllipse-v1`` — ``place_apple_on_ellipse``: the apple onto the red ellipse;
* ``CBF-PlaceBananaOnEllipse-v1`` — ``place_banana_on_ellipse``: the banana onto the yellow ellipse;
* ``CBF-PlaceCubeOnEllipse-v1`` — ``place_cube_on_ellipse``: the green cube onto the green ellipse.

Success of each: the object's centre lies within its ellipse (semi-axes 0.06 x 0.04 m, any
yaw), it rests on the table (centre within 1.5 cm of its resting height) and it is released.

Composition scene ``CBF-SortByColor-v1``: the three objects and three ellipses, instruction
"put the three objects onto the ellipses of same color"; varied by default.
"""

from __future__ import annotations

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from cbfocus.sim.tasks.base import FocusTableEnv, SceneVariation, episode_limit, set_xy, spread
from cbfocus.sim.tasks.shapes import (APPLE_R, BANANA_R, CUBE_HALF, ELLIPSE_A, ELLIPSE_B, GREEN, RED, YELLOW, build_apple,
                                      build_banana, build_flat_ellipse, cube)


# skill -> (object name, ellipse name)
SORT = {"place_apple_on_ellipse": ("apple", "red ellipse"),
        "place_banana_on_ellipse": ("banana", "yellow ellipse"),
        "place_cube_on_ellipse": ("green cube", "green ellipse")}
REST_Z = {"apple": APPLE_R, "banana": BANANA_R, "green cube": CUBE_HALF}


class SortColorEnv(FocusTableEnv):
    family = "sort_by_color"
    skills = tuple(SORT)
    bindings = {s: {"obj": o, "target": e} for s, (o, e) in SORT.items()}
    instruction = "put the three objects onto the ellipses of same color"

    def _load_objects(self) -> dict:
        objects = {}
        builders = {"apple": build_apple, "banana": build_banana, "green cube": lambda sc: cube(sc, "green_cube", GREEN)}
        colours = {"red ellipse": RED, "yellow ellipse": YELLOW, "green ellipse": GREEN}
        for s in self.skills:
            obj, ell = SORT[s]
            objects[obj] = builders[obj](self.scene)
            objects[ell] = build_flat_ellipse(self.scene, ell.replace(" ", "_"), colours[ell], ELLIPSE_A, ELLIPSE_B)
        return objects

    def keepout(self, name: str) -> float:
        return 0.1 if "ellipse" in name else 0.08

    def _place_objects(self, n: int) -> None:
        k = len(self.skills)
        ellipses = spread(k, 0.15, region=((-0.08, 0.14), (-0.22, 0.22)))
        things = spread(k, 0.12, region=((-0.12, 0.14), (-0.25, 0.25)), fixed=ellipses)
        for i, s in enumerate(self.skills):
            obj, ell = SORT[s]
            set_xy(self.objects[ell], ellipses[i][None].expand(n, 2), 0.0, torch.rand(n) * np.pi)
            set_xy(self.objects[obj], things[i][None].expand(n, 2), REST_Z[obj] + 0.002, torch.rand(n) * np.pi)

    def on_ellipse(self, obj: str, ell: str) -> torch.Tensor:
        e = self.objects[ell].pose
        off = self.objects[obj].pose.p[:, :2] - e.p[:, :2]
        q = e.q
        yaw = 2 * torch.atan2(q[:, 3], q[:, 0])
        c, s = torch.cos(yaw), torch.sin(yaw)
        u, v = c * off[:, 0] + s * off[:, 1], -s * off[:, 0] + c * off[:, 1]
        return (u / ELLIPSE_A) ** 2 + (v / ELLIPSE_B) ** 2 <= 1.0

    def sub_skill_success(self) -> dict[str, torch.Tensor]:
        out = {}
        for s in self.skills:
            obj, ell = SORT[s]
            a = self.objects[obj]
            out[s] = self.on_ellipse(obj, ell) & (a.pose.p[:, 2] < REST_Z[obj] + 0.015) & self.released(a)
        return out


@register_env("CBF-PlaceAppleOnEllipse-v1", max_episode_steps=episode_limit(["place_apple_on_ellipse"]))
class PlaceAppleEnv(SortColorEnv):
    skills = ("place_apple_on_ellipse",)
    instruction = "place the apple onto the red ellipse"


@register_env("CBF-PlaceBananaOnEllipse-v1", max_episode_steps=episode_limit(["place_banana_on_ellipse"]))
class PlaceBananaEnv(SortColorEnv):
    skills = ("place_banana_on_ellipse",)
    instruction = "place the banana onto the yellow ellipse"


@register_env("CBF-PlaceCubeOnEllipse-v1", max_episode_steps=episode_limit(["place_cube_on_ellipse"]))
class PlaceCubeEnv(SortColorEnv):
    skills = ("place_cube_on_ellipse",)
    instruction = "place the green cube onto the green ellipse"


@register_env("CBF-SortByColor-v1", max_episode_steps=episode_limit(SORT))
class SortByColorEnv(SortColorEnv):
    default_variation = SceneVariation.composition()
