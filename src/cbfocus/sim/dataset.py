"""The benchmark's training data set in one resumable command: expert demonstrations of every
atomic skill in its plain training scene, converted into one episode store through the focus path.

    python -m cbfocus.sim dataset [--out data] [-n 100] [--workers 2] [--frame-stride 4]

1. ``<out>/demos/<skill>/``: ``n`` successful demonstrations per skill, recorded without cameras
   (:mod:`cbfocus.sim.demos`; seeds from 0 up, failures skipped).
2. ``<out>/skills.zarr``: every demonstration as focused scene-graph frames
   (:func:`~cbfocus.sim.convert.convert_demos`): recorded states restored, every
   ``frame_stride``-th step rendered. The policy's history spacing (``obs_stride``, 8) must be a
   multiple of the stride.

3. With ``composition_layouts`` N > 0, also N demonstrations of each tool skill in its training
   scene with ``layout="composition"`` (:mod:`cbfocus.sim.tasks.tools`: the cube where the
   family's composition scene puts it, only the skill's own objects; seeds from
   :data:`LAYOUT_SEED_BASE`), in ``<out>/demos-composition/<skill>/``, converted into the same
   store.

Each step skips what is already there, so an interrupted run picks up where it stopped.
``<out>/dataset.json`` keeps the seeds of every skill's demonstrations, so evaluation seeds can
be kept apart from them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from cbfocus.sim.registry import TRAINING

DEFAULT_FRAME_STRIDE = 4
LAYOUT_SEED_BASE = 30_000   # the composition-layout demonstrations' seeds: apart from the splits' (10000-, 20000-)


def build_dataset(out: str | Path = "data", n: int = 100, workers: int = 2, frame_stride: int = DEFAULT_FRAME_STRIDE,
                  points_per_node: int = 100, skills: list[str] | None = None, progress: bool = True,
                  composition_layouts: int = 0, segmenter_checkpoint: str | Path | None = None,
                  observation: str = "graph") -> dict:
    """Demonstrations, then the store; returns the manifest written to ``<out>/dataset.json``.
    ``segmenter_checkpoint``: the frames segmented by that learned segmenter, not the oracle.
    ``observation="points"``: the frames are the whole scene's points (a DP3 store), not focused graphs."""
    from cbfocus.sim.convert import convert_demos, default_builder, observation_record, segmenter_record
    from cbfocus.sim.demos import TOOL_SKILLS, generate, recorded_seeds
    from cbfocus.training.dataset import EpisodeStore

    out = Path(out)
    skills = list(skills or TRAINING)
    unknown = sorted(set(skills) - set(TRAINING))
    if unknown:
        raise ValueError(f"no training scene for {unknown}; skills: {sorted(TRAINING)}")
    store_path = out / "skills.zarr"
    # a bad segmenter checkpoint, or a store of another segmenter's frames, before any demonstration
    builder = default_builder(points_per_node, segmenter_checkpoint, observation)
    record = segmenter_record(builder)
    if (store_path / "zarr.json").exists():
        have = EpisodeStore(store_path)
        have.check_segmenter(record)
        if have.n_episodes and have.observation != observation_record(builder):
            raise ValueError(f"{store_path} holds {have.observation} frames, not {observation_record(builder)}: "
                             "use another --out")
        strides = {e.get("frame_stride", 1) for e in have.episodes}
        if have.points_per_node != points_per_node or strides - {frame_stride}:
            raise ValueError(f"{store_path} holds {have.points_per_node} points per node at frame strides {sorted(strides)}; "
                             f"asked for {points_per_node} at {frame_stride}: use another --out")
    timings: dict[str, dict] = {}
    for skill in skills:
        t0 = time.perf_counter()
        made = generate(skill, out / "demos" / skill, n, workers=workers, progress=progress)
        if made < n:
            raise RuntimeError(f"{skill}: only {made} of {n} demonstrations succeeded")
        t1 = time.perf_counter()
        stats = convert_demos(out / "demos" / skill, store_path, skill, points_per_node, workers=workers,
                              progress=progress, frame_stride=frame_stride, max_episodes=n,
                              segmenter_checkpoint=segmenter_checkpoint, observation=observation)
        t2 = time.perf_counter()
        timings[skill] = {"demos_s": round(t1 - t0, 1), "convert_s": round(t2 - t1, 1), **stats}
        if composition_layouts > 0 and skill in TOOL_SKILLS:
            where = out / "demos-composition" / skill
            made = generate(skill, where, composition_layouts, workers=workers, progress=progress,
                            first_seed=LAYOUT_SEED_BASE, env_kwargs={"layout": "composition"})
            if made < composition_layouts:
                raise RuntimeError(f"{skill}: only {made} of {composition_layouts} composition-layout "
                                   "demonstrations succeeded")
            t3 = time.perf_counter()
            stats = convert_demos(where, store_path, skill, points_per_node, workers=workers, progress=progress,
                                  frame_stride=frame_stride, max_episodes=n + composition_layouts,
                                  segmenter_checkpoint=segmenter_checkpoint, observation=observation)
            timings[skill]["composition_layout"] = {"demos_s": round(t3 - t2, 1),
                                                    "convert_s": round(time.perf_counter() - t3, 1), **stats}
    store = EpisodeStore(store_path)
    manifest = {
        "store": str(store_path), "frame_stride": frame_stride, "points_per_node": points_per_node,
        "demos_per_skill": n, "episodes": store.n_episodes, "frames": int(store.episode_ends[-1]) if store.n_episodes else 0,
        "composition_layouts": composition_layouts, "segmenter": store.segmenter,
        "observation": store.observation,
        "seeds": {s: sorted(recorded_seeds(out / "demos" / s, s)
                            | (recorded_seeds(out / "demos-composition" / s, s) if composition_layouts else set()))
                  for s in skills},
        "store_seeds": {s: sorted(int(e["seed"]) for e in store.episodes if e["skill"] == s) for s in skills},
        "last_run": timings,
    }
    (out / "dataset.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def demo_seeds(manifest_path: str | Path) -> dict[str, list[int]]:
    """The seeds of the demonstrations in a data set's store, per skill."""
    return json.loads(Path(manifest_path).read_text())["store_seeds"]
