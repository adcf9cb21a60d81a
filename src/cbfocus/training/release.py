"""A training run's policy as a checkpoint to ship, with its model card.

    python -m cbfocus.training.release runs/cbf-cpu --out checkpoints/cbf-cpu-13skills \\
        [--dataset data/dataset.json] [--results results/] [--command "..."] [--denoise-steps N]
    python -m cbfocus.training.release --card-only --out checkpoints/cbf-cpu-13skills --results results/ \
        [--denoise-steps N] [--action-smoothing K]

Writes ``<out>/`` (the EMA weights in float16, which halves the file; loading casts them back to
float32), ``<out>/loss.png``, ``<out>/loss.csv``, ``<out>/dataset.json`` (the data set's manifest:
the demonstrations' seeds, which an evaluation of the checkpoint keeps clear of) and
``<out>/MODEL_CARD.md``: the training command,
the data set (skills, demonstrations, seeds, frame stride), the steps, the loss curve, and the
evaluation numbers of ``results/table.json`` when given (only an evaluation of these weights with
this sampling). ``--denoise-steps`` sets the DDIM steps the checkpoint is served with (a serving
setting, not a trained one: ``bench/denoiser_choice.py`` chooses it). ``--card-only`` rewrites
only the evaluation section of a shipped card from a new evaluation of those weights; with
``--denoise-steps`` it first sets the steps the shipped weights are served with, and with
``--action-smoothing`` the width of the filter run along the served chunks' joint targets (the
weights and their sha256 stay as they are, the card's serving line follows), so a closed-loop
evaluation served otherwise can become the served one without the training run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import torch

from cbfocus.benchmark import PAPER_COMPOSITION

DATASET_FILE = "dataset.json"   # in a checkpoint folder: the manifest of the data set it was trained on


def _ranges(seeds: list[int]) -> str:
    """[0, 1, 2, 5] -> "0–2, 5"."""
    out, start, prev = [], None, None
    for s in sorted(seeds):
        if start is None:
            start = prev = s
        elif s == prev + 1:
            prev = s
        else:
            out.append(f"{start}–{prev}" if prev > start else f"{start}")
            start = prev = s
    if start is not None:
        out.append(f"{start}–{prev}" if prev > start else f"{start}")
    return ", ".join(out)


def _text_input(meta: dict) -> str:
    st = meta.get("skill_texts") or {}
    if not st:
        return "the sub-goal's own text"
    return (f"the training text of the sub-goal's atomic skill ({len(st)} skills; the objects a sub-goal binds "
            "reach the policy as its focus, not as words)")


def _action_space(cfg) -> str:
    """The card's line on what a chunk's arm targets are (``PolicyConfig.action_space``)."""
    J = cfg.action_dim - 1
    if cfg.action_space == "absolute":
        return f"{J} absolute arm joint targets and the gripper"
    line = f"{J} arm joint targets as offsets from the newest frame's joints (serving adds them back), the gripper absolute"
    if cfg.absolute_skills:
        line += (f"; absolute joint targets for {', '.join(cfg.absolute_skills)} (a per-skill action space, "
                 "each with its own normalizer)")
    return line


SERVING_LINE = "- history: "


def _serving_line(cfg) -> str:
    """The card's line on what the policy sees and how its chunks are made (``serve_with``
    rewrites it when the serving settings change)."""
    return (f"{SERVING_LINE}{cfg.n_obs_steps} frames {cfg.obs_stride} steps apart; chunk: horizon {cfg.horizon}, "
            f"{cfg.n_action_steps} executed; {cfg.points_per_node} points per node; "
            f"{cfg.diffusion.prediction_type} prediction, DDIM {cfg.diffusion.num_inference_steps} steps"
            + (f"; joint targets smoothed over {cfg.action_smoothing} actions (binomial filter)"
               if cfg.action_smoothing > 1 else ""))


def training_command(meta: dict, cfg, run: Path | str) -> str:
    """The ``python -m cbfocus.training`` command of a run, made from its recorded settings: every
    flag that differs from the command's defaults (the learning rate, the warm-up, the seed, the
    precision, the device, the checkpoint and log intervals, the timesteps drawn, balanced skills,
    the weights it started from, a frozen encoder, a history, action space, FiLM conditioning or
    graph encoder other than the preset's), so that the card's command reproduces the run. A run of the defaults
    on the default store reads as the ``make train`` it is."""
    from cbfocus.config import TrainConfig, preset

    train, base = meta.get("train", {}), TrainConfig()
    steps = train.get("num_steps")
    flags = [f"--store {meta.get('store')}", f"--out {run}", f"--preset {cfg.preset}", f"--steps {steps}",
             f"--batch-size {train.get('batch_size')}"]
    extra = [f"--{name.replace('_', '-')} {train[name]}"
             for name in ("lr", "warmup_steps", "seed", "precision", "device", "checkpoint_every", "log_every",
                          "min_timestep")
             if name in train and train[name] != getattr(base, name)]
    if train.get("balance_skills"):
        extra.append("--balance-skills")
    src = meta.get("init_from")
    if src:
        extra.append(f"--init-from {src.get('path', src.get('checkpoint_id'))}")
        if src.get("frozen_encoder"):
            extra.append("--freeze-encoder")
        if src.get("kept_normalizer"):
            extra.append("--keep-normalizer")
    if cfg.n_obs_steps != preset(cfg.preset).n_obs_steps:
        extra.append(f"--n-obs-steps {cfg.n_obs_steps}")
    # a fine-tune would otherwise inherit its start's action space and absolute skills
    if cfg.action_space != preset(cfg.preset).action_space or src:
        extra.append(f"--action-space {cfg.action_space}")
    if cfg.absolute_skills or (src and cfg.action_space == "relative"):
        extra.append(f"--absolute-skills {','.join(cfg.absolute_skills) or repr('')}")
    base_unet = preset(cfg.preset).unet
    if cfg.unet.cond_rank != base_unet.cond_rank:
        extra.append(f"--cond-rank {cfg.unet.cond_rank}")
    if cfg.unet.diffusion_step_embed_dim != base_unet.diffusion_step_embed_dim:
        extra.append(f"--step-embed-dim {cfg.unet.diffusion_step_embed_dim}")
    if cfg.type != "scene_graph":   # another policy type sets its own graph encoder (DP3: one node, no edges)
        extra.append(f"--policy-type {cfg.type}")
    else:
        if cfg.gat.encoder != preset(cfg.preset).gat.encoder:   # the paper's ablations of the graph encoder
            extra.append(f"--graph-encoder {cfg.gat.encoder}")
        if not cfg.gat.relations:
            extra.append("--no-relations")
    line = f"python -m cbfocus.training {' '.join(flags + extra)}"
    if extra or meta.get("store") != "data/skills.zarr" or str(run) != "runs/cbf-cpu" or cfg.preset != "cpu":
        return line
    return f"make train STEPS={steps}   # = {line}"


def model_card(ckpt, run: Path, dataset: dict | None, results: dict | None, command: str | None) -> str:
    meta, cfg = ckpt.meta, ckpt.config
    train = meta.get("train", {})
    lines = [f"# Compose by Focus policy `{ckpt.checkpoint_id}`", "",
             f"One {_kind(cfg)} diffusion policy over the benchmark's atomic skills ({len(meta.get('texts', []))} skill "
             f"texts), preset `{cfg.preset}`, trained by this project's pipeline only. Weights: the EMA, stored in "
             "float16.", "", "## How it was made", ""]
    command = command or training_command(meta, cfg, run)
    lines += ["```", command, "```", ""]
    lines += [f"- steps: {meta.get('step')}, global batch {train.get('batch_size')}, lr {train.get('lr')}, "
              f"warm-up {train.get('warmup_steps')}, seed {train.get('seed')}, {meta.get('processes', 1)} process(es), "
              f"precision {meta.get('precision', 'float32')}",
              _serving_line(cfg),
              f"- text input: {_text_input(meta)}",
              f"- actions: {_action_space(cfg)}",
              f"- masks: {_masks(meta)}"]
    if meta.get("init_from"):
        src = meta["init_from"]
        if src.get("frozen_encoder"):
            lines.append(f"- weights started from policy `{src.get('checkpoint_id')}` ({src.get('step')} steps on "
                         f"{src.get('store')}), its graph encoder (node encoder and GAT) and "
                         f"{'normalizer' if src.get('kept_normalizer') else 'state normalizer'} kept frozen: "
                         "this run trained the text projection and the U-Net on the graph features of that encoder; "
                         "optimizer and schedule started anew")
        else:
            kept = ("its normalizer kept (nothing fitted on this run's data); optimizer and schedule started anew"
                    if src.get("kept_normalizer") else "optimizer, schedule and normalizer started anew on this run's data")
            lines.append(f"- weights started from policy `{src.get('checkpoint_id')}` ({src.get('step')} steps on "
                         f"{src.get('store')}); {kept}")
    lines.append("")
    if dataset:
        layouts = dataset.get("composition_layouts") or 0
        seg = dataset.get("segmenter") or {"name": "oracle"}
        points = (dataset.get("observation") or {}).get("kind") == "points"
        learned = seg.get("name") not in ("oracle", "none")
        flags = (f" --composition-layouts {layouts}" if layouts else "") + \
            (f" --segmenter-checkpoint {seg.get('checkpoint')}" if learned else "") + \
            (f" --observation points --points {dataset.get('points_per_node')}" if points else "")
        lines += ["## Data", "", f"`python -m cbfocus.sim dataset{flags}`: "
                  f"{dataset['demos_per_skill']} scripted-expert demonstrations per skill in its plain training scene"
                  + (f", and {layouts} more of each tool skill in its composition layout (the cube where the family's "
                     "composition scene puts it, only the skill's own objects)" if layouts else "")
                  + (f", their frames segmented by the {seg['name']} segmenter (weights `{seg.get('weights')}`)"
                     if learned else "")
                  + f"; every {dataset['frame_stride']}th step rendered ({dataset['episodes']} episodes, "
                  f"{dataset['frames']} steps).", "",
                  "| skill | demonstrations | seeds |", "|---|---|---|"]
        for skill, seeds in dataset.get("store_seeds", {}).items():
            lines.append(f"| {skill} | {len(seeds)} | {_ranges(seeds)} |")
        lines.append("")
    lines += ["## Loss", "", "![loss](loss.png)", ""]
    lines += evaluation_section(results)
    return "\n".join(lines)


def _kind(cfg) -> str:
    """The card's words for a policy type."""
    return {"scene_graph": "scene-graph", "dp3": "DP3 (whole-scene points)"}.get(cfg.type, f"`{cfg.type}`")


def _masks(meta: dict) -> str:
    """What segmented the frames the run trained on (a run recorded before the store said: the oracle)."""
    obs = meta.get("observation") or {"kind": "graph"}
    if obs.get("kind") == "points":
        return (f"none: the whole scene's points inside the workspace box {obs.get('lo')}..{obs.get('hi')}, "
                "with no segmentation (the checkpoint carries the box; any `CBF_SEGMENTER` serves it alike)")
    seg = meta.get("segmenter") or {"name": "oracle"}
    if seg.get("name") == "oracle":
        return "the oracle's (the simulator's ids); serve with `CBF_SEGMENTER=oracle` for the observations it trained on"
    return (f"the {seg['name']} segmenter's (`{seg.get('checkpoint')}`, weights `{seg.get('weights')}`); serve with "
            f"`CBF_SEGMENTER={seg['name']}` and that checkpoint for the observations it trained on")


EVALUATION_HEAD = "## Evaluation"


def evaluation_section(results: dict | None) -> list[str]:
    """The card's last section: the evaluation table of ``results`` (a ``table.json``), or "not evaluated"."""
    if not results:
        return [EVALUATION_HEAD, "", "Not evaluated yet.", ""]
    sg = results["scene_graph"]
    lines = [f"{EVALUATION_HEAD} (closed loop over HTTP, `python -m harness.evaluate`)", "",
             f"{sg['seeds']} seeds per scene"
             + (f" of the {sg['split']} split (seeds {sg['seed_range'][0]}–{sg['seed_range'][1]})"
                if sg.get("split") and sg.get("seed_range") else "")
             + ", disjoint from the demonstrations' seeds; "
             + (f"{sg['scoring']}; " if sg.get("scoring") else "a spent budget ended the episode; ")
             + "sampling "
             f"{sg.get('sampling') or 'not recorded'}; conditioned on the {sg.get('conditioning') or 'sub-goal text'}"
             + ("; between sub-goals the arm went back to its start pose (the planner's default)"
                if sg.get("return_to_start") else "")
             + (", its hand opened on the way back after a failed sub-goal (the default)"
                if sg.get("release_after_failure") else "")
             + ("; each failed sub-goal tried once more after the plan's last (not the paper's scoring)"
                if sg.get("retry_failed") else "") + ".",
             "",
             "| family | single | composition | paper (composition) |", "|---|---|---|---|"]
    below = []
    for fam in sorted(set(sg.get("single", {})) | set(sg.get("composition", {}))):
        s, c, p = sg["single"].get(fam), sg["composition"].get(fam), PAPER_COMPOSITION.get(fam)
        lines.append(f"| {fam} | {'—' if s is None else f'{s:.2f}'} | {'—' if c is None else f'{c:.2f}'} | "
                     f"{'—' if p is None else f'{p:.2f}'} |")
        if c is not None and p is not None and c < p:
            below.append(fam)
    for env_id, v in sg.get("held_out", {}).items():
        lines.append(f"| held out: {env_id} | | {v:.2f} | |")
    lines.append("")
    if below:
        lines += [f"Below the paper's composition success on {', '.join(below)}. What was tried, with each try's "
                  "numbers, and the failure modes seen in the episodes and videos: the project's docs/experiments.md.",
                  ""]
    return lines


def _results_of(shipped, out: Path, results: str | Path | None) -> tuple[dict | None, str]:
    """``results/table.json`` when it evaluated ``shipped``, the checkpoint loaded from ``out``
    (its weights, sampling and text input), else None; and why not."""
    from cbfocus.policy.checkpoint import WEIGHTS_FILE, sha256_file
    from cbfocus.policy.policy import skill_texts_of
    from cbfocus.runner import PolicyInfo

    if not results or not (Path(results) / "table.json").is_file():
        return None, f"no table.json in {results!r}"
    res = json.loads((Path(results) / "table.json").read_text())
    sg = res.get("scene_graph", {})
    cfg = shipped.config
    info = PolicyInfo.of(cfg, shipped.checkpoint_id, skill_texts_of(shipped.meta))
    served, conditioning = info.sampling, info.conditioning
    if sg.get("checkpoint_sha256") != sha256_file(out / WEIGHTS_FILE):
        return None, "it evaluated other weights (checkpoint_sha256)"
    if sg.get("sampling") != served:
        return None, f"it sampled {sg.get('sampling')!r}, the checkpoint is served with {served!r}"
    if sg.get("conditioning", "sub-goal text") != conditioning:
        return None, f"it conditioned on the {sg.get('conditioning', 'sub-goal text')}, the checkpoint on the {conditioning}"
    return res, ""


def _check_steps(cfg, steps: int) -> None:
    if not 1 <= steps <= cfg.diffusion.num_train_timesteps:
        raise ValueError(f"denoise_steps must be 1..{cfg.diffusion.num_train_timesteps}, got {steps}")


def serve_with(out: str | Path, denoise_steps: int | None = None, results: str | Path | None = None,
               action_smoothing: int | None = None) -> Path:
    """Serve the shipped checkpoint ``out`` with ``denoise_steps`` DDIM steps and/or
    ``action_smoothing`` (the filter's width along the chunks' joint targets): its config and its
    card's serving line change, its weights (and their sha256) do not. With ``results``, the
    card's evaluation section is then rewritten from that evaluation (``refresh_card``), which
    must have sampled this way. On any failure both files are put back byte for byte."""
    from cbfocus.policy.checkpoint import CONFIG_FILE, load_checkpoint

    out = Path(out)
    cfg = load_checkpoint(out).config
    if denoise_steps is not None:
        _check_steps(cfg, denoise_steps)
    if action_smoothing is not None:
        cfg.model_validate({**cfg.model_dump(), "action_smoothing": action_smoothing})   # odd, in range
    files = [out / CONFIG_FILE, out / "MODEL_CARD.md"]
    saved = {f: f.read_bytes() for f in files if f.is_file()}
    tmp = out / (CONFIG_FILE + ".tmp")
    try:
        doc = json.loads(files[0].read_text())
        if denoise_steps is not None:
            doc["policy"]["diffusion"]["num_inference_steps"] = denoise_steps
        if action_smoothing is not None:
            doc["policy"]["action_smoothing"] = action_smoothing
        tmp.write_text(json.dumps(doc, indent=2))
        tmp.replace(files[0])
        cfg = load_checkpoint(out).config    # still a valid checkpoint
        card = files[1]
        if card.is_file():
            lines = card.read_text().split("\n")
            at = [i for i, line in enumerate(lines) if line.startswith(SERVING_LINE)]
            if not at:
                raise ValueError(f"{card} has no line starting {SERVING_LINE!r} to rewrite")
            lines[at[0]] = _serving_line(cfg)
            card.write_text("\n".join(lines))
        if results is not None:
            refresh_card(out, results)
    except BaseException:
        tmp.unlink(missing_ok=True)
        for f, data in saved.items():
            f.write_bytes(data)
        raise
    return out


def refresh_card(out: str | Path, results: str | Path) -> Path:
    """Rewrite the evaluation section of a shipped checkpoint's card from a new evaluation of it
    (more seeds, say), keeping the rest; the training run is not needed."""
    from cbfocus.policy.checkpoint import load_checkpoint

    out = Path(out)
    card = out / "MODEL_CARD.md"
    res, why = _results_of(load_checkpoint(out), out, results)
    if res is None:
        raise ValueError(f"{results}/table.json is not an evaluation of {out}: {why}")
    text = card.read_text()
    head = text.find("\n" + EVALUATION_HEAD)
    kept = text if head < 0 else text[:head + 1]
    card.write_text(kept.rstrip("\n") + "\n\n" + "\n".join(evaluation_section(res)))
    return card


def release(run: str | Path, out: str | Path, dataset: str | Path | None = None, results: str | Path | None = None,
            command: str | None = None, denoise_steps: int | None = None, store: str | Path | None = None,
            action_smoothing: int | None = None) -> Path:
    from cbfocus.policy.checkpoint import build_net, load_checkpoint, save_checkpoint

    run, out = Path(run), Path(out)
    ckpt = load_checkpoint(run / "checkpoint")
    net = build_net(ckpt)
    cfg = ckpt.config
    if denoise_steps is not None:
        _check_steps(cfg, denoise_steps)
        cfg = cfg.model_copy(update={"diffusion": cfg.diffusion.model_copy(update={"num_inference_steps": denoise_steps})})
    if action_smoothing is not None:
        cfg = cfg.model_validate({**cfg.model_dump(), "action_smoothing": action_smoothing})   # odd, in range
    meta = dict(ckpt.meta)
    if "skill_texts" not in meta:   # a run trained before the trainer recorded them: read its store
        store = store or meta.get("store")
        if store and Path(store).is_dir():
            from cbfocus.training.dataset import EpisodeStore

            eps = meta.get("episodes")
            meta["skill_texts"] = EpisodeStore(store).skill_texts(eps if isinstance(eps, list) else None)
        else:
            print(f"warning: the run records no skill texts and its store {store!r} is not here (--store): "
                  "the checkpoint is conditioned on each sub-goal's own text", file=sys.stderr)
    save_checkpoint(out, net, cfg, ckpt.normalizer, meta, weights_dtype=torch.float16)
    shipped = load_checkpoint(out)
    for name in ("loss.png", "loss.csv"):
        if (run / name).is_file():
            shutil.copy(run / name, out / name)
    ds = json.loads(Path(dataset).read_text()) if dataset and Path(dataset).is_file() else None
    if ds is not None:
        (out / DATASET_FILE).write_text(json.dumps(ds, indent=1) + "\n")
    else:
        print(f"warning: no data set manifest at {dataset!r}: the checkpoint names no demonstration seeds, and an "
              "evaluation of it needs --dataset or --no-seed-check", file=sys.stderr)
    res, _ = _results_of(shipped, out, results)   # an evaluation of other weights, sampling or text input is left out
    (out / "MODEL_CARD.md").write_text(model_card(shipped, run, ds, res, command))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cbfocus.training.release", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", nargs="?", help="a training run's folder (holds checkpoint/)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--dataset", default="data/dataset.json")
    ap.add_argument("--results", help="an evaluation's folder (its table.json goes into the card)")
    ap.add_argument("--command", help="the training command, for the card (default: made from the run's settings)")
    ap.add_argument("--denoise-steps", type=int, help="DDIM steps to serve with (default: the run's)")
    ap.add_argument("--action-smoothing", type=int,
                    help="the width of the binomial filter run along the served chunks' joint "
                         "targets (odd; 1: none)")
    ap.add_argument("--store", help="the run's episode store, for the skill texts of a run that did not record them "
                                    "(default: the store the run names)")
    ap.add_argument("--card-only", action="store_true",
                    help="only rewrite the evaluation section of --out's card from --results (no run needed); "
                         "with --denoise-steps or --action-smoothing, first serve --out's weights so")
    args = ap.parse_args(argv)
    if args.denoise_steps is not None and args.denoise_steps < 1:
        ap.error("--denoise-steps must be at least 1")
    if args.card_only:
        if not args.results:
            ap.error("--card-only needs --results")
        from cbfocus.policy.checkpoint import CheckpointError

        try:
            if args.denoise_steps is not None or args.action_smoothing is not None:
                serve_with(args.out, args.denoise_steps, args.results, args.action_smoothing)
                print(Path(args.out) / "MODEL_CARD.md")
            else:
                print(refresh_card(args.out, args.results))
        except (ValueError, OSError, CheckpointError) as exc:
            ap.error(str(exc))
        return 0
    if args.run is None:
        ap.error("the run's folder is needed (or --card-only)")
    try:
        print(release(args.run, args.out, args.dataset, args.results, args.command, args.denoise_steps, args.store,
                      args.action_smoothing))
    except ValueError as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
