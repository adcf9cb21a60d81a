import json

import numpy as np
import pytest

from cbfocus import wire


@pytest.mark.parametrize("dtype", ["float32", "float64", "uint8", "int64", "bool", "float16", "uint16"])
def test_roundtrip_msgpack_and_json(dtype, rng):
    a = (rng.normal(size=(3, 4, 2)) * 10).astype(dtype)
    obj = {"a": a, "nested": [a[0], {"x": 1}], "s": "text"}
    back = wire.unpackb(wire.packb(obj))
    np.testing.assert_array_equal(back["a"], a)
    assert back["a"].dtype == a.dtype and back["nested"][1] == {"x": 1}
    jback = wire.loads_json(wire.dumps_json(obj))
    np.testing.assert_array_equal(jback["nested"][0], a[0])
    assert jback["s"] == "text"


def test_big_endian_is_sent_little_endian():
    a = np.arange(5, dtype=">f4")
    back = wire.unpackb(wire.packb(a))
    assert back.dtype == np.dtype("<f4")
    np.testing.assert_array_equal(back, a)


def test_json_form_is_documented_structure():
    doc = json.loads(wire.dumps_json(np.array([[1, 2]], np.int32)))
    assert doc == {"__ndarray__": True, "dtype": "<i4", "shape": [1, 2], "data": "AQAAAAIAAAA="}


def test_object_dtype_refused():
    with pytest.raises(wire.WireError, match="numeric"):
        wire.packb(np.array(["a", "b"], dtype=object))


@pytest.mark.parametrize("payload", [
    {"__ndarray__": True, "dtype": "|O", "shape": [1], "data": "AA=="},
    {"__ndarray__": True, "dtype": "<f4", "shape": [3], "data": "AAAAAA=="},
    {"__ndarray__": True, "dtype": "<f4", "shape": [-1], "data": ""},
    {"__ndarray__": True, "dtype": "<f4", "shape": [1], "data": "not base64!"},
])
def test_bad_json_arrays(payload):
    with pytest.raises(wire.WireError):
        wire.from_jsonable(payload)


def test_bad_msgpack():
    with pytest.raises(wire.WireError, match="malformed"):
        wire.unpackb(b"\xc1\xff\x00")
    import msgpack
    bad_ext = msgpack.packb(msgpack.ExtType(42, msgpack.packb(["<f4", [2], b"\x00" * 4])))
    with pytest.raises(wire.WireError, match="bytes"):
        wire.unpackb(bad_ext)
    other_ext = msgpack.packb(msgpack.ExtType(7, b"x"))
    with pytest.raises(wire.WireError, match="ext type 7"):
        wire.unpackb(other_ext)


def test_element_limit():
    a = np.zeros(1000, np.float32)
    with pytest.raises(wire.WireError, match="limit"):
        wire.unpackb(wire.packb(a), max_elements=100)


def test_pickle_is_never_used():
    # an ndarray subclass or any python object that is not plain data fails to encode
    class Thing:
        pass
    with pytest.raises(TypeError):
        wire.packb({"x": Thing()})
