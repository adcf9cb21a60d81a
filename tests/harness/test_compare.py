"""Two evaluations compared episode by episode on their shared seeds (harness.compare)."""

import json

import numpy as np
import pytest

from harness import records
from harness.compare import compare, main

SCENES = [("CBF-PutIntoBin-v1", "training", "cube_out_in"), ("CBF-StackCube-v1", "training", "blocks_stacking"),
          ("CBF-CubeOutAndIn-v1", "composition", "cube_out_in"),
          ("CBF-ObstacleAvoidanceBricks-v1", "composition", "obstacle_avoidance")]


def _run(path, scores, sampling="ddim 1 step(s)", old_layout=False, extra=None):
    """An evaluation folder as harness.evaluate writes it (episodes.jsonl.gz, or with ``old_layout``
    one episodes/<env_id>.<seed>.json per episode, as it did before): scores[(env_id, seed)] -> score."""
    path.mkdir(parents=True)
    for (env, seed), s in scores.items():
        rec = {"env_id": env, "seed": seed, "score": s, **(extra or {})}
        if old_layout:
            (path / "episodes").mkdir(exist_ok=True)
            (path / "episodes" / f"{env}.{seed}.json").write_text(json.dumps(rec))
        else:
            records.append(path, rec)
    if not old_layout:
        records.compact(path)
        assert sorted(p.name for p in path.iterdir()) == ["episodes.jsonl.gz"]
    (path / "summary.json").write_text(json.dumps({
        "scene_graph": {"sampling": sampling, "checkpoint_sha256": "ab" * 32},
        "scenes": [{"env_id": e, "kind": k, "family": f} for e, k, f in SCENES]}))
    return path


def test_paired_differences_per_scene_and_group(tmp_path):
    seeds = range(10000, 10010)
    a = {(e, s): 0.0 for e, _, _ in SCENES for s in seeds}
    b = dict(a)
    for s in seeds[:5]:
        b[("CBF-PutIntoBin-v1", s)] = 1.0          # +0.5 on one skill, none on the other: +0.25 single
    for s in seeds:
        b[("CBF-CubeOutAndIn-v1", s)] = 0.5          # +0.5 on every seed: no spread, s.e. 0
    b[("CBF-StackCube-v1", 10010)] = 1.0             # only in B: not compared
    c = compare(_run(tmp_path / "a", a), _run(tmp_path / "b", b, "ddim 4 step(s)"), boots=500)
    rows = {r["env_id"]: r for r in c["scenes"]}
    assert rows["CBF-PutIntoBin-v1"]["diff"] == 0.5 and rows["CBF-PutIntoBin-v1"]["same"] == 0.5
    assert rows["CBF-StackCube-v1"]["episodes"] == 10 and rows["CBF-StackCube-v1"]["same"] == 1.0
    g = c["groups"]
    assert g["single"]["diff"] == pytest.approx(0.25) and g["single"]["episodes"] == 20
    # five of ten seeds gained 1: the scene mean's bootstrap s.e. is about sqrt(.25 / 10), halved over two scenes
    assert g["single"]["se"] == pytest.approx(np.sqrt(0.25 / 10) / 2, rel=0.25)
    assert g["single"]["ci95"][0] < 0.25 < g["single"]["ci95"][1]
    assert g["composition"] == {**g["composition"], "diff": 0.5, "se": 0.0, "scenes": 1, "a": 0.0, "b": 0.5}
    assert g["held_out"]["diff"] == 0.0 and g["held_out"]["scenes"] == 1     # the bricks kept apart
    assert (c["a_sampling"], c["b_sampling"]) == ("ddim 1 step(s)", "ddim 4 step(s)")
    assert c["seeds"] == list(seeds)
    # the seeds a try was chosen on left out, or only those kept
    later = compare(tmp_path / "a", tmp_path / "b", min_seed=10005, boots=100)
    assert later["seeds"] == list(range(10005, 10010)) and later["groups"]["single"]["diff"] == 0.0
    first = compare(tmp_path / "a", tmp_path / "b", max_seed=10004, boots=100)
    assert first["seeds"] == list(range(10000, 10005)) and first["groups"]["single"]["diff"] == 0.5


def test_the_error_is_paired_and_follows_the_seeds(tmp_path):
    """Scores that vary from seed to seed but move together in both runs give a paired s.e. of
    0 where independent means would differ by chance; a seed that helps every scene at once
    counts once per draw, not once per scene; scenes with other seeds resample on their own."""
    rng = np.random.default_rng(1)
    seeds = range(10000, 10040)
    a = {(e, s): float(rng.integers(0, 2)) for e, _, _ in SCENES for s in seeds}
    same = compare(_run(tmp_path / "a", a), _run(tmp_path / "b", dict(a)), boots=300)
    assert same["groups"]["single"] == {**same["groups"]["single"], "diff": 0.0, "se": 0.0}
    # B gains 1 on the same 20 seeds in both atomic-skill scenes: the two scenes' gains are one
    # seed's gain, so the s.e. is that of one scene's mean (0.5 / sqrt(40)), not 1/sqrt(2) of it
    lucky = set(seeds[::2])
    b = {k: (1.0 if k[1] in lucky and k[0] in ("CBF-PutIntoBin-v1", "CBF-StackCube-v1") else 0.0) for k in a}
    a0 = {k: 0.0 for k in a}
    c = compare(_run(tmp_path / "a0", a0), _run(tmp_path / "b1", b), boots=2000)
    assert c["groups"]["single"]["bootstrap"] == "seeds shared by the scenes"
    assert c["groups"]["single"]["se"] == pytest.approx(0.5 / np.sqrt(40), rel=0.15)
    # one scene with fewer seeds: each scene draws its own, and the two gains average out
    del b[("CBF-StackCube-v1", 10039)]
    c = compare(tmp_path / "a0", _run(tmp_path / "b2", b), boots=2000)
    assert c["groups"]["single"]["bootstrap"] == "seeds within each scene"
    assert c["groups"]["single"]["se"] == pytest.approx(0.5 / np.sqrt(40) / np.sqrt(2), rel=0.15)
    assert {r["env_id"]: r["episodes"] for r in c["scenes"]}["CBF-StackCube-v1"] == 39


def test_a_scene_of_unknown_kind_is_refused(tmp_path):
    a = _run(tmp_path / "a", {("CBF-PutIntoBin-v1", 10000): 0.0, ("CBF-Other-v1", 10000): 1.0})
    b = _run(tmp_path / "b", {("CBF-PutIntoBin-v1", 10000): 1.0, ("CBF-Other-v1", 10000): 1.0})
    with pytest.raises(ValueError, match="CBF-Other-v1: neither run's summary.json lists this scene"):
        compare(a, b)
    for run in (a, b):                                 # the runs without that scene
        kept = [r for r in records.read(run) if r["env_id"] != "CBF-Other-v1"]
        (run / "episodes.jsonl.gz").unlink()
        for r in kept:
            records.append(run, r)
        records.compact(run)
    assert compare(a, b)["groups"]["single"]["diff"] == 1.0
    doc = json.loads((b / "summary.json").read_text())
    doc["scenes"][0]["kind"] = "composition"           # B calls PutIntoBin a composition scene
    (b / "summary.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="CBF-PutIntoBin-v1: the runs' summary.json files disagree"):
        compare(a, b)


def test_cli_writes_the_tables_and_refuses_what_it_cannot_compare(tmp_path, capsys):
    a = _run(tmp_path / "a", {("CBF-PutIntoBin-v1", 10000): 0.0, ("CBF-CubeOutAndIn-v1", 10000): 0.5})
    b = _run(tmp_path / "b", {("CBF-PutIntoBin-v1", 10000): 1.0, ("CBF-CubeOutAndIn-v1", 10000): 0.0})
    out = tmp_path / "cmp" / "ab.md"
    assert main([str(a), str(b), "--out", str(out), "--boots", "10"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1] == "single_diff: +1.0000 se: 0.0000 composition_diff: -0.5000 se: 0.0000"
    assert "| CBF-CubeOutAndIn-v1 | composition | 1 | 0.500 | 0.000 | -0.500 | 0.00 |" in out.read_text()
    assert json.loads(out.with_suffix(".json").read_text())["groups"]["single"]["b"] == 1.0
    for args, why in (([str(a), str(tmp_path / "none")], "is not an evaluation's folder"),
                      ([str(a), str(b), "--min-seed", "10001"], "share no episode from seed 10001 on"),
                      ([str(a), str(b), "--boots", "0"], "--boots must be at least 1"),
                      ([str(a), str(b), "--out", str(tmp_path / "ab.json")], "--out must be a .md path")):
        with pytest.raises(SystemExit) as exc:
            main(args)
        assert exc.value.code == 2 and why in capsys.readouterr().err


def test_runs_in_either_layout_and_one_under_way(tmp_path):
    """A run in the new layout compared with an older folder (episodes/*.json), and with a run
    still under way (its journal, episodes.jsonl, not compacted yet): the same numbers."""
    seeds = range(10000, 10004)
    a = {(e, s): 0.0 for e, _, _ in SCENES for s in seeds}
    b = {k: (1.0 if k[0] == "CBF-PutIntoBin-v1" else 0.0) for k in a}
    new = compare(_run(tmp_path / "a", a), _run(tmp_path / "b", b), boots=50)
    old = compare(_run(tmp_path / "a_old", a, old_layout=True), tmp_path / "b", boots=50)
    assert old["groups"] == new["groups"] and old["scenes"] == new["scenes"]
    assert new["groups"]["single"]["diff"] == 0.5
    live = tmp_path / "b_live"
    live.mkdir()
    (live / "summary.json").write_bytes((tmp_path / "b" / "summary.json").read_bytes())
    for (env, seed), s in b.items():
        records.append(live, {"env_id": env, "seed": seed, "score": s})
    assert compare(tmp_path / "a", live, boots=50)["groups"] == new["groups"]


def test_the_scoring_rule_is_named_and_a_mixed_run_refused(tmp_path, capsys):
    """Runs scored under other budget rules or budgets compare with a warning that names both; a
    run whose own episodes mix rules is refused (a record without the rule ran under "end")."""
    keys = [(e, s) for e, _, _ in SCENES for s in range(20000, 20004)]
    new = {"on_budget": "next", "budgets": {"put_into_bin": 320}}
    old = _run(tmp_path / "old", {k: 0.0 for k in keys})
    moved = _run(tmp_path / "new", {k: 0.5 for k in keys}, extra=new)
    same = _run(tmp_path / "same", {k: 1.0 for k in keys}, extra=new)
    c = compare(moved, same)
    assert c["scoring_differs"] == 0 and c["a_scoring"] == c["b_scoring"] == "on_budget next"
    c = compare(old, moved)
    assert c["scoring_differs"] == len(keys) and (c["a_scoring"], c["b_scoring"]) == ("on_budget end", "on_budget next")
    assert main([str(old), str(moved)]) == 0
    assert "scored differently" in capsys.readouterr().err
    mixed = _run(tmp_path / "mixed", {k: 0.0 for k in keys[:4]}, extra=new)
    for k in keys[4:]:
        records.append(mixed, {"env_id": k[0], "seed": k[1], "score": 0.0})
    with pytest.raises(ValueError, match="mixes scoring rules"):
        compare(mixed, moved)
