"""The wire format for ndarrays: msgpack ext type or base64 JSON, never pickle.

An ndarray is the triple ``{dtype, shape, data}``:

* ``dtype``: a little-endian numpy type string from :data:`ALLOWED_DTYPES`
  (``"|b1"``, ``"|u1"``, ``"|i1"``, ``"<u2"``, ``"<i2"``, ``"<u4"``, ``"<i4"``, ``"<u8"``,
  ``"<i8"``, ``"<f2"``, ``"<f4"``, ``"<f8"``);
* ``shape``: a list of non-negative ints;
* ``data``: the C-order raw bytes, ``prod(shape) * itemsize`` long.

In msgpack it is ext type :data:`NDARRAY_EXT` (42) whose payload is the msgpack array
``[dtype, shape, data]`` (``data`` as bin). In JSON it is the object
``{"__ndarray__": true, "dtype": ..., "shape": [...], "data": "<base64 of the bytes>"}``.
"""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import msgpack
import numpy as np

NDARRAY_EXT = 42
ALLOWED_DTYPES = frozenset(
    ["|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8"]
)
DEFAULT_MAX_ELEMENTS = 64 * 1024 * 1024
MAX_NDIM = 8


class WireError(ValueError):
    """Raised for any malformed payload; the message names what is wrong."""


def _dtype_str(arr: np.ndarray) -> str:
    dt = arr.dtype
    if dt.byteorder == ">":
        dt = dt.newbyteorder("<")
    s = dt.str
    if s not in ALLOWED_DTYPES:
        raise WireError(f"dtype {arr.dtype} cannot travel on the wire (numeric dtypes only)")
    return s


def check_array(dtype: Any, shape: Any, nbytes: int, max_elements: int) -> tuple[np.dtype, tuple[int, ...]]:
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise WireError(f"ndarray dtype {dtype!r} is not allowed; allowed: {sorted(ALLOWED_DTYPES)}")
    if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)):
        raise WireError(f"ndarray shape {shape!r} must be a list of at most {MAX_NDIM} non-negative ints")
    n = math.prod(shape)   # exact Python ints: no overflow
    if n > max_elements:
        raise WireError(f"ndarray with {n} elements exceeds the limit of {max_elements}")
    dt = np.dtype(dtype)
    if n * dt.itemsize != nbytes:
        raise WireError(f"ndarray data has {nbytes} bytes, shape {list(shape)} of {dtype} needs {n * dt.itemsize}")
    return dt, tuple(shape)


def _array_triple(arr: np.ndarray) -> tuple[str, list[int], bytes]:
    dts = _dtype_str(arr)
    return dts, list(arr.shape), np.ascontiguousarray(arr, dtype=np.dtype(dts)).tobytes()


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        dts, shape, data = _array_triple(obj)
        return msgpack.ExtType(NDARRAY_EXT, msgpack.packb([dts, shape, data], use_bin_type=True))
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "model_dump"):
        return obj.model_dump()
    raise TypeError(f"cannot encode object of type {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes, max_elements: int = DEFAULT_MAX_ELEMENTS) -> Any:
    def ext_hook(code: int, payload: bytes):
        if code != NDARRAY_EXT:
            raise WireError(f"unknown msgpack ext type {code}")
        try:
            dtype, shape, raw = msgpack.unpackb(payload, raw=False)
        except Exception as exc:  # noqa: BLE001 - any decoding failure is a bad payload
            raise WireError(f"malformed ndarray ext payload: {exc}") from None
        if not isinstance(raw, bytes):
            raise WireError("ndarray data must be bin")
        dt, shp = check_array(dtype, shape, len(raw), max_elements)
        return np.frombuffer(raw, dtype=dt).reshape(shp).copy()

    try:
        return msgpack.unpackb(data, ext_hook=ext_hook, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise WireError(f"malformed msgpack body: {exc}") from None


def to_jsonable(obj: Any) -> Any:
    """Replace ndarrays by their base64 JSON form, recursively."""
    if isinstance(obj, np.ndarray):
        dts, shape, data = _array_triple(obj)
        return {"__ndarray__": True, "dtype": dts, "shape": shape, "data": base64.b64encode(data).decode()}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "model_dump"):
        return to_jsonable(obj.model_dump())
    return obj


def from_jsonable(obj: Any, max_elements: int = DEFAULT_MAX_ELEMENTS) -> Any:
    """Inverse of :func:`to_jsonable`."""
    if isinstance(obj, dict):
        if obj.get("__ndarray__") is True:
            data = obj.get("data")
            if not isinstance(data, str):
                raise WireError("ndarray 'data' must be a base64 string")
            try:
                raw = base64.b64decode(data, validate=True)
            except Exception:  # noqa: BLE001
                raise WireError("ndarray 'data' is not valid base64") from None
            dt, shp = check_array(obj.get("dtype"), obj.get("shape"), len(raw), max_elements)
            return np.frombuffer(raw, dtype=dt).reshape(shp).copy()
        return {k: from_jsonable(v, max_elements) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_jsonable(v, max_elements) for v in obj]
    return obj


def dumps_json(obj: Any) -> bytes:
    return json.dumps(to_jsonable(obj), allow_nan=False).encode()


def loads_json(data: bytes | str, max_elements: int = DEFAULT_MAX_ELEMENTS) -> Any:
    try:
        obj = json.loads(data)
    except Exception as exc:  # noqa: BLE001
        raise WireError(f"malformed JSON body: {exc}") from None
    return from_jsonable(obj, max_elements)
