"""Expert corrections in the training scenes: the policy drives, the scripted expert takes over.

    python -m cbfocus.sim corrections --skill stack_cube -n 30 --checkpoint checkpoints/cbf-cpu-13skills \\
        --out data/corrections [--workers 2]

A policy trained on the experts' demonstrations meets, in closed loop, states the experts never
visit: a cube nudged off its path, a grasp a little off centre. Its errors compound from there.
DAgger (Ross et al., 2011) labels the states the learner visits with the expert's actions; this
is its hand-over form. For each seed the policy drives one atomic skill's plain training scene
through the library's own loop (the focus path, the history and the chunking that ``/act``
serves, :class:`~cbfocus.runner.EpisodeRunner` in this process) for a random number of action
chunks; then the scripted expert, which plans from the live poses, finishes the skill. An
episode is kept only when the expert's finish makes the skill's predicate hold, and skipped when
the policy's part alone made it hold (nothing to correct) or the planner judged it done.
Every seed tried is noted with its outcome, so that a resumed run tries new ones.

Each episode is written as a ManiSkill trajectory, the layout ``RecordEpisode`` writes (the
actions, and the env state before every action and after the last), in
``<out>/<skill>/<env>.<skill>.w<k>.corrections-<run>.h5/.json``, its json entry adding ``handover_step``.
Nothing is rendered while it is recorded beyond the chunks the policy asks for. The data set's
conversion (:func:`~cbfocus.sim.convert.restore_episode`) restores it whole, like a
demonstration, and records where the expert's actions start (``first_target``), so that no
training sequence's current frame lies before it: the part of a chunk that serving executes
holds the expert's actions only, and the frames the policy saw before the hand-over are the
first chunks' history (and node memory), as serving had them.

The expert takes over from the state the policy leaves (:func:`~cbfocus.sim.experts.takeover`):
with the hand open it runs as in a demonstration; a pick-and-place skill's object already in the
hand is carried and placed from the policy's own grasp (letting go of a good grasp to take it
again would teach the wrong thing); fingers closed on nothing open first. A tool skill's hand-over
with the hand closed has no expert and is skipped (``holding``), as are the seeds the policy's
part alone finished (``policy done``).

Only the atomic skills' plain training scenes, never a composition scene; seeds from
``CORRECTION_SEED_BASE`` up, apart from the demonstrations' (0 up) and the evaluation splits'
(10000 and 20000 up). Runs resume: seeds already recorded are skipped.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from cbfocus.sim.registry import TRAINING as SKILL_ENVS

CORRECTION_SEED_BASE = 40000
SEED_STRIDE = 1_000_000   # a chunk's noise seed: episode seed * SEED_STRIDE + step (as harness.sim)


def handover_chunks(rng: np.random.Generator, skill: str, chunk: int) -> int:
    """The chunks the policy runs before the expert takes over: uniform over 1 up to the chunks of
    the expert's median demonstration length, the span in which a skill's failures begin."""
    from cbfocus.planner.skills import EXPERT_MEDIAN_STEPS

    most = max(1, int(np.ceil(EXPERT_MEDIAN_STEPS[skill] / chunk)))
    return int(rng.integers(1, most + 1))


class StateRecorder:
    """A wrapper of a camera env that steps the physics without rendering
    (:func:`~cbfocus.sim.episodes.step_physics`) and records every action and the env state
    before it, as ManiSkill's ``RecordEpisode`` does; the experts' motion planners step it like
    any env."""

    def __init__(self, env) -> None:
        self.env = env
        self.actions: list[np.ndarray] = []
        self.states: list[dict] = []

    def __getattr__(self, name: str):
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.actions, self.states = [], [self.unwrapped.get_state_dict()]
        return out

    def step(self, action):
        from cbfocus.sim.episodes import step_physics

        a = np.asarray(action, np.float32).reshape(-1)
        info, terminated = step_physics(self.env, a)
        self.actions.append(a)
        self.states.append(self.unwrapped.get_state_dict())
        zero = np.zeros(1, np.float32)
        return None, zero, np.array([terminated]), np.array([False]), info

    def observe(self) -> dict:
        """The camera observation of the current state (what the policy's next chunk sees)."""
        u = self.unwrapped
        return u.get_obs(u.get_info())


def _stack_states(states: list[dict]) -> dict:
    """Per-step state dicts -> one dict of (T, ...) float32 arrays, nested as ``env_states``."""
    out: dict = {}
    for key, val in states[0].items():
        if isinstance(val, dict):
            out[key] = _stack_states([s[key] for s in states])
        else:
            out[key] = np.stack([np.asarray(s[key].cpu() if hasattr(s[key], "cpu") else s[key], np.float32)
                                 .reshape(np.shape(val)[-1]) for s in states])
    return out


def _write_group(group, tree: dict) -> None:
    for key, val in tree.items():
        if isinstance(val, dict):
            _write_group(group.create_group(key), val)
        else:
            group.create_dataset(key, data=val)


class TrajectoryWriter:
    """One worker's ``.h5`` + ``.json`` in ManiSkill's trajectory layout, rewritten json-side after
    every episode so that an interrupted run keeps what it recorded."""

    def __init__(self, out: Path, env_id: str, skill: str, run: str, k: int) -> None:
        self.h5 = Path(out) / f"{env_id}.{skill}.w{k}.corrections-{run}.h5"
        self.doc = {"env_info": {"env_id": env_id, "env_kwargs": {"obs_mode": "state", "control_mode": "pd_joint_pos"}},
                    "source_type": "corrections", "source_desc": "cbfocus policy, then the scripted expert (mplib)",
                    "episodes": [], "tried": []}

    def _save(self) -> None:
        tmp = self.h5.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.doc, indent=1))
        tmp.replace(self.h5.with_suffix(".json"))

    def note(self, seed: int, outcome: str) -> None:
        """A seed tried, kept or not, with its outcome (a resumed run skips it)."""
        self.doc["tried"].append([int(seed), outcome])
        self._save()

    def add(self, seed: int, actions: list[np.ndarray], states: list[dict], handover: int, success: bool,
            extra: dict) -> None:
        import h5py

        eid = len(self.doc["episodes"])
        with h5py.File(self.h5, "a") as f:
            g = f.create_group(f"traj_{eid}")
            g.create_dataset("actions", data=np.stack(actions).astype(np.float32))
            _write_group(g.create_group("env_states"), _stack_states(states))
        self.doc["episodes"].append({"episode_id": eid, "episode_seed": int(seed), "control_mode": "pd_joint_pos",
                                     "elapsed_steps": len(actions), "reset_kwargs": {"options": None, "seed": int(seed)},
                                     "success": bool(success), "fail": False, "handover_step": int(handover), **extra})
        self._save()


def correction_episode(env: StateRecorder, runner, skill: str, seed: int, chunks: int) -> dict:
    """One episode: the policy's ``chunks`` chunks from the reset of ``seed``, then the expert.
    Returns ``{"outcome": "kept" | "policy done" | "holding" | "expert failed" | "error: ...",
    "handover": step}``."""
    from cbfocus.runner.stages import PredictOptions
    from cbfocus.sim.env import observation
    from cbfocus.sim.experts import finish, takeover

    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    st = runner.start(u.instruction, observation(env, obs), episode_id=f"correction-{skill}-{seed}")
    step = 0
    for _ in range(chunks):
        try:
            out = runner.act(st, step, observation(env, obs), PredictOptions(seed=seed * SEED_STRIDE + step))
        except ValueError as exc:   # an object the focus path cannot find: nothing to learn from here
            return {"outcome": f"error: {exc}", "handover": step}
        if out.episode_done or out.sub_goal_done or len(out.actions) == 0:
            return {"outcome": "policy done", "handover": step}
        for a in out.actions:
            env.step(a)
            step += 1
        obs = env.observe()
    if bool(u.sub_skill_success()[skill][0]):
        return {"outcome": "policy done", "handover": step}
    expert = takeover(env, skill)
    if expert is None:   # a tool in the hand, held where the expert cannot plan from
        return {"outcome": "holding", "handover": step}
    ok = finish(env, skill, expert)
    return {"outcome": "kept" if ok else "expert failed", "handover": step}


def _worker(skill: str, out: str, checkpoint: str, seeds: list[int], need: int, run: str, k: int, q) -> None:
    import torch

    torch.set_num_threads(1)
    from cbfocus.config import ReturnToStartConfig
    from cbfocus.planner.decompose import RuleBasedDecomposer
    from cbfocus.policy.policy import FocusPolicy
    from cbfocus.runner.episode import EpisodeRunner
    from cbfocus.runner.stages import LocalStages
    from cbfocus.sim.convert import default_builder
    from cbfocus.sim.env import make_env

    policy = FocusPolicy.from_checkpoint(checkpoint)
    runner = EpisodeRunner(LocalStages(default_builder(policy.cfg.points_per_node), policy), RuleBasedDecomposer(),
                           ReturnToStartConfig(enabled=False))
    env_id = SKILL_ENVS[skill]
    env = StateRecorder(make_env(env_id, {"control_mode": "pd_joint_pos"}))
    writer = TrajectoryWriter(Path(out), env_id, skill, run, k)
    chunk = policy.cfg.n_action_steps
    made = 0
    try:
        for seed in seeds:
            if made >= need:
                break
            chunks = handover_chunks(np.random.default_rng(seed), skill, chunk)
            res = correction_episode(env, runner, skill, seed, chunks)
            if res["outcome"] == "kept":
                writer.add(seed, env.actions, env.states, res["handover"], True,
                           {"policy": policy.checkpoint_id, "handover_chunks": chunks})
                made += 1
            writer.note(seed, res["outcome"])
            q.put((k, seed, res["outcome"]))
    finally:
        env.close()


def recorded(out: Path, skill: str) -> set[int]:
    """The seeds of the kept correction episodes of ``skill`` in ``out``."""
    from cbfocus.sim.demos import recorded_seeds

    return recorded_seeds(out, skill)


def tried(out: Path, skill: str) -> dict[int, str]:
    """Seed -> outcome of every seed of ``skill`` tried in ``out``, kept or not."""
    seen: dict[int, str] = {}
    for f in sorted(Path(out).glob(f"*.{skill}.w*.json")):
        seen.update({int(seed): outcome for seed, outcome in json.loads(f.read_text()).get("tried", [])})
    return seen


def generate(skill: str, out: str | Path, n: int, checkpoint: str | Path, workers: int = 1,
             first_seed: int = CORRECTION_SEED_BASE, max_tries: int = 4, progress: bool = True) -> dict:
    """Record ``n`` kept correction episodes of ``skill`` in ``<out>`` (counting those there).
    Returns the counts of each outcome of this run, and ``kept`` in all."""
    from tqdm.auto import tqdm

    if skill not in SKILL_ENVS:
        raise ValueError(f"no training scene for skill {skill!r}; skills: {sorted(SKILL_ENVS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = set(recorded(out, skill))
    missing = max(0, n - len(done))
    counts: dict[str, int] = {}
    if missing:
        run = time.strftime("%Y%m%d-%H%M%S")
        tried_before = set(tried(out, skill)) | done
        candidates = [s for s in range(first_seed, first_seed + n * max_tries + len(tried_before))
                      if s not in tried_before]
        workers = max(1, min(workers, missing))
        per = [missing // workers + (i < missing % workers) for i in range(workers)]
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        procs = [ctx.Process(target=_worker, args=(skill, str(out), str(checkpoint), candidates[i::workers], per[i],
                                                   run, i, q)) for i in range(workers)]
        for p in procs:
            p.start()
        bar = tqdm(total=n, initial=len(done), desc=f"{skill} corrections", disable=not progress)
        while any(p.is_alive() for p in procs) or not q.empty():
            try:
                _, _, outcome = q.get(timeout=0.5)
            except Exception:  # noqa: BLE001 - queue.Empty: poll again
                continue
            key = outcome.split(":")[0]
            counts[key] = counts.get(key, 0) + 1
            bar.update(int(outcome == "kept"))
            bar.set_postfix(counts)
        bar.close()
        for p in procs:
            p.join()
        if any(p.exitcode for p in procs):
            raise RuntimeError(f"{skill}: a correction worker failed (exit codes {[p.exitcode for p in procs]})")
    return {**counts, "kept": len(recorded(out, skill))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skill", required=True, choices=sorted(SKILL_ENVS))
    ap.add_argument("-n", type=int, default=30, help="kept correction episodes")
    ap.add_argument("--checkpoint", required=True, help="the policy that drives before the hand-over")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="data/corrections", help="episodes go into <out>/<skill>/")
    ap.add_argument("--first-seed", type=int, default=CORRECTION_SEED_BASE)
    args = ap.parse_args(argv)
    counts = generate(args.skill, Path(args.out) / args.skill, args.n, args.checkpoint, args.workers, args.first_seed)
    print(f"{args.skill}: {json.dumps(counts)}")
    return 0 if counts["kept"] >= args.n else 1


if __name__ == "__main__":
    raise SystemExit(main())
