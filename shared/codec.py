"""msgpack wire codec for `shared.messages`. Never pickle.

Envelope: a msgpack map ``{"type": <message class name>, "v": <schema version>, "data": {...}}``.
A numpy array is a map ``{"__nd__": 1, "dtype": "<f8", "shape": [..], "data": <raw bytes>}``
with the bytes little-endian and C-contiguous, so any language can read it.

`decode` raises `CodecError` and nothing else on bad input: random bytes, truncation, an
unknown type or version, a wrong dtype or shape, NaN or infinity, a payload over the size
limit. The message names the offending field as ``Type.field``.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from shared.messages import MESSAGE_TYPES, Message

# Large enough for a 1080p rgb8 frame (6.2 MB); a service may pass its own limit.
DEFAULT_MAX_BYTES = 16 * 1024 * 1024
_ND = "__nd__"
# Only plain numeric dtypes travel; anything else (object, structured, datetime) is refused.
_WIRE_DTYPES = {"|u1", "|i1", "|b1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f4", "<f8"}
_NUMPY_DTYPES = {name: np.dtype(name) for name in _WIRE_DTYPES}

M = TypeVar("M", bound=Message)


class CodecError(ValueError):
    """A payload that cannot be decoded into a valid message (the reason names the field)."""


def _little_endian(a: np.ndarray) -> np.ndarray:
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and np.little_endian is False):
        a = a.astype(a.dtype.newbyteorder("<"))
    return np.ascontiguousarray(a)


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        dtype = obj.dtype.str
        if dtype not in _WIRE_DTYPES:  # '<f8' etc.: little-endian already, nothing to convert
            obj = _little_endian(obj)
            dtype = obj.dtype.str
            if dtype not in _WIRE_DTYPES:
                raise CodecError(f"array dtype {obj.dtype} cannot travel on the wire")
        # tobytes() is C order whatever the array's layout: no contiguous copy needed first
        return {_ND: 1, "dtype": dtype, "shape": list(obj.shape), "data": obj.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: Message) -> bytes:
    """Encode a message; raises CodecError for values that cannot travel."""
    envelope = {"type": type(msg).__name__, "v": msg.SCHEMA_VERSION, "data": dict(msg.__dict__)}
    try:
        return msgpack.packb(envelope, default=_pack_default, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"{type(msg).__name__}: cannot encode: {exc}") from exc


def _unpack_array(obj: dict) -> Any:
    if obj.get(_ND) != 1:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in _WIRE_DTYPES:
        raise CodecError(f"array dtype {dtype!r} is not allowed on the wire")
    if not isinstance(shape, list) or not all(isinstance(d, int) and 0 <= d for d in shape):
        raise CodecError(f"array shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, bytes):
        raise CodecError("array data is not raw bytes")
    dt = _NUMPY_DTYPES[dtype]
    count = math.prod(shape)
    if count * dt.itemsize != len(data):
        raise CodecError(f"array of dtype {dtype} and shape {shape} needs {count * dt.itemsize} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


def _unpack(payload: bytes, max_bytes: int) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            use_list=True,
            strict_map_key=True,
            object_hook=_unpack_array,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_array_len=1 << 20,
            max_map_len=1 << 16,
            max_ext_len=0,
        )
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises many types on garbage; all mean "malformed"
        raise CodecError(f"malformed payload: {type(exc).__name__}: {exc}") from None


def _describe(exc: ValidationError, type_name: str) -> str:
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        if not loc and ": " in msg and msg.split(": ", 1)[0].isidentifier():
            loc, msg = msg.split(": ", 1)  # model-level checks prefix the field they concern
        parts.append(f"{type_name}.{loc}: {msg}" if loc else f"{type_name}: {msg}")
    return "; ".join(parts)


def decode(
    payload: bytes | bytearray | memoryview, expected: type[M] | None = None, max_bytes: int = DEFAULT_MAX_BYTES
) -> M:
    """Decode and validate a payload; with `expected`, the message must be of that type."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise CodecError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise CodecError(f"payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    envelope = _unpack(bytes(payload), max_bytes)
    if not isinstance(envelope, dict) or not {"type", "v", "data"} <= envelope.keys():
        raise CodecError("not a message envelope (a map with type, v and data)")
    type_name, version, data = envelope["type"], envelope["v"], envelope["data"]
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise CodecError(f"unknown message type {type_name!r}; known: {sorted(MESSAGE_TYPES)}")
    if expected is not None and cls is not expected:
        raise CodecError(f"expected {expected.__name__}, got {type_name}")
    if version != cls.SCHEMA_VERSION:
        raise CodecError(
            f"{type_name}: schema version {version!r} unsupported (this build speaks {cls.SCHEMA_VERSION})"
        )
    if not isinstance(data, dict):
        raise CodecError(f"{type_name}: data is not a map")
    for name, spec in cls.array_specs.items():
        value = data.get(name)
        if isinstance(value, np.ndarray) and value.dtype != spec.dtype:
            raise CodecError(f"{type_name}.{name}: dtype {value.dtype.str} on the wire, expected {spec.dtype.str}")
        if name in data and not isinstance(value, np.ndarray):
            raise CodecError(f"{type_name}.{name}: expected an encoded array, got {type(value).__name__}")
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise CodecError(_describe(exc, type_name)) from None
    except CodecError:
        raise
    except Exception as exc:  # a validator tripping on a pathological value is still bad input
        raise CodecError(f"{type_name}: invalid: {type(exc).__name__}: {exc}") from None


def envelope_header(
    payload: bytes | bytearray | memoryview, max_bytes: int = DEFAULT_MAX_BYTES
) -> tuple[str, int | None]:
    """(type name, data.stamp_ns or None) of a payload, what a recorder files it under, without
    decoding its arrays (a quarter of the cost of `decode_envelope`). Raises CodecError on what
    is no envelope; "unknown" for a type that is not a string."""
    if len(payload) > max_bytes:
        raise CodecError(f"payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    try:
        env = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False, max_ext_len=0)
    except Exception as exc:  # garbage: many msgpack error types, all "malformed"
        raise CodecError(f"malformed payload: {type(exc).__name__}: {exc}") from None
    if not isinstance(env, dict):
        raise CodecError("not a message envelope")
    type_name = env.get("type") if isinstance(env.get("type"), str) else "unknown"
    data = env.get("data")
    stamp = data.get("stamp_ns") if isinstance(data, dict) else None
    return type_name, stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None


def decode_envelope(payload: bytes | bytearray | memoryview, max_bytes: int = DEFAULT_MAX_BYTES) -> dict:
    """The raw envelope (arrays decoded, no model validation): for tools that show anything."""
    if len(payload) > max_bytes:
        raise CodecError(f"payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    env = _unpack(bytes(payload), max_bytes)
    if not isinstance(env, dict):
        raise CodecError("not a message envelope")
    return env
