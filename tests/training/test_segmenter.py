"""Training the text-prompted segmenter on rendered frames: it learns (the loss falls, the masks
of the frames it saw come back), it resumes to the weights of an uninterrupted run, and its
release serves the same masks from torch and ONNX."""

import json

import numpy as np
import pytest
import torch

from cbfocus.config import SegmenterConfig, SegmenterTrainConfig
from cbfocus.perception.learned import LearnedSegmenter
from cbfocus.training.segframes import FrameStore
from cbfocus.training.segmenter import SegmenterTrainer, mask_iou, split_frames


def test_release_serves_the_same_masks_from_torch_and_onnx(segmenter_checkpoint, segmenter_frames):
    meta = json.loads((segmenter_checkpoint / "config.json").read_text())
    assert meta["type"] == "text_segmenter" and meta["step"] == 120
    assert {"segmenter.onnx", "model.safetensors", "MODEL_CARD.md"} <= {p.name for p in segmenter_checkpoint.iterdir()}
    # the card states the frames' look from the store's own records, not a fixed sentence
    looks = [m["default_look"] for m in FrameStore(segmenter_frames).frames]
    assert meta["default_look"] == pytest.approx(sum(looks) / len(looks))
    card = (segmenter_checkpoint / "MODEL_CARD.md").read_text()
    assert f"kept in {meta['default_look']:.0%} of them" in card
    copied = [bool(m["lookalikes"]) for m in FrameStore(segmenter_frames).frames]   # and the copied objects
    assert meta["lookalikes"] == pytest.approx(sum(copied) / len(copied))
    assert f"in {meta['lookalikes']:.0%} of the frames one or more of them a copy" in card
    rgb, depth, labels = FrameStore(segmenter_frames).load()
    onnx, torch_ = LearnedSegmenter(segmenter_checkpoint), LearnedSegmenter(segmenter_checkpoint, backend="torch")
    names = ["bin", "blue cube", "apple"]
    for i in range(len(rgb)):
        a, b = onnx.probabilities(rgb[i], depth[i], names), torch_.probabilities(rgb[i], depth[i], names)
        assert np.abs(a - b).max() < 1e-4
        ma, mb = onnx.segment(rgb[i], depth[i], names), torch_.segment(rgb[i], depth[i], names)
        assert all((ma[n] == mb[n]).mean() > 0.999 for n in names)
    # trained on these frames: the bin, in every frame, comes back
    bin_id = meta["vocabulary"].index("bin") + 1
    ious = [((onnx.segment(rgb[i], depth[i], ["bin"])["bin"]) & (labels[i] == bin_id)).sum()
            / ((onnx.segment(rgb[i], depth[i], ["bin"])["bin"]) | (labels[i] == bin_id)).sum() for i in range(len(rgb))]
    assert np.median(ious) > 0.5, ious


def test_training_learns_and_resumes_exactly(segmenter_frames, tmp_path):
    store = FrameStore(segmenter_frames)
    cfg = SegmenterConfig(channels=(8, 16, 16))
    tcfg = SegmenterTrainConfig(steps=24, batch_size=2, prompts=2, lr=5e-3, warmup_steps=4, val_fraction=0.0,
                                log_every=12, checkpoint_every=12)
    whole = SegmenterTrainer(store, tmp_path / "whole", cfg, tcfg, progress=False)
    first = float(whole.loss(whole.net(*[whole.batch(0)[0]], whole.texts[whole.batch(0)[1]]), whole.batch(0)[2]))
    whole.train()
    last = float(whole.loss(whole.net(whole.batch(0)[0], whole.texts[whole.batch(0)[1]]), whole.batch(0)[2]))
    assert last < first
    part = SegmenterTrainer(store, tmp_path / "part", cfg, tcfg, progress=False)
    part.train(stop_at=12)
    assert part.step == 12
    resumed = SegmenterTrainer(store, tmp_path / "part", cfg, tcfg, progress=False)
    resumed.train()
    assert resumed.step == 24
    for (k, a), b in zip(whole.net.state_dict().items(), resumed.net.state_dict().values()):
        assert torch.equal(a, b), k
    rows = (tmp_path / "whole" / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and len(rows) == 3
    other = SegmenterTrainer(store, tmp_path / "part", SegmenterConfig(channels=(8, 16)), tcfg, progress=False)
    with pytest.raises(ValueError, match="architecture"):
        other.train()


def test_batches_ask_shown_objects_first_then_absent_names(segmenter_frames, tmp_path):
    tr = SegmenterTrainer(FrameStore(segmenter_frames), tmp_path, SegmenterConfig(channels=(8, 16)),
                          SegmenterTrainConfig(batch_size=3, prompts=4), progress=False)
    images, prompts, targets = tr.batch(5)
    assert images.shape == (3, 4, 128, 128) and prompts.shape == (3, 4) and targets.shape == (3, 4, 128, 128)
    shown = targets.flatten(2).any(-1)
    for row in shown:   # every shown object before any absent name
        assert row.tolist() == sorted(row.tolist(), reverse=True)
    assert shown[:, 0].all() and not shown[:, -1].any()       # put_into_bin shows at most the cube and the bin
    assert torch.equal(tr.batch(5)[1], prompts)                 # a batch is a function of the step


def test_by_default_every_name_is_asked(segmenter_frames, tmp_path):
    tr = SegmenterTrainer(FrameStore(segmenter_frames), tmp_path, SegmenterConfig(channels=(8, 16)),
                          SegmenterTrainConfig(batch_size=2), progress=False)
    _, prompts, targets = tr.batch(0)
    V = len(tr.vocabulary)
    assert prompts.shape == (2, V) and all(sorted(p.tolist()) == list(range(V)) for p in prompts)
    shown = targets.flatten(2).any(-1)
    names = [{tr.vocabulary[int(i)] for i in p[s]} for p, s in zip(prompts, shown)]
    assert all(n and n <= {"bin", "blue cube"} for n in names)   # the frame's objects have masks, no other name


def test_held_out_split_is_by_demonstration(segmenter_frames):
    store = FrameStore(segmenter_frames)
    train, val = split_frames(store, 0.5, 0)
    meta = store.frames
    assert len(val) == 3 and len(train) == 3
    assert not {meta[i]["source"] + str(meta[i]["episode_id"]) for i in train} \
        & {meta[i]["source"] + str(meta[i]["episode_id"]) for i in val}


def test_iou_counts_false_masks():
    class AllOn(torch.nn.Module):
        def forward(self, images, texts):
            return torch.full((*texts.shape[:2], *images.shape[-2:]), 10.0)
    labels = np.zeros((1, 8, 8), np.uint8)
    labels[0, :4] = 1
    net = AllOn()
    net.training = False
    r = mask_iou(net, torch.zeros(2, 3), np.zeros((1, 4, 8, 8), np.float32), labels, np.array([0]), ["a", "b"], 0.5)
    assert r["median_iou_per_object"] == {"a": 0.5} and r["false_mask_rate"] == 1.0


def test_copy_paste_puts_other_frames_objects_in_front(segmenter_frames, tmp_path):
    tr = SegmenterTrainer(FrameStore(segmenter_frames), tmp_path, SegmenterConfig(channels=(8, 16)),
                          SegmenterTrainConfig(batch_size=2), progress=False)
    images = np.zeros((2, 4, 8, 8), np.float32)
    images[:, 3] = 0.5
    labels = np.zeros((2, 8, 8), np.uint8)
    labels[1, :2, :2] = 3                  # the donor's object, nearer than the frame there
    images[1, :, :2, :2] = 0.2
    labels[1, 6:, 6:] = 4                  # and one behind what the frame shows there
    images[1, :, 6:, 6:] = 0.9
    tr.images, tr.labels = images, labels
    img, lab = images[0].copy(), labels[0].copy()
    tr.paste(img, lab, np.array([1]))
    assert (lab[:2, :2] == 3).all() and np.allclose(img[:, :2, :2], 0.2)
    assert (lab[6:, 6:] == 0).all() and np.allclose(img[3, 6:, 6:], 0.5)   # occluded: not pasted
    assert (lab[2:6] == 0).all()


def test_a_release_measures_the_store_its_run_trained_on_and_bad_paths_are_clear_errors(segmenter_frames, tmp_path,
                                                                                       capsys):
    from cbfocus.training.segmenter import main

    tcfg = SegmenterTrainConfig(steps=2, batch_size=2, prompts=2, val_fraction=0.5, log_every=2, checkpoint_every=2)
    SegmenterTrainer(FrameStore(segmenter_frames), tmp_path / "run", SegmenterConfig(channels=(8, 16)), tcfg,
                     progress=False).train()
    assert main(["--release", str(tmp_path / "run"), "--out", str(tmp_path / "ckpt")]) == 0   # no --frames
    held = json.loads((tmp_path / "ckpt" / "config.json").read_text())["held_out"]
    assert held is not None and held["frames"] > 0
    for argv, message in ((["--release", str(tmp_path / "none"), "--out", str(tmp_path / "c2")], "no training state"),
                          (["--frames", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "r2")], "no frame store")):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2 and message in capsys.readouterr().err
