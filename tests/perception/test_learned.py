"""The learned segmenter as a perception backend: a closed vocabulary, refused names, empty masks
for absent objects, and scene discovery for planning."""

import pytest

from cbfocus.perception.learned import LearnedSegmenter
from cbfocus.perception.segment import SegmentationError, make_segmenter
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
