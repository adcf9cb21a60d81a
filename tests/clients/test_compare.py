"""Two evaluations compared episode by episode on their shared seeds (clients.compare)."""

import json

import numpy as np
import pytest

from clients.compare import compare, main

SCENES = [("CBF-PutIntoBin-v1", "training", "cube_out_in"), ("CBF-StackCube-v1", "training", "blocks_stacking"),
          ("CBF-CubeOutAndIn-v1", "composition", "cube_out_in"),
          ("CBF-ObstacleAvoidanceBricks-v1", "composition", "obstacle_avoidance")]


def _run(path, scores, sampling="ddim 1 step(s)"):
    """An evaluation folder as clients.evaluate writes it: scores[(env_id, seed)] -> score."""
    (path / "episodes").mkdir(parents=True)
    for (env, seed), s in scores.items():
        (path / "episodes" / f"{env}.{seed}.json").write_text(json.dumps({"env_id": env, "seed": seed, "score": s}))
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
    # the seeds a try was chosen on left out
    later = compare(tmp_path / "a", tmp_path / "b", min_seed=10005, boots=100)
    assert later["seeds"] == list(range(10005, 10010)) and later["groups"]["single"]["diff"] == 0.0


def test_cli_writes_the_tables_and_refuses_what_it_cannot_compare(tmp_path, capsys):
    a = _run(tmp_path / "a", {("CBF-PutIntoBin-v1", 10000): 0.0, ("CBF-CubeOutAndIn-v1", 10000): 0.5})
    b = _run(tmp_path / "b", {("CBF-PutIntoBin-v1", 10000): 1.0, ("CBF-CubeOutAndIn-v1", 10000): 0.0})
    out = tmp_path / "cmp" / "ab.md"
    assert main([str(a), str(b), "--out", str(out), "--boots", "10"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1] == "single_diff: +1.0000 se: 0.0000 composition_diff: -0.5000 se: 0.0000"
    assert "| CBF-CubeOutAndIn-v1 | composition | 1 | 0.50 | 0.00 | -0.50 | 0.00 |" in out.read_text()
    assert json.loads(out.with_suffix(".json").read_text())["groups"]["single"]["b"] == 1.0
    for args, why in (([str(a), str(tmp_path / "none")], "is not an evaluation's folder"),
                      ([str(a), str(b), "--min-seed", "10001"], "share no episode from seed 10001 on"),
                      ([str(a), str(b), "--boots", "0"], "--boots must be at least 1")):
        with pytest.raises(SystemExit) as exc:
            main(args)
        assert exc.value.code == 2 and why in capsys.readouterr().err
