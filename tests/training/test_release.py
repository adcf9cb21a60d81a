"""A run's policy as a shipped checkpoint: float16 weights loaded back as float32, the served
DDIM steps, and a model card that carries an evaluation only of these weights and sampling."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cbfocus.config import preset
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policy.checkpoint import WEIGHTS_FILE, build_net, load_checkpoint, save_checkpoint, sha256_file
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.training.release import main, release, training_command


def _run(tmp_path, store=None):
    torch.manual_seed(0)
    cfg = preset("tiny", diffusion=preset("tiny").diffusion.model_copy(update={"num_inference_steps": 2}))
    net = FocusPolicyNet(cfg).eval()
    rng = np.random.default_rng(0)
    norm = PolicyNormalizer.fit(rng.normal(size=(50, 9)), rng.uniform(-1, 1, size=(50, 8)))
    run = tmp_path / "run"
    meta = {"texts": ["a", "b"], "train": {"steps": 3}, **({"store": store} if store else {})}
    save_checkpoint(run / "checkpoint", net, cfg, norm, meta)
    (run / "loss.csv").write_text("step,loss\n1,0.5\n")
    return run, net


def _results(tmp_path, sha, sampling, conditioning="sub-goal text"):
    res = tmp_path / "results"
    res.mkdir(exist_ok=True)
    (res / "table.json").write_text(json.dumps({"scene_graph": {
        "single": {"cube_out_in": 0.9}, "composition": {"cube_out_in": 0.6}, "held_out": {}, "seeds": 10,
        "checkpoint_sha256": sha, "sampling": sampling,
        **({"conditioning": conditioning} if conditioning else {})}}))
    return res


def test_release_float16_steps_and_card(tmp_path):
    run, net = _run(tmp_path)
    out = release(run, tmp_path / "ship", denoise_steps=1)
    shipped = load_checkpoint(out)
    assert shipped.config.diffusion.num_inference_steps == 1          # the served step count
    assert load_checkpoint(run / "checkpoint").config.diffusion.num_inference_steps == 2   # the run keeps its own
    from safetensors import safe_open
    with safe_open(str(out / WEIGHTS_FILE), "pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys() if k.startswith("net.") and f.get_tensor(k).is_floating_point()} \
            == {torch.float16}
        assert {f.get_tensor(k).dtype for k in f.keys() if k.startswith("normalizer.")} == {torch.float32}
    loaded = build_net(shipped)
    for (k, a), (_, b) in zip(net.state_dict().items(), loaded.state_dict().items()):
        assert b.dtype == a.dtype, k
        torch.testing.assert_close(b, a.half().to(a.dtype), rtol=0, atol=0)
    card = (out / "MODEL_CARD.md").read_text()
    assert "DDIM 1 steps" in card and "Not evaluated yet" in card and (out / "loss.csv").is_file()

    sha = sha256_file(out / WEIGHTS_FILE)
    # an evaluation of these weights with the served sampling goes into the card ...
    release(run, out, results=_results(tmp_path, sha, "ddim 1 step(s)"), denoise_steps=1)
    card = (out / "MODEL_CARD.md").read_text()
    assert "| cube_out_in | 0.90 | 0.60 |" in card and "sampling ddim 1 step(s)" in card
    assert sha256_file(out / WEIGHTS_FILE) == sha    # releasing again writes the same weights
    # a table written before evaluations named the text input was conditioned on the sub-goal's
    release(run, out, results=_results(tmp_path, sha, "ddim 1 step(s)", None), denoise_steps=1)
    assert "| cube_out_in | 0.90 | 0.60 |" in (out / "MODEL_CARD.md").read_text()
    # ... one with other sampling or of other weights does not
    release(run, out, results=_results(tmp_path, sha, "ddim 2 step(s)"), denoise_steps=1)
    assert "Not evaluated yet" in (out / "MODEL_CARD.md").read_text()
    release(run, out, results=_results(tmp_path, "0" * 64, "ddim 1 step(s)"), denoise_steps=1)
    assert "Not evaluated yet" in (out / "MODEL_CARD.md").read_text()
    # ... nor one that conditioned the policy on other text than this checkpoint is served with
    release(run, out, results=_results(tmp_path, sha, "ddim 1 step(s)", "skill text"), denoise_steps=1)
    assert "Not evaluated yet" in (out / "MODEL_CARD.md").read_text()


def test_release_records_the_skills_training_texts(tmp_path):
    """A run trained before the trainer recorded each skill's text gets them from its store;
    the shipped policy then conditions on them."""
    from cbfocus.policy.policy import FocusPolicy
    from cbfocus.training.dataset import EpisodeInfo, EpisodeStore
    from tests.training.test_dataset import frame

    store = EpisodeStore(tmp_path / "store", "a", max_nodes=4, points_per_node=8, state_dim=2, action_dim=3)
    store.add_episode([frame(t) for t in range(3)], EpisodeInfo("put_into_bin"))
    run, _ = _run(tmp_path, store=str(store.path))
    out = release(run, tmp_path / "ship")
    assert load_checkpoint(out).meta["skill_texts"] == {"put_into_bin": "skill 3"}
    assert FocusPolicy.from_checkpoint(out).skill_texts == {"put_into_bin": "skill 3"}
    assert "training text of the sub-goal's atomic skill (1 skills" in (out / "MODEL_CARD.md").read_text()
    sha = sha256_file(out / WEIGHTS_FILE)
    release(run, out, results=_results(tmp_path, sha, "ddim 2 step(s)", "skill text"))
    assert "conditioned on the skill text" in (out / "MODEL_CARD.md").read_text()



def test_card_names_the_policy_a_fine_tuned_run_started_from(tmp_path):
    run, _ = _run(tmp_path)
    card = (release(run, tmp_path / "ship") / "MODEL_CARD.md").read_text()
    assert "started from" not in card
    ck = load_checkpoint(run / "checkpoint")
    save_checkpoint(run / "checkpoint", build_net(ck), ck.config, ck.normalizer,
                    {**ck.meta, "init_from": {"checkpoint_id": "7c5182415e75cead", "step": 22000, "store": "data/x"}})
    card = (release(run, tmp_path / "ship") / "MODEL_CARD.md").read_text()
    assert "weights started from policy `7c5182415e75cead` (22000 steps on data/x)" in card
    assert "frozen" not in card
    save_checkpoint(run / "checkpoint", build_net(ck), ck.config, ck.normalizer,
                    {**ck.meta, "init_from": {"checkpoint_id": "7c5182415e75cead", "step": 22000, "store": "data/x",
                                              "frozen_encoder": True}})
    card = (release(run, tmp_path / "ship") / "MODEL_CARD.md").read_text()
    assert "its graph encoder (node encoder and GAT) and state normalizer kept frozen" in card


def test_card_data_command_names_the_segmenter_of_the_frames(tmp_path):
    """A store segmented by a learned segmenter: the card's data command carries its checkpoint."""
    run, _ = _run(tmp_path)
    base = {"demos_per_skill": 2, "frame_stride": 4, "episodes": 2, "frames": 100, "store_seeds": {"stack_cube": [0, 1]}}
    (tmp_path / "oracle.json").write_text(json.dumps({**base, "segmenter": {"name": "oracle"}}))
    (tmp_path / "learned.json").write_text(json.dumps({**base, "composition_layouts": 100, "segmenter": {
        "name": "learned", "checkpoint": "checkpoints/segmenter", "weights": "d85ca6786fdeafcb"}}))
    card = (release(run, tmp_path / "ship", dataset=tmp_path / "oracle.json") / "MODEL_CARD.md").read_text()
    assert "`python -m cbfocus.sim dataset`: 2 scripted-expert" in card and "segmented by" not in card
    card = (release(run, tmp_path / "ship", dataset=tmp_path / "learned.json") / "MODEL_CARD.md").read_text()
    assert "`python -m cbfocus.sim dataset --composition-layouts 100 --segmenter-checkpoint checkpoints/segmenter`" in card
    assert "their frames segmented by the learned segmenter (weights `d85ca6786fdeafcb`)" in card


def test_release_cli_refuses_zero_steps(tmp_path, capsys):
    run, _ = _run(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([str(run), "--out", str(tmp_path / "ship"), "--denoise-steps", "0"])
    assert exc.value.code == 2
    assert "--denoise-steps must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "ship").exists()


def test_card_only_rewrites_the_evaluation_of_the_shipped_weights(tmp_path, capsys):
    """A new evaluation of shipped weights (more seeds) replaces the card's evaluation section
    without the training run; one of other weights is refused, naming why, and the card is kept."""
    run, _ = _run(tmp_path)
    out = release(run, tmp_path / "ship", denoise_steps=1)
    sha = sha256_file(out / WEIGHTS_FILE)
    release(run, out, results=_results(tmp_path, sha, "ddim 1 step(s)"), denoise_steps=1)
    before = (out / "MODEL_CARD.md").read_text()
    (tmp_path / "more").mkdir()
    res = _results(tmp_path / "more", sha, "ddim 1 step(s)")
    table = json.loads((Path(res) / "table.json").read_text())
    table["scene_graph"]["seeds"], table["scene_graph"]["composition"]["cube_out_in"] = 50, 0.81
    table["scene_graph"].update(split="test", seed_range=[10000, 10049], scoring="a spent budget moves on to the next sub-skill",
                                return_to_start=True, release_after_failure=True)
    (Path(res) / "table.json").write_text(json.dumps(table))
    assert main(["--card-only", "--out", str(out), "--results", str(res)]) == 0
    card = (out / "MODEL_CARD.md").read_text()
    assert "| cube_out_in | 0.90 | 0.81 | 0.78 |" in card and "50 seeds per scene" in card   # beside the paper's
    assert "of the test split (seeds 10000–10049)" in card and "a spent budget moves on to the next sub-skill;" in card
    # the loop the episodes ran under: the return and the hand opened after a failure, no retries
    assert "its hand opened on the way back after a failed sub-goal" in card and "tried once more" not in card
    assert "a spent budget ended the episode" in before   # a table from before the splits: the rule it ran under
    assert "Below the paper's composition success on cube_out_in." in before and "Below the paper" not in card
    assert card.count("## Evaluation") == 1 and card.split("## Evaluation")[0] == before.split("## Evaluation")[0]
    (tmp_path / "other").mkdir()
    other = _results(tmp_path / "other", "0" * 64, "ddim 1 step(s)")
    with pytest.raises(SystemExit) as exc:
        main(["--card-only", "--out", str(out), "--results", str(other)])
    assert exc.value.code == 2 and "other weights" in capsys.readouterr().err
    assert (out / "MODEL_CARD.md").read_text() == card


def test_card_only_serves_the_shipped_weights_with_other_steps(tmp_path, capsys):
    """A closed-loop evaluation with another DDIM step count becomes the served one without the
    run: the config and the card's sampling line change, the weights do not; an evaluation that
    sampled otherwise is refused and leaves the checkpoint as it was."""
    run, _ = _run(tmp_path)
    out = release(run, tmp_path / "ship", denoise_steps=1)
    sha = sha256_file(out / WEIGHTS_FILE)
    before = {f: (out / f).read_text() for f in ("config.json", "MODEL_CARD.md")}
    (tmp_path / "wrong").mkdir()
    wrong = _results(tmp_path / "wrong", sha, "ddim 2 step(s)")
    with pytest.raises(SystemExit) as exc:
        main(["--card-only", "--out", str(out), "--results", str(wrong), "--denoise-steps", "4"])
    assert exc.value.code == 2 and "it sampled 'ddim 2 step(s)'" in capsys.readouterr().err
    assert {f: (out / f).read_text() for f in before} == before
    with pytest.raises(SystemExit):
        main(["--card-only", "--out", str(out), "--results", str(wrong), "--denoise-steps", "101"])
    assert {f: (out / f).read_text() for f in before} == before

    res = _results(tmp_path, sha, "ddim 4 step(s)")
    assert main(["--card-only", "--out", str(out), "--results", str(res), "--denoise-steps", "4"]) == 0
    assert load_checkpoint(out).config.diffusion.num_inference_steps == 4
    assert sha256_file(out / WEIGHTS_FILE) == sha
    card = (out / "MODEL_CARD.md").read_text()
    assert "DDIM 4 steps" in card and "DDIM 1 steps" not in card
    assert "sampling ddim 4 step(s)" in card and "| cube_out_in | 0.90 | 0.60 |" in card


def test_card_only_serves_the_shipped_weights_with_smoothed_chunks(tmp_path, capsys):
    """The filter along the joint targets is a serving setting too: set on shipped weights, the
    card's serving line says so, and only an evaluation served that way goes into the card."""
    run, _ = _run(tmp_path)
    out = release(run, tmp_path / "ship", denoise_steps=1)
    sha = sha256_file(out / WEIGHTS_FILE)
    before = {f: (out / f).read_text() for f in ("config.json", "MODEL_CARD.md")}
    raw = _results(tmp_path, sha, "ddim 1 step(s)")
    with pytest.raises(SystemExit) as exc:
        main(["--card-only", "--out", str(out), "--results", str(raw), "--action-smoothing", "5"])
    assert exc.value.code == 2 and "joint targets smoothed over 5 actions" in capsys.readouterr().err
    assert {f: (out / f).read_text() for f in before} == before
    with pytest.raises(SystemExit) as exc:
        main(["--card-only", "--out", str(out), "--results", str(raw), "--action-smoothing", "4"])
    assert exc.value.code == 2 and "odd" in capsys.readouterr().err
    assert {f: (out / f).read_text() for f in before} == before

    (tmp_path / "smooth").mkdir()
    res = _results(tmp_path / "smooth", sha, "ddim 1 step(s), joint targets smoothed over 5 actions")
    assert main(["--card-only", "--out", str(out), "--results", str(res), "--action-smoothing", "5"]) == 0
    assert load_checkpoint(out).config.action_smoothing == 5 and sha256_file(out / WEIGHTS_FILE) == sha
    card = (out / "MODEL_CARD.md").read_text()
    assert "DDIM 1 steps; joint targets smoothed over 5 actions (binomial filter)" in card
    assert "sampling ddim 1 step(s), joint targets smoothed over 5 actions" in card
    assert main(["--card-only", "--out", str(out), "--results", str(raw), "--action-smoothing", "1"]) == 0
    assert "smoothed" not in (out / "MODEL_CARD.md").read_text()
    assert (out / "config.json").read_text() == before["config.json"]   # served as sampled again


def test_serving_steps_roll_back_on_any_failure(tmp_path, capsys):
    """A card that is missing (an OSError, not a refused evaluation) and a folder that is not a
    checkpoint give a clear exit 2, and the shipped config is left byte for byte as it was."""
    run, _ = _run(tmp_path)
    out = release(run, tmp_path / "ship", denoise_steps=1)
    sha = sha256_file(out / WEIGHTS_FILE)
    res = _results(tmp_path, sha, "ddim 4 step(s)")
    config = (out / "config.json").read_bytes()
    (out / "MODEL_CARD.md").unlink()
    with pytest.raises(SystemExit) as exc:
        main(["--card-only", "--out", str(out), "--results", str(res), "--denoise-steps", "4"])
    assert exc.value.code == 2 and "MODEL_CARD.md" in capsys.readouterr().err
    assert (out / "config.json").read_bytes() == config and not (out / "MODEL_CARD.md").exists()
    assert not list(out.glob("*.tmp"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exc:
        main(["--card-only", "--out", str(tmp_path / "empty"), "--results", str(res), "--denoise-steps", "4"])
    assert exc.value.code == 2 and "Traceback" not in capsys.readouterr().err


def test_card_command_carries_every_setting_that_differs_from_the_defaults(tmp_path):
    """The card's command is the run's: a fine-tune with its own learning rate, warm-up, initial
    weights, frozen encoder and history reads as those flags, and a run of the defaults as the
    ``make train`` it is."""
    run, _ = _run(tmp_path, store="data/skills.zarr")
    ck = load_checkpoint(run / "checkpoint")
    card = (release(run, tmp_path / "ship") / "MODEL_CARD.md").read_text()
    assert f"python -m cbfocus.training --store data/skills.zarr --out {run} --preset tiny" in card
    assert "--lr" not in card and "--init-from" not in card and "--n-obs-steps" not in card
    cfg = ck.config.model_copy(update={"n_obs_steps": ck.config.n_obs_steps + 1})
    train = {"num_steps": 1500, "batch_size": 64, "lr": 3e-5, "warmup_steps": 100, "seed": 0}
    save_checkpoint(run / "checkpoint", FocusPolicyNet(cfg), cfg, ck.normalizer,
                    {**ck.meta, "train": train, "init_from": {"checkpoint_id": "7c5182415e75cead", "step": 22000,
                                                              "path": "checkpoints/x", "frozen_encoder": True}})
    card = (release(run, tmp_path / "ship") / "MODEL_CARD.md").read_text()
    assert (f"--steps 1500 --batch-size 64 --lr 3e-05 --warmup-steps 100 --init-from checkpoints/x "
            f"--freeze-encoder --n-obs-steps {cfg.n_obs_steps} --action-space absolute\n") in card
    assert "--seed" not in card and "make train" not in card
    assert "- actions: 7 absolute arm joint targets and the gripper\n" in card
    shipped = {"store": "data/skills.zarr", "train": {**train, "lr": 1e-4, "warmup_steps": 500}}
    assert training_command(shipped, preset("cpu"), "runs/cbf-cpu").startswith("make train STEPS=1500   # = python")
    fp32 = {**shipped, "train": {**shipped["train"], "precision": "fp32", "checkpoint_every": 2000}}
    assert training_command(fp32, preset("cpu"), "runs/cbf-cpu").endswith("--precision fp32 --checkpoint-every 2000")


def test_card_command_carries_the_timesteps_and_the_skill_balance():
    train = {"num_steps": 1500, "batch_size": 64, "min_timestep": 90, "balance_skills": True}
    line = training_command({"store": "data/skills.zarr", "train": train}, preset("cpu"), "runs/x")
    assert line.endswith("--min-timestep 90 --balance-skills") and not line.startswith("make")
    plain = {**train, "min_timestep": 0, "balance_skills": False}
    assert training_command({"store": "data/skills.zarr", "train": plain}, preset("cpu"), "runs/cbf-cpu") \
        .startswith("make train")
    relative = preset("cpu", action_space="relative")
    assert training_command({"store": "data/skills.zarr", "train": train}, relative, "runs/x") \
        .endswith("--min-timestep 90 --balance-skills --action-space relative")
    hybrid = preset("cpu", action_space="relative", absolute_skills=["pull_cube_with_tool", "push_past_obstacle"])
    assert training_command({"store": "data/skills.zarr", "train": plain}, hybrid, "runs/cbf-cpu") \
        .endswith("--action-space relative --absolute-skills pull_cube_with_tool,push_past_obstacle")
    tuned = {"store": "data/skills.zarr", "train": plain, "init_from": {"path": "ckpt"}}   # says what it does not inherit
    assert training_command(tuned, preset("cpu", action_space="relative"), "runs/x") \
        .endswith("--init-from ckpt --action-space relative --absolute-skills ''")
    assert training_command(tuned, preset("cpu"), "runs/x").endswith("--init-from ckpt --action-space absolute")
    cheap = preset("cpu")
    cheap = cheap.model_copy(update={"unet": cheap.unet.model_copy(update={"cond_rank": 256,
                                                                          "diffusion_step_embed_dim": 64})})
    assert training_command({"store": "data/skills.zarr", "train": plain}, cheap, "runs/cbf-cpu") \
        .endswith("--cond-rank 256 --step-embed-dim 64")


def test_the_checkpoint_carries_its_data_sets_manifest(tmp_path, capsys):
    """The release copies the data set's manifest (the demonstrations' seeds) into the checkpoint,
    which an evaluation checks its seeds against; without one it says the evaluation will need it."""
    from harness.evaluate import seed_manifests

    run, _ = _run(tmp_path)
    manifest = {"seeds": {"put_into_bin": [0, 1, 3]}, "store_seeds": {"put_into_bin": [0, 1, 3]}, "frame_stride": 4,
                "demos_per_skill": 3, "episodes": 3, "frames": 30}
    (tmp_path / "dataset.json").write_text(json.dumps(manifest))
    out = release(run, tmp_path / "ship", dataset=tmp_path / "dataset.json")
    assert json.loads((out / "dataset.json").read_text()) == manifest
    assert seed_manifests(None, out) == [out / "dataset.json"]
    bare = release(run, tmp_path / "bare", dataset=tmp_path / "none.json")
    assert not (bare / "dataset.json").exists() and "--no-seed-check" in capsys.readouterr().err


def test_card_says_what_a_fine_tune_kept_and_which_layouts_its_data_holds(tmp_path):
    run, _ = _run(tmp_path)
    ck = load_checkpoint(run / "checkpoint")
    save_checkpoint(run / "checkpoint", build_net(ck), ck.config, ck.normalizer,
                    {**ck.meta, "init_from": {"checkpoint_id": "7c5182415e75cead", "step": 22000, "store": "data/x",
                                              "kept_normalizer": True}})
    manifest = {"store_seeds": {"push_past_obstacle": [0, 1, 30000]}, "frame_stride": 4, "demos_per_skill": 2,
                "episodes": 3, "frames": 30, "composition_layouts": 1}
    (tmp_path / "dataset.json").write_text(json.dumps(manifest))
    card = (release(run, tmp_path / "ship", dataset=tmp_path / "dataset.json") / "MODEL_CARD.md").read_text()
    assert "its normalizer kept (nothing fitted on this run's data)" in card and "normalizer started anew" not in card
    assert "`python -m cbfocus.sim dataset --composition-layouts 1`" in card
    assert "and 1 more of each tool skill in its composition layout" in card
    assert "| push_past_obstacle | 3 | 0–1, 30000 |" in card
    # a plain data set says neither
    manifest.pop("composition_layouts")
    (tmp_path / "dataset.json").write_text(json.dumps(manifest))
    card = (release(run, tmp_path / "plain", dataset=tmp_path / "dataset.json") / "MODEL_CARD.md").read_text()
    assert "composition layout" not in card and "`python -m cbfocus.sim dataset`:" in card


def test_card_command_names_the_graph_encoder_ablations():
    train = {"num_steps": 1500, "batch_size": 64}
    cfg = preset("cpu")
    ablate = lambda **kw: cfg.model_copy(update={"gat": type(cfg.gat).model_validate({**cfg.gat.model_dump(), **kw})})  # noqa: E731
    assert training_command({"store": "data/skills.zarr", "train": train}, ablate(encoder="concat"), "runs/x") \
        .endswith("--graph-encoder concat")
    assert training_command({"store": "data/skills.zarr", "train": train}, ablate(relations=False), "runs/x") \
        .endswith("--no-relations")
