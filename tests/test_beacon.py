"""Beacon and status bit layouts: sizes, round trip within resolution, corruption rejected, fuzz."""

from __future__ import annotations

import itertools
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.beacon import (
    ANGLE_RES_RAD,
    BEACON_BYTES,
    POS_MAX_M,
    POS_MIN_M,
    POS_RES_M,
    SOG_MAX_MS,
    SOG_RES_MS,
    STATUS_BYTES,
    STATUS_TIME_MAX_S,
    Alarm,
    Beacon,
    BeaconFlag,
    Mode,
    Status,
    crc10,
    decode_any,
    decode_beacon,
    decode_status,
    encode_beacon,
    encode_status,
    fix_time_s,
)
from protocol.errors import ProtocolError

finite = dict(allow_nan=False, allow_infinity=False)
beacons = st.builds(
    Beacon,
    usv=st.integers(0, 127),
    seq=st.integers(0, 255),
    x=st.floats(POS_MIN_M, POS_MAX_M, **finite),
    y=st.floats(POS_MIN_M, POS_MAX_M, **finite),
    heading=st.floats(-10, 10, **finite),
    sog=st.floats(0, 10, **finite),
    cog=st.floats(-10, 10, **finite),
    flags=st.integers(0, 31).map(BeaconFlag),
)
fracs = st.one_of(st.none(), st.floats(0, 1, **finite))
statuses = st.builds(
    Status,
    usv=st.integers(0, 127),
    seq=st.integers(0, 255),
    time_s=st.integers(0, STATUS_TIME_MAX_S),
    mode=st.sampled_from(list(Mode)),
    energy_frac=fracs,
    coverage=fracs,
    vetoes_recent=st.integers(0, 255),
    vetoes_total=st.integers(0, 65535),
    alarms=st.integers(0, (1 << 13) - 1).map(Alarm),
    bundle=st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=24),
)


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@given(beacons)
def test_beacon_round_trips_within_resolution(b):
    frame = encode_beacon(b)
    assert len(frame) == BEACON_BYTES == 10
    d = decode_beacon(frame)
    assert (d.usv, d.seq, d.flags) == (b.usv, b.seq, b.flags)
    assert abs(d.x - b.x) <= POS_RES_M / 2 + 1e-9 and abs(d.y - b.y) <= POS_RES_M / 2 + 1e-9
    assert _angle_diff(d.heading, b.heading) <= ANGLE_RES_RAD / 2 + 1e-9
    assert _angle_diff(d.cog, b.cog) <= ANGLE_RES_RAD / 2 + 1e-9
    assert abs(d.sog - min(b.sog, SOG_MAX_MS)) <= SOG_RES_MS / 2 + 1e-9


@given(statuses)
def test_status_round_trips_within_resolution(s):
    frame = encode_status(s)
    assert len(frame) == STATUS_BYTES <= 100
    d = decode_status(frame)
    assert (d.usv, d.seq, d.time_s, d.mode, d.alarms, d.bundle) == (s.usv, s.seq, s.time_s, s.mode, s.alarms, s.bundle)
    assert (d.vetoes_recent, d.vetoes_total) == (s.vetoes_recent, s.vetoes_total)
    for got, want in ((d.energy_frac, s.energy_frac), (d.coverage, s.coverage)):
        assert (got is None) == (want is None)
        if want is not None:
            assert abs(got - want) <= 0.0005 + 1e-9


@settings(max_examples=50)
@given(beacons, st.data())
def test_every_single_bit_flip_of_a_beacon_is_rejected(b, data):
    frame = encode_beacon(b)
    for bit in range(8 * BEACON_BYTES):
        bad = bytearray(frame)
        bad[bit // 8] ^= 0x80 >> (bit % 8)
        with pytest.raises(ProtocolError):
            decode_beacon(bytes(bad))


def test_every_double_and_triple_bit_flip_of_a_beacon_is_rejected():
    # CRC-10/ATM = (x+1)(x^9+x^4+1): odd-weight errors always caught; two flips within 511 bits too.
    frame = int.from_bytes(encode_beacon(Beacon(3, 17, 120.5, 88.0, 1.0, 2.4, 1.1, BeaconFlag.NAV_OK)), "big")
    for k in (2, 3):
        for bits in itertools.combinations(range(80), k):
            bad = frame
            for bit in bits:
                bad ^= 1 << bit
            with pytest.raises(ProtocolError):
                decode_beacon(bad.to_bytes(10, "big"))


CRC10_ATM_CHECK = 0x199
"""CRC-10/ATM of ASCII "123456789", from the CRC catalogue (width 10, poly 0x233, init 0, unreflected, xorout 0)."""


def _crc10_by_division(payload: int, nbits: int) -> int:
    """Remainder of payload(x) * x^10 divided by x^10+x^9+x^5+x^4+x+1 over GF(2): long division, not a register."""
    rem = payload << 10
    for i in range(nbits + 9, 9, -1):
        if rem >> i & 1:
            rem ^= 0x633 << (i - 10)
    return rem


def _accepted(frame: bytes) -> bool:
    try:
        decode_beacon(frame)
    except ProtocolError:
        return False
    return True


def test_crc10_gives_the_catalogue_check_value_of_crc10_atm():
    check = int.from_bytes(b"123456789", "big")
    assert _crc10_by_division(check, 72) == CRC10_ATM_CHECK
    assert crc10(check, 72) == CRC10_ATM_CHECK


@given(st.integers(0, (1 << 70) - 1))
def test_crc10_equals_polynomial_long_division(payload):
    assert crc10(payload, 70) == _crc10_by_division(payload, 70)


@given(beacons)
def test_a_beacon_is_version_1_and_ends_in_the_crc10_of_its_first_70_bits(b):
    value = int.from_bytes(encode_beacon(b), "big")
    assert value >> 78 == 1
    assert value & 0x3FF == _crc10_by_division(value >> 10, 70)


def test_of_all_1024_check_fields_only_the_crc10_is_accepted():
    payload = int.from_bytes(encode_beacon(Beacon(3, 17, 120.5, 88.0, 1.0, 2.4, 1.1, BeaconFlag.NAV_OK)), "big") >> 10
    accepted = [c for c in range(1 << 10) if _accepted(((payload << 10) | c).to_bytes(BEACON_BYTES, "big"))]
    assert accepted == [_crc10_by_division(payload, 70)]


def test_a_random_frame_is_accepted_exactly_when_its_version_and_crc10_hold():
    rng = random.Random(0)
    accepted = 0
    for i in range(4000):
        value = rng.getrandbits(80)
        if i % 2:  # half get version 1 and a correct check field, so both answers are exercised
            payload = (1 << 68) | rng.getrandbits(68)
            value = (payload << 10) | _crc10_by_division(payload, 70)
        want = value >> 78 == 1 and value & 0x3FF == _crc10_by_division(value >> 10, 70)
        assert _accepted(value.to_bytes(BEACON_BYTES, "big")) == want, f"frame {value:#022x}"
        accepted += want
    assert 2000 <= accepted < 2000 + 8  # the random half pass only by a 1-in-4096 chance


@settings(max_examples=30)
@given(statuses)
def test_every_single_bit_flip_of_a_status_is_rejected(s):
    frame = encode_status(s)
    for bit in range(8 * STATUS_BYTES):
        bad = bytearray(frame)
        bad[bit // 8] ^= 0x80 >> (bit % 8)
        with pytest.raises(ProtocolError):
            decode_status(bytes(bad))


@given(st.binary(max_size=64))
def test_fuzzed_frames_raise_only_protocol_error(raw):
    for decoder in (decode_beacon, decode_status, decode_any):
        try:
            decoder(raw)
        except ProtocolError:
            pass


def test_short_frame_error_says_how_long():
    with pytest.raises(ProtocolError, match="beacon frame is 9 bytes, need 10"):
        decode_beacon(encode_beacon(Beacon(1, 2, 3.0, 4.0, 0.0, 0.0, 0.0))[:9])
    with pytest.raises(ProtocolError, match="status frame is 41 bytes, need 42"):
        decode_status(encode_status(Status(1, 2, 3, Mode.HOLD, 0.5, 0.2, 0, 0, Alarm(0), "ggt-v1"))[:-1])


def test_wrong_version_is_refused_by_name():
    frame = bytearray(encode_beacon(Beacon(1, 2, 3.0, 4.0, 0.0, 0.0, 0.0)))
    frame[0] = (frame[0] & 0x3F) | (2 << 6)
    with pytest.raises(ProtocolError, match="version 2, this build reads version 1"):
        decode_beacon(bytes(frame))
    with pytest.raises(ProtocolError, match="version 0"):
        decode_beacon(bytes(10))
    with pytest.raises(ProtocolError, match="version 0"):
        decode_status(bytes(42))


def test_values_outside_the_layout_are_refused_on_encode():
    with pytest.raises(ProtocolError, match="usv 0..127"):
        encode_beacon(Beacon(128, 0, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ProtocolError, match="outside the v1 range"):
        encode_beacon(Beacon(1, 0, 5000.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ProtocolError, match="finite"):
        encode_beacon(Beacon(1, 0, math.nan, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ProtocolError, match="printable ASCII"):
        encode_status(Status(1, 2, 3, Mode.HOLD, 0.5, 0.2, 0, 0, Alarm(0), "x" * 25))


def test_fix_time_recovers_the_second_from_the_sequence_number():
    assert fix_time_s(44, 300.2) == 300.0
    assert fix_time_s(43, 300.2) == 299.0
    assert fix_time_s(45, 300.2) == 45.0  # 45 is in the future mod 256 -> 256 s earlier
    assert fix_time_s(255, 256.1) == 255.0
