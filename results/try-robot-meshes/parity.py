"""The focused inputs with ManiSkill's Panda meshes against the decimated ones, along the scripted
expert's episodes of the composition scenes (seeds 10000-10001, a frame every 8 steps): how many
object nodes get other points or another mask, whether any edge or colour word changes, and how
far the nodes' centroids move. Prints one line per episode and the totals as json.

    .venv/bin/python results/try-robot-meshes/parity.py [scene ...]
"""

import json
import sys

import numpy as np

from cbfocus.graph.builder import NodeMemory
from cbfocus.sim.convert import default_builder, skill_graph
from cbfocus.sim.episodes import expert_actions, step_physics
from cbfocus.sim.env import make_env
from cbfocus.sim.registry import COMPOSITIONS

VISUALS = ("original", "decimated")


def main(scenes: list[str]) -> dict:
    tot = {"node_frames": 0, "mask_differs": 0, "points_differ": 0, "color_differs": 0, "frames": 0,
           "edge_sets": 0, "edges_differ": 0}
    pixels, shifts = [], []
    for scene in scenes:
        for seed in (10000, 10001):
            actions, _ = expert_actions(scene, seed)
            envs = {v: make_env(scene, {"robot_visuals": v}) for v in VISUALS}
            memory: dict = {v: {} for v in VISUALS}
            for env in envs.values():
                env.reset(seed=seed)
            bindings = envs["original"].unwrapped.episode_bindings()
            for t, action in enumerate(actions):
                if t % 8 == 0:
                    obs = {v: e.unwrapped.get_obs() for v, e in envs.items()}
                    seg = {v: np.asarray(o["sensor_data"]["base_camera"]["segmentation"][0, ..., 0]) for v, o in obs.items()}
                    pixels.append(float((seg["original"] != seg["decimated"]).mean()))
                    tot["frames"] += 1
                    for skill, names in bindings.items():
                        g = {v: skill_graph(envs[v], obs[v], skill, names, default_builder(100), frame=t,
                                            memory=memory[v].setdefault(skill, NodeMemory())) for v in VISUALS}
                        for a, b in zip(g["original"].nodes, g["decimated"].nodes):
                            if a.role.value == "gripper":
                                continue
                            tot["node_frames"] += 1
                            tot["mask_differs"] += int(a.mask_area != b.mask_area)
                            same = a.points.shape == b.points.shape and np.array_equal(a.points, b.points)
                            tot["points_differ"] += int(not same)
                            tot["color_differs"] += int(a.color != b.color)
                            if len(a.points) and len(b.points):
                                shifts.append(float(np.linalg.norm(a.points.mean(0) - b.points.mean(0))))
                        tot["edge_sets"] += 1
                        edges = [sorted(map(str, g[v].edges)) for v in VISUALS]
                        tot["edges_differ"] += int(edges[0] != edges[1])
                for env in envs.values():
                    step_physics(env, action)
            for env in envs.values():
                env.close()
            print(scene, seed, tot, flush=True)
    px = np.asarray(pixels)
    return {**tot, "pixels_changed_median": float(np.median(px)), "pixels_changed_max": float(px.max()),
            "centroid_shift_mm_p99": float(np.percentile(shifts, 99) * 1e3),
            "centroid_shift_mm_max": float(max(shifts) * 1e3), "centroid_shift_mm_mean": float(np.mean(shifts) * 1e3)}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:] or list(COMPOSITIONS))))
