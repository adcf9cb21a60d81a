"""Two checkpoints of one policy mixed in weight space: a fine-tune pulled part of the way back
towards the policy it started from.

    python -m cbfocus.training.interpolate START FINE_TUNED --alpha 0.5 --out checkpoints/mixed \\
        [--results results/]

Every weight becomes ``(1 - alpha) * START + alpha * FINE_TUNED`` (``alpha`` 0 gives the start
policy back, 1 the fine-tune), the weight-space ensembling of robust fine-tuning (WiSE-FT,
Wortsman et al., 2022): a fine-tune on new layouts that lost some of what its start policy could
do may keep most of both at a point between them. The second must be a fine-tune of the first
(its ``init_from``), the same network (the config but for how it is served, the weight names and
shapes), with the same normalizer (``--keep-normalizer`` keeps it) and the same skill texts;
anything else is refused, since the mix would read scalings or texts one of its parents never saw.

Writes ``<out>/`` like a release (weights in float16, the normalizer in float32; served as the
fine-tune is), ``<out>/dataset.json`` (both parents' demonstration seeds, so an evaluation keeps
clear of either, and each parent's manifest) and ``<out>/MODEL_CARD.md`` (the parents' commands,
``alpha``, and the evaluation of ``--results`` when it is of these weights). The folder is made
aside and renamed in at the end; ``--out`` may not be either parent.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from cbfocus.policy.checkpoint import CheckpointError, build_net, load_checkpoint, replace_folder, save_checkpoint
from cbfocus.training.release import DATASET_FILE, _results_of, evaluation_section


# How a checkpoint is served, not what it learned: the mix is served as the fine-tune is.
SERVING = {"diffusion": {"sampler", "num_inference_steps"}, "action_smoothing": True}


def _same(a, b, what: str) -> None:
    if a != b:
        raise ValueError(f"the two checkpoints differ in {what}: they are not one policy to mix")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not readable JSON ({exc})") from None


def merge_manifests(manifests: dict[str, dict]) -> dict:
    """One data-set manifest naming every demonstration seed of every parent's manifest (keyed by
    the parent's checkpoint id), and each parent's own manifest beside them."""
    out: dict = {"seeds": {}, "store_seeds": {}, "parents": manifests}
    for key in ("seeds", "store_seeds"):
        merged: dict[str, set[int]] = {}
        for m in manifests.values():
            for skill, seeds in (m.get(key) or {}).items():
                merged.setdefault(skill, set()).update(int(s) for s in seeds)
        out[key] = {skill: sorted(v) for skill, v in merged.items()}
    return out


def check_one_policy(a, b) -> None:
    """Refuse two checkpoints that are not a policy and its own fine-tune."""
    mine, theirs = a.config.model_dump(exclude=SERVING), b.config.model_dump(exclude=SERVING)
    if mine != theirs:
        diff = sorted(k for k in mine if mine[k] != theirs.get(k))
        raise ValueError(f"the two checkpoints differ in their policy config ({', '.join(diff)}): they are not one "
                         "policy to mix")
    _same(sorted(a.state_dict), sorted(b.state_dict), "their weight names")
    for k, wa in a.state_dict.items():
        wb = b.state_dict[k]
        if wa.shape != wb.shape:
            raise ValueError(f"the two checkpoints differ in the shape of {k}")
        if not wa.is_floating_point() and not torch.equal(wa, wb):
            raise ValueError(f"the two checkpoints differ in {k}, which is not a float tensor to mix")
    ta, tb = a.normalizer.tensors(), b.normalizer.tensors()
    _same(sorted(ta), sorted(tb), "their normalizer")
    for k in ta:
        if not np.array_equal(ta[k], tb[k]):
            raise ValueError(f"the two checkpoints differ in their normalizer ({k}): fine-tune with "
                             "--keep-normalizer for a policy to mix with its start")
    _same(a.meta.get("skill_texts"), b.meta.get("skill_texts"), "their skill texts")
    started = (b.meta.get("init_from") or {}).get("checkpoint_id")
    if started != a.checkpoint_id:
        raise ValueError(f"the fine-tune started from policy {started!r}, not from {a.checkpoint_id!r}: give the "
                         "start policy first, then its fine-tune")


def interpolate(start: str | Path, fine_tuned: str | Path, alpha: float, out: str | Path,
                results: str | Path | None = None, command: str | None = None) -> Path:
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], not {alpha}")
    start, fine_tuned, out = Path(start), Path(fine_tuned), Path(out)
    if out.resolve() in (start.resolve(), fine_tuned.resolve()):
        raise ValueError(f"--out {out} is one of the two checkpoints: the mix goes into a folder of its own")
    a, b = load_checkpoint(start), load_checkpoint(fine_tuned)
    check_one_policy(a, b)
    manifests = {ck.checkpoint_id: _read_json(ck.path / DATASET_FILE) for ck in (a, b)
                 if (ck.path / DATASET_FILE).is_file()}
    for ck in (a, b):
        if ck.checkpoint_id not in manifests:
            print(f"warning: {ck.path} holds no data set manifest: the mix's dataset.json lacks its demonstration "
                  "seeds", file=sys.stderr)
    if results is not None and (Path(results) / "table.json").is_file():
        _read_json(Path(results) / "table.json")
    made = {ck.checkpoint_id: _made(ck.path) for ck in (a, b)}
    a.state_dict = {k: torch.lerp(wa, b.state_dict[k], alpha) if wa.is_floating_point() else wa
                    for k, wa in a.state_dict.items()}
    net = build_net(a)
    meta = {"skill_texts": b.meta.get("skill_texts"),
            "interpolated": {"start": a.checkpoint_id, "fine_tuned": b.checkpoint_id, "alpha": alpha,
                             "start_path": str(start), "fine_tuned_path": str(fine_tuned),
                             "start_meta": a.meta, "fine_tuned_meta": b.meta}}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".tmp-mix-{out.name}-{os.getpid()}"
    try:   # the whole folder is made aside and renamed in at the end: a failure leaves --out as it was
        save_checkpoint(tmp, net, b.config, b.normalizer, meta, weights_dtype=torch.float16)
        shipped = load_checkpoint(tmp)
        if manifests:
            (tmp / DATASET_FILE).write_text(json.dumps(merge_manifests(manifests), indent=1) + "\n")
        res, why = _results_of(shipped, tmp, results)
        if results is not None and res is None:
            print(f"warning: {results} is left out of the card: {why}", file=sys.stderr)
        command = command or (f"python -m cbfocus.training.interpolate {start} {fine_tuned} --alpha {alpha:g} "
                              f"--out {out}" + (f" --results {results}" if results is not None else ""))
        (tmp / "MODEL_CARD.md").write_text(card(shipped.checkpoint_id, a, b, alpha, made, res, command))
        replace_folder(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out


def _made(path: Path | None) -> str:
    """The first command of a parent's card, if it has one."""
    text = (path / "MODEL_CARD.md").read_text() if path and (path / "MODEL_CARD.md").is_file() else ""
    parts = text.split("```")
    return parts[1].strip() if len(parts) > 2 else "(no model card)"


def card(cid: str, a, b, alpha: float, made: dict[str, str], results: dict | None, command: str) -> str:
    lines = [f"# Compose by Focus policy `{cid}`", "",
             f"Policy `{a.checkpoint_id}` and its fine-tune `{b.checkpoint_id}` mixed in weight space: every weight "
             f"is {1 - alpha:g} × the first plus {alpha:g} × the second (the normalizer and skill texts, the same "
             "in both, kept; served as the fine-tune is). Weights stored in float16.", "", "## How it was made", "",
             "```", command, "```", ""]
    for ck in (a, b):
        lines += [f"- `{ck.checkpoint_id}` ({ck.path}):", "", "  ```",
                  *[f"  {line}" for line in made[ck.checkpoint_id].splitlines()], "  ```", ""]
    return "\n".join(lines + evaluation_section(results))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cbfocus.training.interpolate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("start", help="the policy the fine-tune started from (a checkpoint folder)")
    ap.add_argument("fine_tuned", help="the fine-tune (a checkpoint folder)")
    ap.add_argument("--alpha", type=float, required=True, help="the fine-tune's share, 0 to 1")
    ap.add_argument("--out", required=True)
    ap.add_argument("--results", help="an evaluation of the mix (its table.json goes into the card)")
    args = ap.parse_args(argv)
    try:
        print(interpolate(args.start, args.fine_tuned, args.alpha, args.out, args.results))
    except (ValueError, CheckpointError, OSError) as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
