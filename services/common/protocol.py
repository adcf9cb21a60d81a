"""Request bodies and responses in JSON or msgpack, and clear 4xx errors.

Content-Type ``application/msgpack`` (also ``application/x-msgpack``) or ``application/json``
chooses the request decoding; ``Accept`` chooses the response encoding (msgpack when it
names msgpack, JSON otherwise). ndarrays use :mod:`cbfocus.wire`. Errors are always JSON:
``{"error": <message>, "field": <dotted path or null>, "request_id": <id>}``.
"""

from __future__ import annotations

from typing import Any, Iterable, TypeVar

import numpy as np
from fastapi import Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, ValidationError
from pydantic.functional_validators import PlainValidator
from pydantic.json_schema import WithJsonSchema
from typing_extensions import Annotated

from cbfocus import wire

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
JSON_TYPE = "application/json"
M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """A request or response body of the stack: unknown fields are refused (a 422 naming them), arrays allowed."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


class ServiceError(Exception):
    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status, self.message, self.field = status, message, field


def _ndarray(v: Any) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    raise ValueError("expected an ndarray ({dtype, shape, data}: msgpack ext 42 or {'__ndarray__': true, ...} in JSON)")


NDArray = Annotated[Any, PlainValidator(_ndarray), WithJsonSchema({
    "type": "object", "description": "ndarray: {__ndarray__: true, dtype, shape, data (base64)} in JSON; ext 42 in msgpack",
    "properties": {"__ndarray__": {"const": True}, "dtype": {"type": "string"},
                   "shape": {"type": "array", "items": {"type": "integer"}}, "data": {"type": "string"}}})]


def check_array(a: np.ndarray, field: str, *, dtypes: Iterable[str] | None = None, ndim: int | None = None,
                shape: tuple[int | None, ...] | None = None, finite: bool = False) -> np.ndarray:
    """Validate an ndarray field; raise a 422 that names it."""
    if dtypes is not None:
        kinds = tuple(dtypes)
        if not any(_dtype_ok(a.dtype, k) for k in kinds):
            raise ServiceError(422, f"dtype {a.dtype} not allowed (expected {', '.join(kinds)})", field)
    if ndim is not None and a.ndim != ndim:
        raise ServiceError(422, f"expected {ndim} dimensions, got shape {list(a.shape)}", field)
    if shape is not None:
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            want = ["*" if s is None else s for s in shape]
            raise ServiceError(422, f"expected shape {want}, got {list(a.shape)}", field)
    if finite and np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        raise ServiceError(422, "contains NaN or inf", field)
    return a


def check_goals(goals: dict, names) -> dict[str, np.ndarray]:
    """Straight-line goals: each names one of ``names`` and is 3 finite numbers (else a 422)."""
    out = {}
    for k, v in goals.items():
        if k not in names or len(v) != 3 or not np.isfinite(v).all():
            raise ServiceError(422, f"goal for {k!r} must name an object and be 3 finite numbers", f"goals.{k}")
        out[k] = np.asarray(v, np.float32)
    return out


_KIND_CODES = {"float": "f", "int": "i", "uint": "u", "bool": "b"}   # numpy's dtype.kind of each


def _dtype_ok(dt: np.dtype, kind: str) -> bool:
    code = _KIND_CODES.get(kind)
    return np.dtype(dt).kind == code if code is not None else np.dtype(dt) == np.dtype(kind)


def wants_msgpack(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    return any(t in accept for t in MSGPACK_TYPES)


async def read_body(request: Request, max_bytes: int, max_elements: int) -> Any:
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > max_bytes:
        raise ServiceError(413, f"body of {length} bytes exceeds the limit of {max_bytes}", "body")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:
            raise ServiceError(413, f"body exceeds the limit of {max_bytes} bytes", "body")
        chunks.append(chunk)
    raw = b"".join(chunks)
    ctype = request.headers.get("content-type", JSON_TYPE).split(";")[0].strip().lower()
    try:
        if ctype in MSGPACK_TYPES:
            return wire.unpackb(raw, max_elements=max_elements)
        if ctype in (JSON_TYPE, "") or ctype.endswith("+json"):
            return wire.loads_json(raw, max_elements=max_elements)
    except wire.WireError as exc:
        raise ServiceError(400, str(exc), "body") from None
    raise ServiceError(415, f"unsupported Content-Type {ctype!r}; use application/json or application/msgpack", "body")


def parse(model: type[M], data: Any) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err.get("loc", ())) or "body"   # no location: the body as a whole
        raise ServiceError(422, f"{err.get('msg', 'invalid value')}", field) from None


def encode(obj: Any, request: Request, status: int = 200, headers: dict | None = None) -> Response:
    if isinstance(obj, BaseModel):
        obj = obj.model_dump()
    if wants_msgpack(request):
        return Response(wire.packb(obj), status_code=status, media_type=MSGPACK_TYPES[0], headers=headers)
    return Response(wire.dumps_json(obj), status_code=status, media_type=JSON_TYPE, headers=headers)


def body_schema(model: type[BaseModel]) -> dict:
    """``openapi_extra`` declaring a request body decoded by hand (JSON or msgpack)."""
    return {"requestBody": {"required": True, "content": {
        JSON_TYPE: {"schema": model.model_json_schema()},
        MSGPACK_TYPES[0]: {"schema": {"type": "string", "format": "binary",
                                      "description": f"msgpack of {model.__name__}"}}}}}
