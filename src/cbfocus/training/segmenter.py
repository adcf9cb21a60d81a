"""Train the text-prompted segmenter on a frame store, and release it for serving.

    python -m cbfocus.training.segmenter --frames data/segframes.zarr --out runs/segmenter --steps 3000
    python -m cbfocus.training.segmenter --release runs/segmenter --out checkpoints/segmenter

Each step draws ``batch_size`` frames and asks each for ``prompts`` names (by default every name
of the vocabulary): the objects it shows first (their masks the targets), then names it does not
show (empty targets: "not in this frame" is an answer the segmenter must give, so that node memory
takes over, and "the red tool" must not answer with the red cube). Loss: binary cross-entropy
over the pixels plus the soft Dice loss of each shown object (objects are small: a cube is about
70 pixels of 16,384). Augmentation: copy-paste of other frames' objects (the company a
composition scene gives them), brightness and contrast, and horizontal flips (no hue shifts:
colour words are part of the names). The frames of one demonstration in ten are held out
(by demonstration, not by frame) and scored every ``log_every`` steps: pixel IoU per object.

A run's folder holds ``train_state.safetensors`` (weights, optimizer, step: resumable, no pickle),
``log.csv`` and, on release, the serving checkpoint: ``config.json`` (the architecture, the
vocabulary, the text encoder, the held-out IoU), ``model.safetensors`` (weights and the
vocabulary's text embeddings), ``segmenter.onnx`` and ``MODEL_CARD.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from cbfocus.config import SegmenterConfig, SegmenterTrainConfig, TextConfig
from cbfocus.models.segmenter import TextSegmenterNet, export_onnx
from cbfocus.training.segframes import FrameStore

STATE_FILE = "train_state.safetensors"


def state_doc(path: str | os.PathLike) -> dict:
    """A saved training state's step and settings (the JSON its tensor file carries)."""
    with safe_open(str(path), "pt") as f:
        return json.loads((f.metadata() or {})["train_state"])


CHECKPOINT_TYPE = "text_segmenter"


def vocabulary_embeddings(vocabulary: list[str], cfg: SegmenterConfig) -> np.ndarray:
    """(V, D) float32: each name's embedding by the text encoder the policy uses."""
    from cbfocus.models.text import make_text_encoder

    enc = make_text_encoder(TextConfig(encoder=cfg.text_encoder, embed_dim=cfg.text_dim), cache=False)
    return np.asarray(enc.encode(list(vocabulary)), np.float32)


def split_frames(store: FrameStore, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out frame rows, split by demonstration (every ``1/val_fraction``-th
    source in a seeded order is held out)."""
    meta = store.frames
    sources = sorted({(m["source"], m["episode_id"]) for m in meta})
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(sources))
    n_val = int(round(val_fraction * len(sources))) if len(sources) > 1 else 0
    held = {sources[i] for i in order[:n_val]}
    is_val = np.array([(m["source"], m["episode_id"]) in held for m in meta], bool)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def frame_images(store: FrameStore, cfg: SegmenterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of ``store`` as the network's input (N, 4, S, S), and the label maps (N, S, S)."""
    from cbfocus.models.segmenter import image_tensor

    rgb, depth, labels = store.load()
    images = np.stack([image_tensor(r, d, cfg) for r, d in zip(rgb, depth)]) if len(rgb) else \
        np.zeros((0, 4, cfg.image_size, cfg.image_size), np.float32)
    return images, labels


@torch.no_grad()
def mask_iou(net: TextSegmenterNet, texts: torch.Tensor, images: np.ndarray, labels: np.ndarray, rows: np.ndarray,
             vocabulary: list[str], threshold: float, min_pixels: int = 10) -> dict:
    """Pixel IoU of every object shown (``min_pixels`` or more) in the frames ``rows``, asked by its
    name, the median over all and per name; and how often a name not in a frame gets a mask of
    ``min_pixels`` or more (``false_mask_rate``)."""
    was = net.training
    net.eval()
    ious: dict[str, list[float]] = {}
    false_masks = absent = 0
    V = len(vocabulary)
    try:
        for i in range(0, len(rows), 16):
            r = np.asarray(rows[i:i + 16])
            pred = (torch.sigmoid(net(torch.from_numpy(images[r]), texts[None].expand(len(r), -1, -1))) > threshold).numpy()
            for j, row in enumerate(r):
                for v in range(V):
                    t = labels[row] == v + 1
                    if t.sum() >= min_pixels:
                        ious.setdefault(vocabulary[v], []).append(float((pred[j, v] & t).sum() / (pred[j, v] | t).sum()))
                    elif not t.any():
                        absent += 1
                        false_masks += int(pred[j, v].sum() >= min_pixels)
    finally:
        net.train(was)
    return {"median_iou": float(np.median([x for v in ious.values() for x in v])) if ious else None,
            "median_iou_per_object": {k: float(np.median(v)) for k, v in sorted(ious.items())},
            "objects_scored": int(sum(map(len, ious.values()))),
            "false_mask_rate": false_masks / absent if absent else 0.0, "frames": int(len(rows))}


class SegmenterTrainer:
    def __init__(self, store: FrameStore, out: str | os.PathLike, cfg: SegmenterConfig | None = None,
                 tcfg: SegmenterTrainConfig | None = None, progress: bool = True) -> None:
        self.store, self.out = store, Path(out)
        self.cfg, self.tcfg = cfg or SegmenterConfig(), tcfg or SegmenterTrainConfig()
        if store.image_size != self.cfg.image_size:
            raise ValueError(f"the frames are {store.image_size} pixels, the segmenter's image_size {self.cfg.image_size}")
        self.progress = progress
        self.out.mkdir(parents=True, exist_ok=True)
        self.vocabulary = store.vocabulary
        torch.manual_seed(self.tcfg.seed)
        self.net = TextSegmenterNet(self.cfg)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=self.tcfg.lr, weight_decay=self.tcfg.weight_decay)
        self.step = 0
        self.images, self.labels = frame_images(store, self.cfg)
        self.train_rows, self.val_rows = split_frames(store, self.tcfg.val_fraction, self.tcfg.seed)
        if not len(self.train_rows):
            raise ValueError(f"{str(store.path)!r} holds no training frames")
        self.texts = torch.from_numpy(vocabulary_embeddings(self.vocabulary, self.cfg))

    # ---- batches -------------------------------------------------------------------------
    def prompts(self, labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``prompts`` vocabulary indices for one frame: shown objects first, then absent names."""
        V = len(self.vocabulary)
        P = self.tcfg.prompts or V
        shown = [int(v) - 1 for v in np.unique(labels) if v]
        rng.shuffle(shown)
        absent = [v for v in rng.permutation(V).tolist() if v not in shown]
        return np.array((shown + absent)[:P], np.int64)

    def batch(self, step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step ``step``'s batch, a pure function of the seed and the step (a resumed run sees the
        batches an uninterrupted one would): images (B, 4, S, S), prompts (B, P), targets (B, P, S, S)."""
        rng = np.random.default_rng([self.tcfg.seed, step])
        rows = rng.choice(self.train_rows, size=self.tcfg.batch_size, replace=len(self.train_rows) < self.tcfg.batch_size)
        images = self.images[rows].copy()
        labels = self.labels[rows].copy()
        for i in range(len(rows)):
            if rng.random() < self.tcfg.copy_paste:
                self.paste(images[i], labels[i], rng.choice(self.train_rows, size=rng.integers(1, 4)))
        gain = rng.uniform(0.75, 1.25, (len(rows), 1, 1, 1)).astype(np.float32)
        shift = rng.uniform(-0.08, 0.08, (len(rows), 1, 1, 1)).astype(np.float32)
        images[:, :3] = np.clip(images[:, :3] * gain + shift, 0.0, 1.0)
        flip = rng.random(len(rows)) < 0.5
        images[flip] = images[flip][..., ::-1]
        labels[flip] = labels[flip][..., ::-1]
        prompts = np.stack([self.prompts(labels[i], rng) for i in range(len(rows))])
        targets = labels[:, None] == (prompts[..., None, None] + 1)
        return torch.from_numpy(np.ascontiguousarray(images)), torch.from_numpy(prompts), torch.from_numpy(targets)

    def paste(self, image: np.ndarray, labels: np.ndarray, donors: np.ndarray) -> None:
        """Copy-paste augmentation (Ghiasi et al., 2021), in place: the labelled objects of each donor
        frame are pasted where they lie in it, in front of what the frame has there (the camera is
        the same up to its jitter), with their labels. An atomic scene shows one skill's objects;
        pasted ones give the frames the company a composition scene has (the red tool beside the
        yellow one, two obstacles, three ellipses), so that a name must pick its own object."""
        for d in donors:
            lab = self.labels[d]
            depth = self.images[d, 3]
            here = (lab > 0) & ((depth < image[3]) | (image[3] == 0))
            image[:, here] = self.images[d][:, here]
            labels[here] = lab[here]

    @staticmethod
    def loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Pixel BCE plus the mean soft Dice loss of the shown objects; a shown object's Dice counts
        every false pixel of its mask, so with company in the frame (copy-paste) the red tool's
        mask pays for lighting the yellow one. (A Dice term on the absent names as well taught
        empty masks: two runs of it stayed at zero IoU for their first 100-150 steps.)"""
        t = targets.float()
        bce = F.binary_cross_entropy_with_logits(logits, t)
        p = torch.sigmoid(logits).flatten(2)
        tf = t.flatten(2)
        shown = tf.sum(-1) > 0
        dice = 1 - (2 * (p * tf).sum(-1) + 1) / (p.sum(-1) + tf.sum(-1) + 1)
        return bce + (dice[shown].mean() if shown.any() else 0.0 * dice.sum())

    def lr(self, step: int) -> float:
        t = self.tcfg
        if step < t.warmup_steps:
            return t.lr * (step + 1) / t.warmup_steps
        frac = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)
        return t.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))

    # ---- state ---------------------------------------------------------------------------
    def save_state(self) -> None:
        tensors = {f"net.{k}": v.detach().contiguous() for k, v in self.net.state_dict().items()}
        opt = self.opt.state_dict()
        for pid, st in opt["state"].items():
            for name, v in st.items():
                tensors[f"opt.{pid}.{name}"] = torch.as_tensor(v).detach().contiguous()
        doc = {"step": self.step, "param_groups": opt["param_groups"], "config": self.cfg.model_dump(mode="json"),
               "train": self.tcfg.model_dump(mode="json"), "vocabulary": self.vocabulary,
               "frames": str(self.store.path)}   # the frame store: a release measures its held-out frames again
        tmp = self.out / (STATE_FILE + ".tmp")
        save_file(tensors, str(tmp), metadata={"train_state": json.dumps(doc)})
        os.replace(tmp, self.out / STATE_FILE)

    def load_state(self) -> bool:
        path = self.out / STATE_FILE
        if not path.is_file():
            return False
        doc = state_doc(path)
        if doc["config"] != self.cfg.model_dump(mode="json") or doc["vocabulary"] != self.vocabulary:
            raise ValueError(f"the training state in {str(self.out)!r} has another architecture or vocabulary: "
                             "resume it the same way, or start anew (--fresh)")
        mine = {k: v for k, v in self.tcfg.model_dump(mode="json").items() if k != "steps"}
        if {k: v for k, v in doc["train"].items() if k != "steps"} != mine:
            raise ValueError(f"the training state in {str(self.out)!r} was trained with other settings: "
                             "resume it the same way, or start anew (--fresh)")
        t = load_file(str(path))
        self.net.load_state_dict({k[4:]: v for k, v in t.items() if k.startswith("net.")})
        state: dict[int, dict[str, torch.Tensor]] = {}
        for k, v in t.items():
            if k.startswith("opt."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v
        self.opt.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
        self.step = int(doc["step"])
        return True

    def evaluate(self, rows: np.ndarray | None = None) -> dict:
        return mask_iou(self.net, self.texts, self.images, self.labels, self.val_rows if rows is None else rows,
                        self.vocabulary, self.cfg.threshold)

    # ---- the loop ------------------------------------------------------------------------
    def train(self, stop_at: int | None = None) -> dict:
        from tqdm.auto import tqdm

        self.load_state()
        end = min(self.tcfg.steps, stop_at or self.tcfg.steps)
        log = self.out / "log.csv"
        new_log = not log.is_file()
        t0 = time.perf_counter()
        self.net.train()
        with open(log, "a", newline="") as fh:
            w = csv.writer(fh)
            if new_log:
                w.writerow(["step", "loss", "lr", "val_median_iou", "val_false_mask_rate", "seconds"])
            bar = tqdm(total=end, initial=self.step, desc="segmenter", disable=not self.progress, dynamic_ncols=True)
            while self.step < end:
                images, prompts, targets = self.batch(self.step)
                for g in self.opt.param_groups:
                    g["lr"] = self.lr(self.step)
                loss = self.loss(self.net(images, self.texts[prompts]), targets)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                self.step += 1
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss):.4f}")
                last = self.step == end
                if self.step % self.tcfg.log_every == 0 or last:
                    ev = self.evaluate() if len(self.val_rows) else {"median_iou": None, "false_mask_rate": None}
                    iou, false = ev["median_iou"], ev["false_mask_rate"]
                    w.writerow([self.step, f"{float(loss):.5f}", f"{self.lr(self.step - 1):.6f}",
                                "" if iou is None else f"{iou:.4f}", "" if false is None else f"{false:.4f}",
                                f"{time.perf_counter() - t0:.1f}"])
                    fh.flush()
                if self.step % self.tcfg.checkpoint_every == 0 or last:
                    self.save_state()
            bar.close()
        return {"step": self.step, "seconds": round(time.perf_counter() - t0, 1)}


# ---- the serving checkpoint ------------------------------------------------------------------
DEFAULT_FRAMES = "data/segframes.zarr"


def trained_on(run: str | os.PathLike) -> str | None:
    """The frame store a run's saved state names (None: a run saved before states named it)."""
    path = Path(run) / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no training state at {str(path)!r}")
    return state_doc(path).get("frames")


def release(run: str | os.PathLike, out: str | os.PathLike, store: FrameStore | None = None) -> dict:
    """A run's weights as the serving checkpoint in ``out``: config.json, model.safetensors (float32
    weights, ``vocabulary`` embeddings), segmenter.onnx and MODEL_CARD.md. With ``store``, the
    held-out IoU is measured again and recorded."""
    run, out = Path(run), Path(out)
    doc = state_doc(run / STATE_FILE)
    cfg = SegmenterConfig.model_validate(doc["config"])
    net = TextSegmenterNet(cfg)
    net.load_state_dict({k[4:]: v for k, v in load_file(str(run / STATE_FILE)).items() if k.startswith("net.")})
    net.eval()
    vocab = list(doc["vocabulary"])
    emb = vocabulary_embeddings(vocab, cfg)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"net.{k}": v.detach().float().contiguous() for k, v in net.state_dict().items()}
    tensors["vocabulary"] = torch.from_numpy(emb)
    save_file(tensors, str(out / "model.safetensors"))
    export_onnx(net, out / "segmenter.onnx")
    held = None
    if store is not None:
        tcfg = SegmenterTrainConfig.model_validate(doc["train"])
        images, labels = frame_images(store, cfg)
        held = mask_iou(net, torch.from_numpy(emb), images, labels, split_frames(store, tcfg.val_fraction, tcfg.seed)[1],
                        vocab, cfg.threshold)
    meta = {"type": CHECKPOINT_TYPE, "config": cfg.model_dump(mode="json"), "vocabulary": vocab,
            "train": doc["train"], "step": int(doc["step"]), "held_out": held,
            "parameters": int(sum(p.numel() for p in net.parameters())),
            "default_look": frame_share(store, "default_look") if store is not None else None,
            "lookalikes": frame_share(store, "lookalikes") if store is not None else None}
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    (out / "MODEL_CARD.md").write_text(model_card(meta, out))
    return meta


def frame_share(store: FrameStore, key: str) -> float | None:
    """The share of ``store``'s frames whose record ``key`` is set: ``default_look``, the reset kept
    the training scenes' own table, floor and light (``SceneVariation.default_look``);
    ``lookalikes``, a distractor copied a benchmark object (``SceneVariation.lookalikes``). None
    for a store made before its frames recorded it."""
    values = [m.get(key) for m in store.frames]
    if not values or any(v is None for v in values):
        return None
    return float(np.mean([bool(v) for v in values]))


def _look(share: float | None) -> str:
    if share is None:
        return "every scene variation on"
    return (f"every scene variation on, the training scenes' own table, floor and light kept in {share:.0%} of "
            "them")


def _distractors(share: float | None) -> str:
    if share is None:
        return "0-6 distractors"
    return (f"0-6 distractors, in {share:.0%} of the frames one or more of them a copy of a benchmark object the "
            "scene lacks, under its name")


def model_card(meta: dict, out: Path) -> str:
    cfg, held = meta["config"], meta.get("held_out")
    size = sum(p.stat().st_size for p in out.iterdir() if p.is_file()) / 1e6
    lines = [
        "# Text-prompted segmenter", "",
        "An RGB-D camera image and one object's name give that object's mask: the interface of Grounded-SAM, in a",
        f"network of {meta['parameters']:,} weights that runs on a CPU (`cbfocus.models.segmenter`).", "",
        f"- Input: {cfg['image_size']}x{cfg['image_size']} RGB + depth (metres / {cfg['max_depth']}); the name's "
        f"{cfg['text_dim']}-d embedding by the `{cfg['text_encoder']}` text encoder (the policy's).",
        f"- Vocabulary (closed; any other name is refused): {', '.join(meta['vocabulary'])}.",
        f"- Trained {meta['step']:,} steps of {meta['train']['batch_size']} frames x "
        f"{meta['train']['prompts'] or 'all'} names "
        f"on frames of the atomic skills' training scenes with {_look(meta.get('default_look'))} "
        f"({_distractors(meta.get('lookalikes'))}; table and floor colour, lighting, camera jitter), labelled by the "
        "simulator's ids "
        "(`python -m cbfocus.sim segframes`). "
        "Never a composition scene, never an evaluation seed.",
        f"- Files: `segmenter.onnx` (served by `CBF_SEGMENTER=learned`), `model.safetensors` (the same weights and the "
        f"vocabulary's embeddings), `config.json`; {size:.1f} MB in all.",
    ]
    if held:
        per = ", ".join(f"{k} {v:.2f}" for k, v in held["median_iou_per_object"].items())
        iou = "none scored" if held["median_iou"] is None else f"{held['median_iou']:.3f}"
        lines += [f"- Held-out training-scene frames ({held['frames']}, by demonstration): median IoU "
                  f"{iou} ({per}); a mask of 10 pixels or more for a name not in the frame "
                  f"{held['false_mask_rate']:.3f} of the time."]
    lines += ["- Composition frames, closed loop and clutter: the README's perception section "
              "(`bench/segmentation.py`).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cbfocus.training.segmenter", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", default=None, help="the frame store (python -m cbfocus.sim segframes; default "
                                                   f"{DEFAULT_FRAMES}, or with --release the store the run trained on)")
    ap.add_argument("--out", required=True, help="the run folder (training), or the checkpoint folder (--release)")
    ap.add_argument("--release", metavar="RUN", help="release this run's weights into --out instead of training")
    ap.add_argument("--steps", type=int, default=SegmenterTrainConfig().steps)
    ap.add_argument("--stop-at", type=int, help="stop (and save) at this step of the --steps schedule")
    ap.add_argument("--batch-size", type=int, default=SegmenterTrainConfig().batch_size)
    ap.add_argument("--prompts", type=int, default=None, help="names asked a frame (default: the whole vocabulary)")
    ap.add_argument("--channels", default=None, help="encoder widths, e.g. 16,32,48,64")
    ap.add_argument("--fresh", action="store_true", help="discard a training state in --out")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        frames = args.frames or (trained_on(args.release) if args.release else None) or DEFAULT_FRAMES
        store = FrameStore(frames)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        ap.error(f"{exc} (--frames names the frame store)")
    if args.release:
        print(json.dumps(release(args.release, args.out, store)))
        return 0
    cfg = SegmenterConfig(**({"channels": tuple(int(c) for c in args.channels.split(","))} if args.channels else {}))
    tcfg = SegmenterTrainConfig(steps=args.steps, batch_size=args.batch_size, prompts=args.prompts)
    if args.fresh:
        (Path(args.out) / STATE_FILE).unlink(missing_ok=True)
    tr = SegmenterTrainer(store, args.out, cfg, tcfg)
    print(json.dumps(tr.train(args.stop_at)))
    print(json.dumps(tr.evaluate()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
