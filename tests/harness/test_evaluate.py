"""Closed-loop evaluation over HTTP: episodes in worker processes against a real stack, one JSON
line per episode in the run's episodes.jsonl.gz, a resumed run skips what is there, and the table
has the paper's shape; seeds that demonstrations used are refused."""

import json

import pytest

from cbfocus.planner.skills import SKILLS
from clients import FocusClient
from harness import records
from harness.evaluate import (
    EVAL_SEED_BASE, SPLITS, check_disjoint, eval_seeds, main, markdown, seed_manifests, split_of, suite, summarize,
)


def test_suites_and_seeds(tmp_path):
    table = suite("table")
    assert len([r for r in table if r[1] == "training"]) == 13 and len(suite("composition")) == 6
    assert {f for _, _, f in table} == {"cube_out_in", "sort_by_color", "blocks_stacking", "tools_usage",
                                        "obstacle_avoidance"}
    assert eval_seeds(3) == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1, EVAL_SEED_BASE + 2]
    m = tmp_path / "dataset.json"
    m.write_text(json.dumps({"seeds": {"put_into_bin": [0, 1, 10001]}}))
    with pytest.raises(ValueError, match="10001"):
        check_disjoint(eval_seeds(3), m)
    check_disjoint(eval_seeds(3, 20_000), m)
    assert split_of(eval_seeds(50)) == "test" and split_of(eval_seeds(50, SPLITS["val"])) == "val"
    assert SPLITS["val"] == 20_000 and split_of([5]) == "custom"


def test_the_seed_check_refuses_without_a_manifest(tmp_path, capsys, monkeypatch):
    """No demonstrations' manifest, no evaluation: a missing data set is refused (exit 2, before
    any request), unless --no-seed-check; a checkpoint's own dataset.json counts; a --dataset
    named but not there is refused even then."""
    import harness.evaluate as ev

    monkeypatch.setattr(ev, "DEFAULT_DATASET", str(tmp_path / "data" / "dataset.json"))   # no data set here
    with pytest.raises(ValueError, match="no-seed-check"):
        check_disjoint(eval_seeds(3), tmp_path / "none.json")
    with pytest.raises(ValueError, match="none given"):
        check_disjoint(eval_seeds(3), [])
    assert main(["--url", "http://127.0.0.1:9", "--scenes", "CBF-PutIntoBin-v1", "--seeds", "1",
                 "--out", str(tmp_path / "e")]) == 2
    assert "no-seed-check" in capsys.readouterr().err and not (tmp_path / "e").exists()
    assert main(["--url", "http://127.0.0.1:9", "--scenes", "CBF-PutIntoBin-v1", "--seeds", "1",
                 "--dataset", str(tmp_path / "none.json"), "--out", str(tmp_path / "e")]) == 2
    assert "no such file" in capsys.readouterr().err and not (tmp_path / "e").exists()
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "dataset.json").write_text(json.dumps({"seeds": {"stack_cube": [20_001]}}))
    assert seed_manifests(tmp_path / "none.json", ck) == [ck / "dataset.json"]
    assert main(["--url", "http://127.0.0.1:9", "--scenes", "CBF-PutIntoBin-v1", "--seeds", "2",
                 "--checkpoint", str(ck), "--out", str(tmp_path / "e")]) == 2
    assert "20001" in capsys.readouterr().err
    # the shipped checkpoint carries its data set's manifest, so make eval and make demo check on a clean clone
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[2] / "checkpoints" / "cbf-cpu-13skills"
    assert seed_manifests(None, shipped) == [shipped / "dataset.json"]
    check_disjoint(eval_seeds(50) + eval_seeds(50, SPLITS["val"]), seed_manifests(None, shipped))


def test_summary_scores_by_family():
    scenes = [("CBF-PutIntoBin-v1", "training", "cube_out_in"), ("CBF-TakeOutOfBin-v1", "training", "cube_out_in"),
              ("CBF-CubeOutAndIn-v1", "composition", "cube_out_in"),
              ("CBF-ObstacleAvoidanceBricks-v1", "composition", "obstacle_avoidance")]
    recs = [{"env_id": "CBF-PutIntoBin-v1", "seed": 1, "score": 1.0, "success": True, "sub_skills": {"put_into_bin": True}},
            {"env_id": "CBF-TakeOutOfBin-v1", "seed": 1, "score": 0.0, "success": False,
             "sub_skills": {"take_out_of_bin": False}},
            {"env_id": "CBF-CubeOutAndIn-v1", "seed": 1, "score": 0.5, "success": False,
             "sub_skills": {"take_out_of_bin": True, "put_into_bin": False}},
            {"env_id": "CBF-CubeOutAndIn-v1", "seed": 2, "score": 1.0, "success": True,
             "sub_skills": {"take_out_of_bin": True, "put_into_bin": True}},
            {"env_id": "CBF-ObstacleAvoidanceBricks-v1", "seed": 1, "score": 0.5, "sub_skills": {}}]
    s = summarize(recs, scenes, "abc", [1, 2], wall_s=3600.0, ran=5, sampling="ddim 1 step(s)")
    sg = s["scene_graph"]
    assert sg["single"] == {"cube_out_in": 0.5} and sg["composition"] == {"cube_out_in": 0.75}
    assert sg["held_out"] == {"CBF-ObstacleAvoidanceBricks-v1": 0.5} and sg["checkpoint_sha256"] == "abc"
    assert s["episodes_per_hour"] == 5.0
    row = next(r for r in s["scenes"] if r["env_id"] == "CBF-CubeOutAndIn-v1")
    assert row["sub_skills"] == {"take_out_of_bin": 1.0, "put_into_bin": 0.5}
    assert "| cube_out_in | 0.50 | 0.75 | 0.78 |" in markdown(s) and "sampling ddim 1 step(s)" in markdown(s)
    # the records name no segmenter: they were the oracle's; a row names the one its records name
    assert sg["segmenter"] == "oracle" and "by the oracle segmenter" in markdown(s)
    learned = summarize([{**r, "segmenter": "learned"} for r in recs], scenes, "abc", [1, 2])
    assert learned["scene_graph"]["segmenter"] == "learned"
    # the loop's settings are the records' own: named in the header only when the episodes ran with them
    assert not {"release_after_failure", "retry_failed"} & set(sg) and "tried once more" not in markdown(s)
    retried = summarize([{**r, "retry_failed": True} for r in recs], scenes, "abc", [1, 2])
    assert retried["scene_graph"]["retry_failed"] is True and "tried once more" in markdown(retried)


def test_evaluation_over_http(stack, tmp_path, capsys):
    out = tmp_path / "eval"
    manifest = tmp_path / "dataset.json"
    manifest.write_text(json.dumps({"seeds": {"put_into_bin": [0, 1]}}))
    args = ["--url", stack.s.url("planner"), "--scenes", "CBF-PutIntoBin-v1", "CBF-CubeOutAndIn-v1", "--seeds", "2",
            "--split", "test", "--workers", "2", "--max-steps", "16", "--out", str(out), "--dataset", str(manifest)]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("episodes")) == ["episodes.jsonl.gz"]
    eps = records.load(out)
    assert sorted(eps) == [(e, s) for e in ("CBF-CubeOutAndIn-v1", "CBF-PutIntoBin-v1")
                           for s in (EVAL_SEED_BASE, EVAL_SEED_BASE + 1)]
    rec = eps[("CBF-CubeOutAndIn-v1", EVAL_SEED_BASE)]
    assert rec["steps"] == 16 and rec["plan"] == rec["expected_plan"] and "wall_s" in rec
    with FocusClient(stack.s.url("planner")) as c:
        meta = c.metadata()
    assert rec["checkpoint_id"] == meta["checkpoint_id"] == "fresh-tiny-seed0" and meta["n_action_steps"] == 8
    assert (meta["sampler"], meta["denoise_steps"], meta["action_smoothing"]) == ("ddim", 1, 1)
    assert rec["sampling"] == meta["sampling"] == "ddim 1 step(s)"   # the planner's words
    table = json.loads((out / "table.json").read_text())["scene_graph"]
    assert table["seeds"] == 2 and set(table["composition"]) == {"cube_out_in"} and set(table["single"]) == {"cube_out_in"}
    assert (table["split"], table["seed_range"], table["on_budget"]) == ("test", [EVAL_SEED_BASE, EVAL_SEED_BASE + 1], "next")
    assert rec["on_budget"] == "next"
    assert rec["budgets"] == {s: SKILLS[s].step_budget for s in ("take_out_of_bin", "put_into_bin")}
    assert "test split" in (out / "results.md").read_text()
    assert (out / "scores.png").stat().st_size > 1000 and "| scene |" in (out / "results.md").read_text()
    capsys.readouterr()
    gz = out / "episodes.jsonl.gz"
    before = (gz.stat().st_mtime_ns, gz.read_bytes())
    assert main(args) == 0                                   # resumed: every episode is there already
    assert (gz.stat().st_mtime_ns, gz.read_bytes()) == before and not (out / "episodes.jsonl").exists()
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("composition_mean: ")
    assert main([*args[:-4], "--max-steps", "8", *args[-4:]]) == 0   # another step limit: run again, not reused
    eps = records.load(out)
    assert len(eps) == 4 and {r["steps"] for r in eps.values()} == {8}
    key = ("CBF-PutIntoBin-v1", EVAL_SEED_BASE)
    # other sampling (a record of a run cut short, in its journal): not reused either
    records.append(out, eps[key] | {"sampling": "ddim 2 step(s)"})
    assert records.load(out)[key]["sampling"] == "ddim 2 step(s)"
    assert main([*args[:-4], "--max-steps", "8", *args[-4:]]) == 0
    assert records.load(out)[key]["sampling"] == "ddim 1 step(s)" and not (out / "episodes.jsonl").exists()
    # an older run's folder (one JSON file per episode) resumes and is converted
    old = tmp_path / "old"
    (old / "episodes").mkdir(parents=True)
    for (e, s), r in records.load(out).items():
        (old / "episodes" / f"{e}.{s}.json").write_text(json.dumps(r))
    assert main([*args[:-4], "--max-steps", "8", "--out", str(old), *args[-2:]]) == 0
    assert records.load(old) == records.load(out) and not (old / "episodes").exists()


def _run_inline(monkeypatch, episode):
    """The evaluation's episodes in this process: ``episode(job)`` gives each job's record (and
    notes what would run) in place of a worker."""
    from concurrent.futures import Future

    class Pool:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, job):
            fut = Future()
            fut.set_result(episode(job))
            return fut

    monkeypatch.setattr("concurrent.futures.ProcessPoolExecutor", Pool)


def test_resume_skips_the_recorded_episodes_and_reruns_the_torn_one(tmp_path, monkeypatch):
    """A run killed while it wrote an episode: the episodes recorded before are not run again,
    the torn one is, and the run ends compacted."""
    import harness.evaluate as ev

    out = tmp_path / "eval"
    settings = {"checkpoint_id": "ck", "sampling": "ddim 1 step(s)", "conditioning": "skill text", "max_steps": 8,
                "return_to_start": False, "on_budget": "next", "budgets": {}, "episode_limit": 8}
    for seed in (EVAL_SEED_BASE, EVAL_SEED_BASE + 1):
        records.append(out, {"env_id": "CBF-PutIntoBin-v1", "seed": seed, "score": 1.0, "sample_seed": seed, **settings})
    with open(out / "episodes.jsonl", "ab") as f:            # the kill fell inside the third record's write
        f.write(b'{"env_id": "CBF-PutIntoBin-v1", "seed": 10002, "sco')
    ran = []

    def episode(job):
        ran.append(job[:2])
        return {"env_id": job[0], "seed": job[1], "score": 0.0, "sample_seed": job[1], **settings}

    _run_inline(monkeypatch, episode)
    scenes = [("CBF-PutIntoBin-v1", "training", "cube_out_in")]
    recs, n, unserved = ev.run("http://unused", scenes, eval_seeds(3), out, progress=False, max_steps=8,
                               **{k: settings[k] for k in ("checkpoint_id", "sampling", "conditioning")})
    assert ran == [("CBF-PutIntoBin-v1", EVAL_SEED_BASE + 2)] and n == 1 and not unserved
    assert sorted(r["seed"] for r in recs) == eval_seeds(3)
    assert [r["score"] for r in records.read(out)] == [1.0, 1.0, 0.0]
    assert sorted(p.name for p in out.iterdir()) == ["episodes.jsonl.gz"]


def test_resume_reruns_episodes_scored_otherwise(tmp_path, monkeypatch):
    """A recorded episode is reused only under the same budget rule, the sub-skills' budgets and
    step limit of now and the same scene variation: one from before the rule was recorded (it ran
    under "end"), one of the other rule, one under other budgets, one of a cluttered scene and one
    under the old fixed limit of 1,000 steps run again, as does one of two sub-goals whose hand opened
    on the way back after a failed one or one that retried a sub-goal. The hand opened after a
    failure changes nothing in an episode of one sub-goal: that one is reused."""
    import harness.evaluate as ev
    from cbfocus.sim.tasks.base import episode_limit

    out = tmp_path / "eval"
    base = {"checkpoint_id": "ck", "sampling": "s", "conditioning": "c", "max_steps": None, "return_to_start": True,
            "score": 1.0, "sub_skills": {"put_into_bin": True}}
    now = {"put_into_bin": SKILLS["put_into_bin"].step_budget}
    base["episode_limit"] = limit = episode_limit(["put_into_bin"])
    variants = [{"on_budget": "next", "budgets": now},                       # reused
                {"budgets": now},                                             # no rule recorded: "end"
                {"on_budget": "end", "budgets": now},                         # the other rule
                {"on_budget": "next", "budgets": {"put_into_bin": 350}},      # the old budget
                {"on_budget": "next"},                                        # no budgets recorded
                {"on_budget": "next", "budgets": now, "variation": "clutter"},   # another scene variation
                {"on_budget": "next", "budgets": now, "episode_limit": 1000},    # the old fixed limit
                {"on_budget": "next", "budgets": now, "release_after_failure": True},   # one sub-goal: reused
                {"on_budget": "next", "budgets": now, "release_after_failure": True,    # two: another return
                 "plan": [["put_into_bin", ["red cube", "bin"]], ["put_into_bin", ["blue cube", "bin"]]]},
                {"on_budget": "next", "budgets": now, "retry_failed": True}]   # with retries
    seeds = eval_seeds(len(variants), SPLITS["val"])
    for seed, v in zip(seeds, variants):
        records.append(out, {"env_id": "CBF-PutIntoBin-v1", "seed": seed, "sample_seed": seed, **base, **v})
    ran = []

    def episode(job):
        ran.append(job[1])
        return {"env_id": job[0], "seed": job[1], "sample_seed": job[1], **base, "on_budget": job[9], "budgets": now,
                "score": 0.0}

    _run_inline(monkeypatch, episode)
    recs, n, _ = ev.run("http://unused", [("CBF-PutIntoBin-v1", "training", "cube_out_in")], seeds, out,
                        progress=False, checkpoint_id="ck", sampling="s", conditioning="c", return_to_start=True,
                        on_budget="next")
    assert ran == seeds[1:7] + seeds[8:] and n == 8 and limit < 1000
    assert [r["score"] for r in sorted(recs, key=lambda r: r["seed"])] == [1.0] + [0.0] * 6 + [1.0] + [0.0] * 2


_ORPHAN = """
import multiprocessing as mp, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from harness.evaluate import _init_worker
pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                           initargs=("http://127.0.0.1:9", None, 1, False, os.getpid()))
pool.submit(time.sleep, 0).result()      # the worker is up and initialised
print(*pool._processes, flush=True)
pool.submit(time.sleep, 600)             # an episode that would outlive the evaluation
time.sleep(600)
"""


def test_workers_end_with_the_evaluation(tmp_path):
    """An evaluation killed hard (the launcher's SIGKILL, the OOM killer) takes its episode
    processes with it instead of leaving them to run their episodes to the end."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, "-c", _ORPHAN], cwd=root, stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        os.kill(worker, 0)                     # alive while the evaluation is
    finally:
        parent.kill()
        parent.wait()
    for _ in range(600):                       # a hang guard, not a time bound: the kernel signals at once
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            break
        try:
            os.waitpid(worker, os.WNOHANG)     # not our child: ChildProcessError
        except ChildProcessError:
            pass
        time.sleep(0.1)
    else:
        os.kill(worker, signal.SIGKILL)
        raise AssertionError("the episode process outlived the evaluation")


def test_same_loop_ignores_the_release_where_no_sub_goal_follows():
    """The hand opened after a failed sub-goal acts only where another sub-goal follows: an episode
    of one sub-goal without retries ran the same with it and without; one of two, or one that
    retries, did not."""
    import harness.evaluate as ev

    one, release = {"sub_skills": {"put_into_bin": False}}, {"release_after_failure": True}
    assert ev.same_loop(one, release) and ev.same_loop({**one, **release}, {})
    assert not ev.same_loop({**one, "retry_failed": True}, {**release, "retry_failed": True})
    two = {"sub_skills": {"take_out_of_bin": False}, "plan": [["take_out_of_bin", []], ["put_into_bin", []]]}
    assert not ev.same_loop(two, release) and ev.same_loop({**two, **release}, release)
    assert not ev.same_loop(one, {"retry_failed": True})
