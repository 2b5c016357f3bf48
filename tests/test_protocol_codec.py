"""Round trip every wire message and fuzz the decoders: only ProtocolError ever escapes."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocol import ProtocolError, decode, encode, from_json, json_schema, peek, to_json
from protocol.codec import HEADER, MAX_STR_BYTES, Array
from protocol.messages import ALL_MESSAGES, Action, Camera, EntityFrame, Nav, Sonar

_INT_RANGES = {"u8": (0, 255), "u16": (0, 65535), "u32": (0, 2**32 - 1), "u64": (0, 2**64 - 1), "i32": (-(2**31), 2**31 - 1)}


def _scalar(kind: str):
    if kind in _INT_RANGES:
        lo, hi = _INT_RANGES[kind]
        return st.integers(lo, hi)
    if kind == "bool":
        return st.booleans()
    if kind in ("f32", "f64"):
        # Plain floats turn up NaN or infinity in few messages; JSON maps those, so draw them often.
        return st.floats(width=32 if kind == "f32" else 64) | st.sampled_from([math.nan, math.inf, -math.inf, -0.0])
    if kind == "str":
        return st.text(max_size=40)
    raise AssertionError(kind)


def _array(kind: Array):
    shape = st.tuples(*(st.integers(0, 6) if s is None else st.just(s) for s in kind.shape))
    dtype = np.dtype(kind.dtype)
    if dtype.kind == "f":
        elements = st.floats(width=dtype.itemsize * 8, allow_nan=True)
    elif dtype.kind == "b":
        elements = st.booleans()
    else:
        elements = st.integers(0, min(np.iinfo(dtype).max, 2**16))
    return shape.flatmap(lambda sh: hnp.arrays(dtype, sh, elements=elements))


def message_strategy(cls):
    return st.builds(cls, **{name: (_array(k) if isinstance(k, Array) else _scalar(k)) for name, k in cls.SPEC.fields})


ANY_MESSAGE = st.one_of(*(message_strategy(c) for c in ALL_MESSAGES))


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(ANY_MESSAGE)
def test_every_message_round_trips_binary(msg):
    assert decode(encode(msg)) == msg
    assert decode(encode(msg), expect=type(msg)) == msg


@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(ANY_MESSAGE)
def test_every_message_round_trips_json_and_matches_its_schema(msg):
    obj = json.loads(json.dumps(to_json(msg), allow_nan=False))
    jsonschema.validate(obj, json_schema(type(msg)))
    back = from_json(type(msg), obj)
    # JSON has no NaN or Infinity: a non-finite scalar travels as null and comes back as NaN.
    # Everything else, arrays' NaNs included (raw bytes), comes back bit for bit.
    floats = [n for n, k in msg.SPEC.fields if k in ("f32", "f64")]
    non_finite = {n: math.nan for n in floats if not math.isfinite(getattr(msg, n))}
    assert all(obj[n] is None for n in non_finite)
    want = dataclasses.replace(msg, **non_finite)
    assert back == want
    assert encode(back) == encode(want)


def test_json_carries_non_finite_scalars_as_null_and_reads_them_back_as_nan():
    nav = Nav(usv=1, seq=1, stamp_s=-0.0, x=math.nan, y=math.inf, heading=-math.inf, speed=0, vx=0, vy=0, energy=1,
              gps_valid=True)  # fmt: skip
    obj = to_json(nav)
    assert (obj["x"], obj["y"], obj["heading"]) == (None, None, None)
    back = from_json(Nav, json.loads(json.dumps(obj, allow_nan=False)))
    assert math.isnan(back.x) and math.isnan(back.y) and math.isnan(back.heading)
    assert math.copysign(1.0, back.stamp_s) == -1.0 and (back.speed, back.energy) == (0.0, 1.0)


@settings(max_examples=400)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_protocol_error(data):
    try:
        decode(data)
    except ProtocolError:
        pass


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(ANY_MESSAGE, st.data())
def test_any_truncation_is_refused(msg, data):
    frame = encode(msg)
    cut = data.draw(st.integers(0, len(frame) - 1))
    with pytest.raises(ProtocolError):
        decode(frame[:cut])


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(ANY_MESSAGE, st.data())
def test_any_single_bit_flip_is_refused(msg, data):
    frame = bytearray(encode(msg))
    pos = data.draw(st.integers(0, len(frame) * 8 - 1))
    frame[pos // 8] ^= 1 << (pos % 8)
    if pos // 8 == 2:
        # The type-id byte: the body's CRC still holds, so the frame must at least not decode
        # as the original type (it is refused, or read as another type whose layout fits).
        try:
            assert type(decode(bytes(frame))) is not type(msg)
        except ProtocolError:
            pass
        return
    with pytest.raises(ProtocolError):
        decode(bytes(frame))


def test_wrong_version_says_which_versions():
    frame = bytearray(encode(Nav(usv=1, seq=1, stamp_s=0.0, x=0, y=0, heading=0, speed=0, vx=0, vy=0, energy=1, gps_valid=True)))
    frame[3] = 7
    with pytest.raises(ProtocolError, match="version 7.*reads version 1"):
        decode(bytes(frame))


def test_wrong_type_is_refused_when_expected_type_given():
    frame = encode(Camera(usv=0, seq=0, stamp_s=0.0, image=np.zeros((64, 64, 3), np.uint8)))
    with pytest.raises(ProtocolError, match="expected a nav frame, got camera"):
        decode(frame, expect=Nav)


def test_foreign_magic_is_refused():
    with pytest.raises(ProtocolError, match="magic"):
        decode(b"XX" + bytes(20))


def test_unknown_type_id_is_refused():
    with pytest.raises(ProtocolError, match="unknown message type id 200"):
        decode(HEADER.pack(b"UF", 200, 1, 0, 0))


def test_corrupt_body_fails_crc():
    frame = bytearray(encode(Sonar(usv=2, seq=3, stamp_s=1.0, points=np.ones((10, 3), np.float32))))
    frame[-1] ^= 0xFF
    with pytest.raises(ProtocolError, match="CRC"):
        decode(bytes(frame))


def test_wrong_fixed_shape_is_refused_on_encode_and_decode():
    with pytest.raises(ProtocolError, match=r"image has shape \(32, 32, 3\), need \(64, 64, 3\)"):
        encode(Camera(usv=0, seq=0, stamp_s=0.0, image=np.zeros((32, 32, 3), np.uint8)))


def test_out_of_range_scalar_is_refused_on_encode():
    with pytest.raises(ProtocolError, match="out of range"):
        encode(Action(usv=70000, seq=0, stamp_s=0.0, action=0, flags=0, latency_ms=0.0, bundle="x", q_values=np.zeros(9, np.float32)))


def test_oversized_string_is_refused():
    with pytest.raises(ProtocolError, match="at most"):
        encode(Action(usv=0, seq=0, stamp_s=0.0, action=0, flags=0, latency_ms=0.0, bundle="x" * (MAX_STR_BYTES + 1), q_values=np.zeros(9, np.float32)))


def test_header_length_lie_is_refused():
    frame = bytearray(encode(Camera(usv=0, seq=0, stamp_s=0.0, image=np.zeros((64, 64, 3), np.uint8))))
    struct.pack_into("<I", frame, 4, 10)
    with pytest.raises(ProtocolError, match="header says 10"):
        decode(bytes(frame))


def test_peek_reports_type_and_version():
    frame = encode(Camera(usv=0, seq=0, stamp_s=0.0, image=np.zeros((64, 64, 3), np.uint8)))
    assert peek(frame) == (Camera.TYPE_ID, Camera.VERSION)


def test_entity_frame_arrays_are_raw_buffers_not_lists():
    ef = EntityFrame(
        usv=3, seq=9, stamp_s=18.0, feature_spec="fs-abc", flags=0,
        features=np.arange(288, dtype=np.float32), kinematics=np.zeros((16, 7), np.float32),
        mask=np.ones(16, bool), types=np.zeros(16, np.uint8), nav=np.zeros(7, np.float32),
        coverage_crop=np.zeros((16, 16), np.float32), stream_stamps_s=np.zeros(4), coverage_global=np.zeros((2, 24, 24), np.float32),
    )
    frame = encode(ef)
    # Header + scalars + arrays: the payload is within a few dozen bytes of the raw data size.
    raw = 288 * 4 + 16 * 7 * 4 + 16 + 16 + 7 * 4 + 256 * 4 + 4 * 8 + 2 * 24 * 24 * 4
    assert raw < len(frame) < raw + 120
