"""Two checkpoints of one policy mixed in weight space: a fine-tune pulled part of the way back
towards the policy it started from.

    python -m cbfocus.training.interpolate START FINE_TUNED --alpha 0.5 --out checkpoints/mixed \\
        [--results results/]

Every weight becomes ``(1 - alpha) * START + alpha * FINE_TUNED`` (``alpha`` 0 gives the start
policy back, 1 the fine-tune), the weight-space ensembling of robust fine-tuning (WiSE-FT,
Wortsman et al., 2022): a fine-tune on new layouts that lost some of what its start policy could
do may keep most of both at a point between them. The two must be the same network (config and
weight names), read the same normalizer and the same skill texts, which a fine-tune with
``--keep-normalizer`` guarantees; anything else is refused, since the mix would read scaled states
or texts one of its parents never saw.

Writes ``<out>/`` like a release (weights in float16, the normalizer in float32),
``<out>/dataset.json`` (both parents' demonstration seeds, so an evaluation keeps clear of
either) and ``<out>/MODEL_CARD.md`` (the parents, ``alpha``, and the evaluation of ``--results``
when it is of these weights).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from cbfocus.policy.checkpoint import CheckpointError, build_net, load_checkpoint, save_checkpoint
from cbfocus.training.release import DATASET_FILE, _results_of, evaluation_section


def _same(a, b, what: str) -> None:
    if a != b:
        raise ValueError(f"the two checkpoints differ in {what}: they are not one policy to mix")


def merge_manifests(manifests: list[dict]) -> dict:
    """One data-set manifest naming every demonstration seed of every manifest (the last one's
    other fields)."""
    out: dict = {}
    for m in manifests:
        out.update({k: v for k, v in m.items() if k not in ("seeds", "store_seeds")})
    for key in ("seeds", "store_seeds"):
        merged: dict[str, set[int]] = {}
        for m in manifests:
            for skill, seeds in (m.get(key) or {}).items():
                merged.setdefault(skill, set()).update(int(s) for s in seeds)
        if merged:
            out[key] = {skill: sorted(s) for skill, s in merged.items()}
    return out


def interpolate(start: str | Path, fine_tuned: str | Path, alpha: float, out: str | Path,
                results: str | Path | None = None, command: str | None = None) -> Path:
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], not {alpha}")
    a, b = load_checkpoint(start), load_checkpoint(fine_tuned)
    _same(a.config.model_dump(), b.config.model_dump(), "their policy config")
    _same(sorted(a.state_dict), sorted(b.state_dict), "their weight names")
    ta, tb = a.normalizer.tensors(), b.normalizer.tensors()
    _same(sorted(ta), sorted(tb), "their normalizer")
    for k in ta:
        if not np.array_equal(ta[k], tb[k]):
            raise ValueError(f"the two checkpoints differ in their normalizer ({k}): fine-tune with "
                             "--keep-normalizer for a policy to mix with its start")
    _same(a.meta.get("skill_texts"), b.meta.get("skill_texts"), "their skill texts")
    mixed = {}
    for k, wa in a.state_dict.items():
        wb = b.state_dict[k]
        if wa.shape != wb.shape:
            raise ValueError(f"the two checkpoints differ in the shape of {k}")
        mixed[k] = torch.lerp(wa, wb, alpha) if wa.is_floating_point() else wb
    a.state_dict = mixed
    net = build_net(a)
    meta = {**b.meta, "interpolated": {"start": a.checkpoint_id, "fine_tuned": b.checkpoint_id, "alpha": alpha,
                                       "start_path": str(start), "fine_tuned_path": str(fine_tuned)}}
    out = Path(out)
    save_checkpoint(out, net, b.config, b.normalizer, meta, weights_dtype=torch.float16)
    shipped = load_checkpoint(out)
    manifests = [json.loads(p.read_text()) for p in (Path(start) / DATASET_FILE, Path(fine_tuned) / DATASET_FILE)
                 if p.is_file()]
    if manifests:
        (out / DATASET_FILE).write_text(json.dumps(merge_manifests(manifests), indent=1) + "\n")
    else:
        print("warning: neither checkpoint holds a data set manifest: an evaluation of the mix needs --dataset "
              "or --no-seed-check", file=sys.stderr)
    res, _ = _results_of(shipped, out, results)
    (out / "MODEL_CARD.md").write_text(card(shipped, a, b, alpha, res, command))
    return out


def _made(path: Path | None) -> str:
    """The first command of a parent's card, if it has one."""
    text = (path / "MODEL_CARD.md").read_text() if path and (path / "MODEL_CARD.md").is_file() else ""
    parts = text.split("```")
    return parts[1].strip() if len(parts) > 2 else "(no model card)"


def card(shipped, a, b, alpha: float, results: dict | None, command: str | None) -> str:
    command = command or (f"python -m cbfocus.training.interpolate {a.path} {b.path} --alpha {alpha} "
                          f"--out {shipped.path}")
    lines = [f"# Compose by Focus policy `{shipped.checkpoint_id}`", "",
             f"Policy `{a.checkpoint_id}` and its fine-tune `{b.checkpoint_id}` mixed in weight space: every weight "
             f"is {1 - alpha:g} × the first plus {alpha:g} × the second (the normalizer and skill texts, the same "
             "in both, kept). Weights stored in float16.", "", "## How it was made", "",
             "```", command, "```", "",
             f"- `{a.checkpoint_id}` ({a.path}):", "", "  ```", f"  {_made(a.path)}", "  ```", "",
             f"- `{b.checkpoint_id}` ({b.path}):", "", "  ```", f"  {_made(b.path)}", "  ```", ""]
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
    except (ValueError, CheckpointError) as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
