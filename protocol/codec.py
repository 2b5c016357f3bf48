"""A small, fast binary codec for the fleet's messages.

Frame layout (little-endian)::

    header  12 B   magic "UF" | type id u8 | version u8 | body length u32 | CRC-32 of body u32
    body           fixed-size scalars packed by one `struct` | then, in field order,
                   strings (u16 length + UTF-8) and arrays (u8 ndim, u32 × ndim shape, raw bytes)

Arrays travel as raw buffers (`np.frombuffer`, no per-element work). Every decoding failure
raises `ProtocolError` saying what was wrong. A message is a dataclass whose fields are
declared with `wire(...)`; `@message(type_id, version, name)` registers it.
"""

from __future__ import annotations

import base64
import dataclasses
import struct
import zlib
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from protocol.errors import ProtocolError

MAGIC = b"UF"
HEADER = struct.Struct("<2sBBII")
MAX_BODY_BYTES = 16 * 1024 * 1024  # no fleet message comes near this; bigger is an attack or a bug
MAX_STR_BYTES = 1024

_SCALARS: dict[str, str] = {
    "bool": "?",
    "u8": "B",
    "u16": "H",
    "u32": "I",
    "u64": "Q",
    "i32": "i",
    "f32": "f",
    "f64": "d",
}
_ARRAY_HEAD = struct.Struct("<B")
_STR_HEAD = struct.Struct("<H")


@dataclass(frozen=True)
class Array:
    """An ndarray field: fixed dtype, shape with `None` for free dimensions."""

    dtype: str
    shape: tuple[int | None, ...]

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype).newbyteorder("<")


WireKind = str | Array


def wire(kind: WireKind, default: Any = dataclasses.MISSING) -> Any:
    """Declare a message field with its wire kind (`"f64"`, `"str"`, `Array("float32", (None, 3))`)."""
    if isinstance(kind, str) and kind not in _SCALARS and kind != "str":
        raise ValueError(f"unknown wire kind {kind!r}")
    if isinstance(kind, Array):
        if default is not dataclasses.MISSING:
            raise ValueError("array fields cannot have a default")
        return dataclasses.field(metadata={"wire": kind})
    return dataclasses.field(default=default, metadata={"wire": kind})


@dataclass(frozen=True)
class _Spec:
    name: str
    type_id: int
    version: int
    fields: tuple[tuple[str, WireKind], ...]
    scalar_names: tuple[str, ...]
    scalar_struct: struct.Struct
    var_fields: tuple[tuple[str, WireKind], ...]


REGISTRY: dict[int, type] = {}
T = TypeVar("T")


def message(type_id: int, version: int, name: str):
    """Class decorator: make a wire message out of a dataclass with `wire()` fields."""

    def deco(cls: type[T]) -> type[T]:
        cls = dataclass(eq=False)(cls)
        fields = tuple((f.name, f.metadata["wire"]) for f in dataclasses.fields(cls))
        scalars = tuple((n, k) for n, k in fields if isinstance(k, str) and k != "str")
        var = tuple((n, k) for n, k in fields if not (isinstance(k, str) and k != "str"))
        spec = _Spec(
            name=name,
            type_id=type_id,
            version=version,
            fields=fields,
            scalar_names=tuple(n for n, _ in scalars),
            scalar_struct=struct.Struct("<" + "".join(_SCALARS[k] for _, k in scalars)),
            var_fields=var,
        )
        if type_id in REGISTRY:
            raise ValueError(f"type id {type_id} already used by {REGISTRY[type_id].__name__}")
        REGISTRY[type_id] = cls
        cls.SPEC = spec  # type: ignore[attr-defined]
        cls.TYPE_ID = type_id  # type: ignore[attr-defined]
        cls.VERSION = version  # type: ignore[attr-defined]
        cls.NAME = name  # type: ignore[attr-defined]
        cls.__eq__ = _msg_eq  # type: ignore[method-assign]
        return cls

    return deco


class Message:
    """Typing helper: what `@message` adds to a class."""

    SPEC: ClassVar[_Spec]
    TYPE_ID: ClassVar[int]
    VERSION: ClassVar[int]
    NAME: ClassVar[str]


def _msg_eq(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return NotImplemented
    for name, kind in a.SPEC.fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(kind, Array):
            if not (x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")):
                return False
        elif kind in ("f32", "f64"):
            if not (x == y or (x != x and y != y)):
                return False
        elif x != y:
            return False
    return True


# ----------------------------------------------------------------------------- encode


def _as_array(name: str, spec_name: str, value: Any, kind: Array) -> np.ndarray:
    arr = np.ascontiguousarray(value, dtype=kind.np_dtype)
    if arr.ndim != len(kind.shape) or any(s is not None and s != d for s, d in zip(kind.shape, arr.shape)):
        raise ProtocolError(f"{spec_name}.{name} has shape {arr.shape}, need {_shape_str(kind.shape)}")
    return arr


def encode(msg: Any) -> bytes:
    """Encode a registered message into one frame."""
    spec: _Spec = type(msg).SPEC
    try:
        head = spec.scalar_struct.pack(*(getattr(msg, n) for n in spec.scalar_names))
    except struct.error as exc:
        raise ProtocolError(f"{spec.name}: a scalar field is out of range or of the wrong type ({exc})") from exc
    parts = [head]
    for name, kind in spec.var_fields:
        value = getattr(msg, name)
        if kind == "str":
            raw = str(value).encode("utf-8")
            if len(raw) > MAX_STR_BYTES:
                raise ProtocolError(f"{spec.name}.{name} is {len(raw)} bytes, at most {MAX_STR_BYTES}")
            parts += [_STR_HEAD.pack(len(raw)), raw]
        else:
            arr = _as_array(name, spec.name, value, kind)
            parts += [_ARRAY_HEAD.pack(arr.ndim), struct.pack(f"<{arr.ndim}I", *arr.shape), arr.tobytes()]
    body = b"".join(parts)
    if len(body) > MAX_BODY_BYTES:
        raise ProtocolError(f"{spec.name} body is {len(body)} bytes, at most {MAX_BODY_BYTES}")
    return HEADER.pack(MAGIC, spec.type_id, spec.version, len(body), zlib.crc32(body)) + body


# ----------------------------------------------------------------------------- decode


def peek(frame: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(type id, version) of a frame after checking magic and length; raises ProtocolError."""
    buf = memoryview(frame).cast("B") if not isinstance(frame, bytes) else frame
    if len(buf) < HEADER.size:
        raise ProtocolError(f"frame is {len(buf)} bytes, shorter than the {HEADER.size}-byte header")
    magic, type_id, version, length, _ = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ProtocolError(f"frame starts with {bytes(magic)!r}, not the fleet magic {MAGIC!r}")
    return type_id, version


def decode(frame: bytes | bytearray | memoryview, expect: type[T] | None = None) -> T:
    """Decode one frame; with `expect`, refuse any other message type.

    Raises `ProtocolError` on a short, corrupt, foreign, unknown, wrong-type or wrong-version
    frame, or one whose arrays do not match their declared shapes.
    """
    buf = bytes(frame)
    type_id, version = peek(buf)
    _, _, _, length, crc = HEADER.unpack_from(buf, 0)
    cls = REGISTRY.get(type_id)
    if cls is None:
        raise ProtocolError(f"unknown message type id {type_id}")
    spec: _Spec = cls.SPEC
    if expect is not None and cls is not expect:
        raise ProtocolError(f"expected a {expect.SPEC.name} frame, got {spec.name}")  # type: ignore[attr-defined]
    if version != spec.version:
        raise ProtocolError(f"{spec.name} frame is version {version}, this build reads version {spec.version}")
    body = memoryview(buf)[HEADER.size :]
    if len(body) != length:
        raise ProtocolError(f"{spec.name} v{version} frame body is {len(body)} bytes, header says {length}")
    if zlib.crc32(body) != crc:
        raise ProtocolError(f"{spec.name} v{version} frame fails its CRC-32 check (corrupt)")
    return _decode_body(cls, spec, body)


def _decode_body(cls: type, spec: _Spec, body: memoryview) -> Any:
    n = spec.scalar_struct.size
    if len(body) < n:
        raise ProtocolError(f"{spec.name} body is {len(body)} bytes, scalars alone need {n}")
    values: dict[str, Any] = dict(zip(spec.scalar_names, spec.scalar_struct.unpack_from(body, 0)))
    off = n
    for name, kind in spec.var_fields:
        if kind == "str":
            if off + 2 > len(body):
                raise ProtocolError(f"{spec.name}.{name}: truncated before string length")
            (ln,) = _STR_HEAD.unpack_from(body, off)
            off += 2
            if ln > MAX_STR_BYTES or off + ln > len(body):
                raise ProtocolError(f"{spec.name}.{name}: string of {ln} bytes overruns the frame")
            try:
                values[name] = bytes(body[off : off + ln]).decode("utf-8")
            except UnicodeDecodeError as exc:
                raise ProtocolError(f"{spec.name}.{name} is not valid UTF-8") from exc
            off += ln
            continue
        assert isinstance(kind, Array)
        if off + 1 > len(body):
            raise ProtocolError(f"{spec.name}.{name}: truncated before array header")
        (ndim,) = _ARRAY_HEAD.unpack_from(body, off)
        off += 1
        if ndim != len(kind.shape):
            raise ProtocolError(f"{spec.name}.{name} has {ndim} dimensions, need {len(kind.shape)}")
        if off + 4 * ndim > len(body):
            raise ProtocolError(f"{spec.name}.{name}: truncated inside array shape")
        shape = struct.unpack_from(f"<{ndim}I", body, off)
        off += 4 * ndim
        if any(s is not None and s != d for s, d in zip(kind.shape, shape)):
            raise ProtocolError(f"{spec.name}.{name} has shape {shape}, need {_shape_str(kind.shape)}")
        count = int(np.prod(shape, dtype=np.int64)) if ndim else 1
        nbytes = count * kind.np_dtype.itemsize
        if off + nbytes > len(body):
            raise ProtocolError(f"{spec.name}.{name}: array of {nbytes} bytes overruns the frame")
        arr = np.frombuffer(body, dtype=kind.np_dtype, count=count, offset=off).reshape(shape)
        if kind.dtype == "bool" and arr.view(np.uint8).max(initial=0) > 1:
            raise ProtocolError(f"{spec.name}.{name}: boolean array holds values other than 0/1")
        values[name] = arr
        off += nbytes
    if off != len(body):
        raise ProtocolError(f"{spec.name} body has {len(body) - off} trailing bytes")
    return cls(**values)


def _shape_str(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


# ----------------------------------------------------------------------------- JSON


def to_json(msg: Any) -> dict[str, Any]:
    """A JSON-able dict (arrays as {dtype, shape, data: base64}) matching `json_schema(type(msg))`."""
    spec: _Spec = type(msg).SPEC
    out: dict[str, Any] = {"_type": spec.name, "_version": spec.version}
    for name, kind in spec.fields:
        v = getattr(msg, name)
        if isinstance(kind, Array):
            arr = np.ascontiguousarray(v, dtype=kind.np_dtype)
            out[name] = {"dtype": kind.dtype, "shape": list(arr.shape), "data": base64.b64encode(arr.tobytes()).decode()}
        elif kind in ("f32", "f64"):
            out[name] = float(v) if np.isfinite(v) else None
        elif kind == "bool":
            out[name] = bool(v)
        elif kind == "str":
            out[name] = str(v)
        else:
            out[name] = int(v)
    return out


def from_json(cls: type[T], obj: dict[str, Any]) -> T:
    """Inverse of `to_json`; raises ProtocolError on anything that does not fit."""
    spec: _Spec = cls.SPEC  # type: ignore[attr-defined]
    if not isinstance(obj, dict):
        raise ProtocolError(f"{spec.name} JSON must be an object")
    if obj.get("_type") != spec.name or obj.get("_version") != spec.version:
        raise ProtocolError(f"JSON is {obj.get('_type')} v{obj.get('_version')}, need {spec.name} v{spec.version}")
    values: dict[str, Any] = {}
    for name, kind in spec.fields:
        if name not in obj:
            raise ProtocolError(f"{spec.name} JSON lacks field {name!r}")
        v = obj[name]
        try:
            if isinstance(kind, Array):
                raw = base64.b64decode(v["data"], validate=True)
                arr = np.frombuffer(raw, dtype=kind.np_dtype).reshape(tuple(v["shape"]))
                values[name] = _as_array(name, spec.name, arr, kind)
            elif kind in ("f32", "f64"):
                values[name] = float("nan") if v is None else float(v)
            elif kind == "bool":
                values[name] = bool(v)
            elif kind == "str":
                values[name] = str(v)
            else:
                values[name] = int(v)
        except ProtocolError:
            raise
        except Exception as exc:  # noqa: BLE001 - any malformed JSON value becomes one error type
            raise ProtocolError(f"{spec.name}.{name}: bad JSON value ({exc})") from exc
    return cls(**values)


def json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of `to_json(msg)` for an MCAP channel."""
    spec: _Spec = cls.SPEC  # type: ignore[attr-defined]
    props: dict[str, Any] = {
        "_type": {"const": spec.name},
        "_version": {"const": spec.version},
    }
    for name, kind in spec.fields:
        if isinstance(kind, Array):
            props[name] = {
                "type": "object",
                "description": f"{kind.dtype} array of shape {_shape_str(kind.shape)}, raw little-endian bytes in base64",
                "properties": {
                    "dtype": {"const": kind.dtype},
                    "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": len(kind.shape), "maxItems": len(kind.shape)},
                    "data": {"type": "string", "contentEncoding": "base64"},
                },
                "required": ["dtype", "shape", "data"],
            }
        elif kind in ("f32", "f64"):
            props[name] = {"type": ["number", "null"]}
        elif kind == "bool":
            props[name] = {"type": "boolean"}
        elif kind == "str":
            props[name] = {"type": "string", "maxLength": MAX_STR_BYTES}
        else:
            bits = {"u8": 8, "u16": 16, "u32": 32, "u64": 64}.get(kind)
            props[name] = {"type": "integer", "minimum": 0, "maximum": 2**bits - 1} if bits else {"type": "integer"}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"usv_fleet.{spec.name}",
        "description": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else spec.name,
        "type": "object",
        "properties": props,
        "required": list(props),
    }
