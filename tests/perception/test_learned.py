"""The learned segmenter as a perception backend: a closed vocabulary, refused names, empty masks
for absent objects, and scene discovery for planning."""

import pytest

from cbfocus.perception.learned import LearnedSegmenter
from cbfocus.perception.factory import make_segmenter
from cbfocus.perception.segment import SegmentationError
from cbfocus.training.segframes import FrameStore


def test_unknown_names_are_refused_and_absent_objects_are_empty(segmenter_checkpoint, segmenter_frames):
    seg = make_segmenter("learned", checkpoint=str(segmenter_checkpoint))
    rgb, depth, _ = FrameStore(segmenter_frames).read([0])
    with pytest.raises(SegmentationError, match="knows only"):
        seg.segment(rgb[0], depth[0], ["bin", "purple elephant"])
    masks = seg.segment(rgb[0], depth[0], ["Bin", "yellow_tool"])       # names normalized as the oracle's
    assert set(masks) == {"Bin", "yellow_tool"} and masks["Bin"].shape == (128, 128)
    assert masks["Bin"].any()
    found = seg.discover(rgb[0], depth[0])
    assert "bin" in found and set(found) <= set(seg.vocabulary)


def test_a_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(SegmentationError, match="no learned segmenter checkpoint"):
        LearnedSegmenter(tmp_path)
    (tmp_path / "config.json").write_text('{"type": "policy"}')
    with pytest.raises(SegmentationError, match="not a text_segmenter"):
        LearnedSegmenter(tmp_path)


def test_only_the_scenes_objects_compete_for_a_pixel(segmenter_checkpoint, segmenter_frames, monkeypatch):
    """Prompted with the scene (the objects the episode's plan names), a pixel goes to the most
    probable of those; an object the scene does not hold cannot take it, as it can when the
    whole vocabulary competes. An unknown scene name is refused like an asked one."""
    import numpy as np

    seg = LearnedSegmenter(segmenter_checkpoint)
    rgb, depth, _ = FrameStore(segmenter_frames).read([0])
    V = seg.vocabulary
    a, b, c = V[0], V[1], V[2]
    probs = {a: 0.7, b: 0.9, c: 0.6}     # the left half: b most probable, then a

    def designed(rgb_, depth_, names):   # the logits of those probabilities (-20 elsewhere)
        out = np.full((len(names), 128, 128), -20.0, np.float32)
        for k, n in enumerate(names):
            if n in probs:
                out[k, :, :64] = np.log(probs[n] / (1.0 - probs[n]))
        return out

    monkeypatch.setattr(seg, "logits", designed)
    whole = seg.segment(rgb[0], depth[0], [a])
    assert not whole[a].any()                                     # b, not in the focus, wins the pixels
    prompted = seg.segment(rgb[0], depth[0], [a], scene=[a, c])
    assert prompted[a][:, :64].all() and not prompted[a][:, 64:].any()
    assert not seg.segment(rgb[0], depth[0], [c], scene=[a])[c].any()   # a is in the scene, and more probable
    with pytest.raises(SegmentationError, match="knows only"):
        seg.segment(rgb[0], depth[0], [a], scene=["purple elephant"])


def test_discovery_keeps_objects_by_their_pixels_and_confidence(segmenter_checkpoint, segmenter_frames, monkeypatch,
                                                                 tmp_path):
    """Describing a scene for the planner: each name's pixels in the whole vocabulary's
    competition and their mean probability, kept by the discovery rule; the checkpoint's own
    rule is the default, a rule passed in wins."""
    import json
    import shutil

    import numpy as np

    from cbfocus.config import DiscoveryRule

    rgb, depth, _ = FrameStore(segmenter_frames).read([0])
    ckpt = tmp_path / "seg"
    shutil.copytree(segmenter_checkpoint, ckpt)
    meta = json.loads((ckpt / "config.json").read_text())
    meta["discovery"] = {"min_pixels": 100, "min_probability": 0.8}
    (ckpt / "config.json").write_text(json.dumps(meta))
    seg = LearnedSegmenter(ckpt)
    assert seg.discovery == DiscoveryRule(min_pixels=100, min_probability=0.8)
    V = seg.vocabulary
    big, faint, small = V[0], V[1], V[2]

    def designed(rgb_, depth_, names):
        out = np.full((len(names), 128, 128), -20.0, np.float32)
        for k, n in enumerate(names):
            if n == big:
                out[k, :40, :] = 3.0          # 5,120 pixels at p 0.95
            elif n == faint:
                out[k, 60:100, :] = 0.5       # 5,120 pixels at p 0.62
            elif n == small:
                out[k, 120:, :5] = 3.0        # 40 pixels at p 0.95
        return out

    monkeypatch.setattr(seg, "logits", designed)
    ev = seg.presence(rgb[0], depth[0])
    assert ev[big][0] == 5120 and ev[faint][0] == 5120 and ev[small][0] == 40
    assert abs(ev[big][1] - 1 / (1 + np.exp(-3.0))) < 1e-5 and abs(ev[faint][1] - 1 / (1 + np.exp(-0.5))) < 1e-5
    assert all(ev[n] == (0, 0.0) for n in V[3:])
    assert seg.discover(rgb[0], depth[0]) == [big]                               # the checkpoint's rule
    assert seg.discover(rgb[0], depth[0], rule=DiscoveryRule(min_pixels=4)) == [big, faint, small]
    assert seg.discover(rgb[0], depth[0], rule=DiscoveryRule(min_pixels=4, min_probability=0.9)) == [big, small]
    assert LearnedSegmenter(segmenter_checkpoint).discovery == DiscoveryRule(min_pixels=4)   # none stored: any 4 pixels
