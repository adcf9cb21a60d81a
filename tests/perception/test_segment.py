import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from cbfocus.perception.factory import make_segmenter
from cbfocus.perception.segment import (
    ColorSegmenter, OnnxSamSegmenter, OracleSegmenter, SegmentationError,
)


def _scene():
    rgb = np.full((40, 60, 3), 128, np.uint8)
    seg = np.zeros((40, 60), np.int32)
    rgb[5:15, 5:15] = (220, 20, 20)     # red cube
    seg[5:15, 5:15] = 3
    rgb[20:30, 30:50] = (20, 30, 220)   # blue bin
    seg[20:30, 30:50] = 4
    rgb[1:3, 55:58] = (220, 20, 20)     # a small red speck (distractor component)
    return rgb, seg


def test_oracle_with_aliases():
    rgb, seg = _scene()
    s = OracleSegmenter(aliases={"bin": ["container"]})
    m = s.segment(rgb, None, ["Red Cube", "bin"], {"segmentation": seg, "id_to_name": {3: "red_cube", 4: "container"}})
    assert m["Red Cube"].sum() == 100 and m["bin"].sum() == 200
    with pytest.raises(SegmentationError, match="unknown object name 'lamp'"):
        s.segment(rgb, None, ["lamp"], {"segmentation": seg, "id_to_name": {3: "red_cube"}})
    with pytest.raises(SegmentationError, match="needs extras"):
        s.segment(rgb, None, ["bin"], {})


def test_color_largest_component():
    rgb, _ = _scene()
    s = ColorSegmenter()
    m = s.segment(rgb, None, ["red cube", "blue bin", "green cube"])
    assert m["red cube"].sum() == 100 and m["red cube"][5:15, 5:15].all()
    assert m["blue bin"].sum() == 200
    assert not m["green cube"].any()  # known colour, not visible
    with pytest.raises(SegmentationError, match="names none of the colours"):
        s.segment(rgb, None, ["the bin"])
    assert s.box(rgb, "red cube") == [5.0, 5.0, 15.0, 15.0]


def _tiny_sam(tmp_path, size=32):
    """Encoder: channel mean of the image. Decoder: +1 inside the box corners, -1 outside,
    and only where the embedding (channel mean) exceeds 10, i.e. on non-black pixels."""
    enc = helper.make_graph(
        [helper.make_node("ReduceMean", ["image"], ["emb"], axes=[1], keepdims=1)], "enc",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, size, size])],
        [helper.make_tensor_value_info("emb", TensorProto.FLOAT, [1, 1, size, size])])
    enc_m = helper.make_model(enc, opset_imports=[helper.make_opsetid("", 13)])
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32) + 0.5
    nodes = [
        *[helper.make_node("Constant", [], [n], value=helper.make_tensor(n, TensorProto.FLOAT, [1, 1, size, size], v.ravel()))
          for n, v in (("xs", xs), ("ys", ys))],
        helper.make_node("Reshape", ["point_coords", "shape4"], ["pc"]),
        helper.make_node("Split", ["pc"], ["x0", "y0", "x1", "y1"], axis=1, num_outputs=4),
        helper.make_node("Greater", ["xs", "x0"], ["gx0"]), helper.make_node("Less", ["xs", "x1"], ["lx1"]),
        helper.make_node("Greater", ["ys", "y0"], ["gy0"]), helper.make_node("Less", ["ys", "y1"], ["ly1"]),
        helper.make_node("And", ["gx0", "lx1"], ["ax"]), helper.make_node("And", ["gy0", "ly1"], ["ay"]),
        helper.make_node("And", ["ax", "ay"], ["inside"]),
        helper.make_node("Greater", ["image_embeddings", "thr"], ["bright"]),
        helper.make_node("And", ["inside", "bright"], ["m"]),
        helper.make_node("Cast", ["m"], ["mf"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["mf", "two"], ["m2"]), helper.make_node("Sub", ["m2", "one"], ["masks"]),
    ]
    inits = [helper.make_tensor("shape4", TensorProto.INT64, [4], [1, 4, 1, 1]),
             helper.make_tensor("thr", TensorProto.FLOAT, [], [10.0]),
             helper.make_tensor("two", TensorProto.FLOAT, [], [2.0]), helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])]
    dec = helper.make_graph(nodes, "dec", [
        helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, 1, size, size]),
        helper.make_tensor_value_info("point_coords", TensorProto.FLOAT, [1, 2, 2]),
        helper.make_tensor_value_info("point_labels", TensorProto.FLOAT, [1, 2])],
        [helper.make_tensor_value_info("masks", TensorProto.FLOAT, [1, 1, size, size])], inits)
    dec_m = helper.make_model(dec, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(enc_m)
    onnx.checker.check_model(dec_m)
    pe, pd = tmp_path / "enc.onnx", tmp_path / "dec.onnx"
    onnx.save(enc_m, pe)
    onnx.save(dec_m, pd)
    return str(pe), str(pd)


def test_onnx_sam_with_box_prompts(tmp_path):
    enc, dec = _tiny_sam(tmp_path)
    rgb, _ = _scene()
    rgb = rgb.copy()
    rgb[:] = 0
    rgb[5:15, 5:15] = (220, 20, 20)
    s = make_segmenter("onnx", encoder_path=enc, decoder_path=dec, input_size=32,
                       pixel_mean=(0, 0, 0), pixel_std=(1, 1, 1))
    m = s.segment(rgb, None, ["red cube", "thing"], {"boxes": {"thing": [0, 0, 60, 40]}})
    # box from the colour fallback; the decoder keeps non-black pixels inside the box
    ys, xs = np.nonzero(m["red cube"])
    assert m["red cube"].shape == (40, 60)
    assert 4 <= ys.min() and ys.max() <= 15 and 4 <= xs.min() and xs.max() <= 15
    assert m["red cube"][7:13, 7:13].all()
    # an all-image box: the mask is the bright region
    assert abs(int(m["thing"].sum()) - 100) <= 30
    with pytest.raises(SegmentationError, match="no box prompt"):
        OnnxSamSegmenter(enc, dec, input_size=32, box_fallback_color=False).segment(rgb, None, ["x"], {})


def test_onnx_needs_paths_and_valid_models(tmp_path):
    with pytest.raises(SegmentationError, match="model paths"):
        OnnxSamSegmenter("", "")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(SegmentationError, match="cannot load"):
        OnnxSamSegmenter(str(bad), str(bad))
    with pytest.raises(SegmentationError, match="unknown segmenter"):
        make_segmenter("magic")
