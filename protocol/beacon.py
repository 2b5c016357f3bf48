"""Bit layouts of the two frames a vessel sends over the thin shore link (docs/architecture.md §7).

- **beacon** v1: 10 bytes, 1 Hz — where the vessel believes it is and where it is going.
- **status** v1: 42 bytes, 0.1 Hz — mode, energy, coverage, policy bundle, vetoes, alarms.

Both are big-endian bit fields, most significant bit first, version in the top bits of byte 0
so a receiver can tell a layout it does not read before it looks at anything else. Every
width and resolution is justified in `docs/protocol.md` (section "Beacon and status"). Decoders raise `ProtocolError` on a
short, long, corrupt or wrong-version frame and on any field outside its declared range.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from protocol.errors import ProtocolError

BEACON_VERSION = 1
STATUS_VERSION = 1
BEACON_BYTES = 10
STATUS_BYTES = 42
BEACON_PERIOD_S = 1.0
"""Fixed by the v1 layout: the beacon sequence number is the whole sim second of the fix."""
STATUS_PERIOD_S = 10.0

MAX_USV = 128  # 7-bit vessel id
SEQ_MOD = 256  # 8-bit beacon sequence = floor(fix time) mod 256

POS_RES_M = 0.5
POS_OFFSET_M = -256.0
POS_BITS = 13
POS_MIN_M = POS_OFFSET_M
POS_MAX_M = POS_OFFSET_M + ((1 << POS_BITS) - 1) * POS_RES_M  # 3839.5 m
ANGLE_BITS = 8
ANGLE_RES_RAD = 2 * math.pi / (1 << ANGLE_BITS)  # 1.406 deg
SOG_RES_MS = 0.1
SOG_BITS = 6
SOG_MAX_MS = ((1 << SOG_BITS) - 1) * SOG_RES_MS  # 6.3 m/s, saturating

CRC10_POLY = 0x233  # CRC-10/ATM: (x+1)(x^9+x^4+1) -> every odd-weight error and every burst <= 10 bits
STATUS_TIME_BITS = 22
STATUS_TIME_MAX_S = (1 << STATUS_TIME_BITS) - 1  # 48.5 days of sim time
FRAC_UNKNOWN = 1023  # energy / coverage code meaning "not known"
BUNDLE_BYTES = 24


class BeaconFlag(IntFlag):
    """Five flag bits of a beacon: what an operator must see even if every status is lost."""

    NAV_OK = 1 << 0  # the position comes from a current nav fix (clear: stale, missing or clamped)
    HOLD = 1 << 1  # holding station on shore's command
    RETURNING = 1 << 2  # returning to its start slot
    FAILSAFE = 1 << 3  # the policy process fell back to holding (missing streams, bad bundle)
    ALARM = 1 << 4  # at least one alarm bit is set (details in the next status)


class Mode(IntEnum):
    """What the vessel is doing (status `mode`, 4 bits; 6..15 reserved)."""

    UNKNOWN = 0
    COVERAGE = 1  # the learned policy is driving
    HOLD = 2  # holding on shore's command
    RETURNING = 3  # returning to start on shore's command
    FAILSAFE = 4  # holding because the policy cannot decide
    IDLE = 5  # no policy bundle loaded


class Alarm(IntFlag):
    """Status alarm bits (16). Bits 0-7 equal `protocol.messages.StreamFlag` so frame flags map 1:1."""

    NAV_MISSING = 1 << 0
    CAMERA_MISSING = 1 << 1
    SONAR_MISSING = 1 << 2
    RADAR_MISSING = 1 << 3
    NAV_STALE = 1 << 4
    CAMERA_STALE = 1 << 5
    SONAR_STALE = 1 << 6
    RADAR_STALE = 1 << 7
    POSITION_CLAMPED = 1 << 8  # estimate outside the beacon's position range
    LOW_ENERGY = 1 << 9
    FEATURE_SPEC_MISMATCH = 1 << 10
    FAILSAFE = 1 << 11
    SHIELD_ACTIVE = 1 << 12  # the safety shield vetoed an action since the last status


ALARM_MASK = (1 << 13) - 1


# ----------------------------------------------------------------------------- bit packing


class _Writer:
    def __init__(self) -> None:
        self.value = 0
        self.nbits = 0

    def put(self, value: int, bits: int) -> None:
        assert 0 <= value < (1 << bits), (value, bits)
        self.value = (self.value << bits) | value
        self.nbits += bits


class _Reader:
    def __init__(self, value: int, nbits: int) -> None:
        self.value = value
        self.left = nbits

    def get(self, bits: int) -> int:
        self.left -= bits
        return (self.value >> self.left) & ((1 << bits) - 1)


def crc10(value: int, nbits: int) -> int:
    """CRC-10/ATM (poly 0x233, init 0) of the `nbits` low bits of `value`, MSB first."""
    reg = 0
    for i in range(nbits - 1, -1, -1):
        feedback = ((value >> i) & 1) ^ (reg >> 9)
        reg = (reg << 1) & 0x3FF
        if feedback:
            reg ^= CRC10_POLY
    return reg


def _need_bytes(frame: bytes | bytearray | memoryview, name: str, size: int) -> bytes:
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise ProtocolError(f"{name} frame must be bytes, got {type(frame).__name__}")
    raw = bytes(frame)
    if len(raw) != size:
        raise ProtocolError(f"{name} frame is {len(raw)} bytes, need {size}")
    return raw


def _quantise_angle(rad: float) -> int:
    return int(round((rad % (2 * math.pi)) / ANGLE_RES_RAD)) % (1 << ANGLE_BITS)


def _wrap_pi(rad: float) -> float:
    return (rad + math.pi) % (2 * math.pi) - math.pi


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ProtocolError(f"{name} is {v}, must be finite")
    return v


# ----------------------------------------------------------------------------- beacon


@dataclass(frozen=True)
class Beacon:
    """One position report. `seq` = whole sim second of the fix mod 256; angles rad CCW from east."""

    usv: int
    seq: int
    x: float
    y: float
    heading: float
    sog: float
    cog: float
    flags: BeaconFlag = BeaconFlag(0)


def encode_beacon(b: Beacon) -> bytes:
    """Pack a beacon into 10 bytes; raises ProtocolError if a field does not fit the v1 layout."""
    if not 0 <= int(b.usv) < MAX_USV:
        raise ProtocolError(f"beacon v1 carries usv 0..{MAX_USV - 1}, got {b.usv}")
    if not 0 <= int(b.seq) < SEQ_MOD:
        raise ProtocolError(f"beacon seq must be in 0..{SEQ_MOD - 1}, got {b.seq}")
    codes = []
    for name in ("x", "y"):
        v = _finite(f"beacon {name}", getattr(b, name))
        if not POS_MIN_M <= v <= POS_MAX_M:
            raise ProtocolError(f"beacon {name}={v:.1f} m is outside the v1 range [{POS_MIN_M}, {POS_MAX_M}] m")
        codes.append(int(round((v - POS_OFFSET_M) / POS_RES_M)))
    sog = _finite("beacon sog", b.sog)
    if sog < 0:
        raise ProtocolError(f"beacon sog must be >= 0, got {sog}")
    if int(b.flags) >> 5:
        raise ProtocolError(f"beacon flags {int(b.flags):#x} use more than 5 bits")
    w = _Writer()
    w.put(BEACON_VERSION, 2)
    w.put(int(b.usv), 7)
    w.put(int(b.seq), 8)
    w.put(codes[0], POS_BITS)
    w.put(codes[1], POS_BITS)
    w.put(_quantise_angle(_finite("beacon heading", b.heading)), ANGLE_BITS)
    w.put(min(int(round(sog / SOG_RES_MS)), (1 << SOG_BITS) - 1), SOG_BITS)
    w.put(_quantise_angle(_finite("beacon cog", b.cog)), ANGLE_BITS)
    w.put(int(b.flags), 5)
    payload, nbits = w.value, w.nbits
    w.put(crc10(payload, nbits), 10)
    assert w.nbits == 8 * BEACON_BYTES
    return w.value.to_bytes(BEACON_BYTES, "big")


def decode_beacon(frame: bytes | bytearray | memoryview) -> Beacon:
    """Unpack a 10-byte beacon; raises ProtocolError on a short, corrupt or wrong-version frame."""
    raw = _need_bytes(frame, "beacon", BEACON_BYTES)
    value = int.from_bytes(raw, "big")
    version = value >> 78
    if version != BEACON_VERSION:
        hint = " (version 0 is never sent: blank or zeroed frame)" if version == 0 else ""
        raise ProtocolError(f"beacon frame is version {version}, this build reads version {BEACON_VERSION}{hint}")
    if crc10(value >> 10, 70) != value & 0x3FF:
        raise ProtocolError("beacon v1 frame fails its CRC-10 check (corrupt)")
    r = _Reader(value, 80)
    r.get(2)
    usv, seq = r.get(7), r.get(8)
    x = POS_OFFSET_M + r.get(POS_BITS) * POS_RES_M
    y = POS_OFFSET_M + r.get(POS_BITS) * POS_RES_M
    heading = _wrap_pi(r.get(ANGLE_BITS) * ANGLE_RES_RAD)
    sog = r.get(SOG_BITS) * SOG_RES_MS
    cog = _wrap_pi(r.get(ANGLE_BITS) * ANGLE_RES_RAD)
    flags = BeaconFlag(r.get(5))
    return Beacon(usv=usv, seq=seq, x=x, y=y, heading=heading, sog=sog, cog=cog, flags=flags)


# ----------------------------------------------------------------------------- status


@dataclass(frozen=True)
class Status:
    """Slow housekeeping report. Fractions are 0..1 or None (unknown); `time_s` whole sim seconds."""

    usv: int
    seq: int
    time_s: int
    mode: Mode
    energy_frac: float | None
    coverage: float | None
    vetoes_recent: int
    vetoes_total: int
    alarms: Alarm
    bundle: str


def _frac_code(name: str, v: float | None) -> int:
    if v is None:
        return FRAC_UNKNOWN
    f = _finite(f"status {name}", v)
    if not 0.0 <= f <= 1.0:
        raise ProtocolError(f"status {name}={f} must be in [0, 1] or None")
    return int(round(f * 1000))


def encode_status(s: Status) -> bytes:
    """Pack a status into 42 bytes; raises ProtocolError if a field does not fit the v1 layout."""
    if not 0 <= int(s.usv) < MAX_USV:
        raise ProtocolError(f"status v1 carries usv 0..{MAX_USV - 1}, got {s.usv}")
    if not 0 <= int(s.seq) < SEQ_MOD:
        raise ProtocolError(f"status seq must be in 0..{SEQ_MOD - 1}, got {s.seq}")
    if not 0 <= int(s.time_s) <= STATUS_TIME_MAX_S:
        raise ProtocolError(f"status time_s must be in 0..{STATUS_TIME_MAX_S}, got {s.time_s}")
    if int(s.mode) not in Mode._value2member_map_:
        raise ProtocolError(f"status mode {s.mode} is not a Mode")
    if int(s.alarms) & ~ALARM_MASK or int(s.alarms) < 0:
        raise ProtocolError(f"status alarms {int(s.alarms):#x} set undefined bits")
    bundle = str(s.bundle).encode("ascii", errors="replace")
    if len(bundle) > BUNDLE_BYTES or any(not 0x20 <= c < 0x7F for c in bundle):
        raise ProtocolError(f"status bundle {s.bundle!r} must be <= {BUNDLE_BYTES} printable ASCII characters")
    w = _Writer()
    w.put(STATUS_VERSION, 4)
    w.put(int(s.usv), 7)
    w.put(int(s.seq), 8)
    w.put(int(s.time_s), STATUS_TIME_BITS)
    w.put(int(s.mode), 4)
    w.put(_frac_code("energy_frac", s.energy_frac), 10)
    w.put(_frac_code("coverage", s.coverage), 10)
    w.put(max(0, min(int(s.vetoes_recent), 255)), 8)
    w.put(max(0, min(int(s.vetoes_total), 65535)), 16)
    w.put(int(s.alarms), 16)
    w.put(0, 7)  # pad to a byte boundary (must be zero)
    w.put(int.from_bytes(bundle.ljust(BUNDLE_BYTES, b"\0"), "big"), 8 * BUNDLE_BYTES)
    assert w.nbits == 8 * (STATUS_BYTES - 4)
    body = w.value.to_bytes(STATUS_BYTES - 4, "big")
    return body + zlib.crc32(body).to_bytes(4, "big")


def decode_status(frame: bytes | bytearray | memoryview) -> Status:
    """Unpack a 42-byte status; raises ProtocolError on a short, corrupt or wrong-version frame."""
    raw = _need_bytes(frame, "status", STATUS_BYTES)
    version = raw[0] >> 4
    if version != STATUS_VERSION:
        hint = " (version 0 is never sent: blank or zeroed frame)" if version == 0 else ""
        raise ProtocolError(f"status frame is version {version}, this build reads version {STATUS_VERSION}{hint}")
    body, crc = raw[:-4], int.from_bytes(raw[-4:], "big")
    if zlib.crc32(body) != crc:
        raise ProtocolError("status v1 frame fails its CRC-32 check (corrupt)")
    r = _Reader(int.from_bytes(body, "big"), 8 * len(body))
    r.get(4)
    usv, seq, time_s = r.get(7), r.get(8), r.get(STATUS_TIME_BITS)
    mode_code = r.get(4)
    energy_code, coverage_code = r.get(10), r.get(10)
    vetoes_recent, vetoes_total, alarms, pad = r.get(8), r.get(16), r.get(16), r.get(7)
    bundle_raw = r.get(8 * BUNDLE_BYTES).to_bytes(BUNDLE_BYTES, "big")
    if mode_code not in Mode._value2member_map_:
        raise ProtocolError(f"status v1 frame from usv {usv} has undefined mode {mode_code}")
    for name, code in (("energy", energy_code), ("coverage", coverage_code)):
        if code > 1000 and code != FRAC_UNKNOWN:
            raise ProtocolError(f"status v1 frame from usv {usv} has {name} code {code} (> 1000, not 'unknown')")
    if alarms & ~ALARM_MASK:
        raise ProtocolError(f"status v1 frame from usv {usv} sets undefined alarm bits {alarms & ~ALARM_MASK:#x}")
    if pad:
        raise ProtocolError(f"status v1 frame from usv {usv} has non-zero padding")
    bundle = bundle_raw.rstrip(b"\0")
    if b"\0" in bundle or any(not 0x20 <= c < 0x7F for c in bundle):
        raise ProtocolError(f"status v1 frame from usv {usv} has a bundle id that is not printable ASCII")
    return Status(
        usv=usv,
        seq=seq,
        time_s=time_s,
        mode=Mode(mode_code),
        energy_frac=None if energy_code == FRAC_UNKNOWN else energy_code / 1000,
        coverage=None if coverage_code == FRAC_UNKNOWN else coverage_code / 1000,
        vetoes_recent=vetoes_recent,
        vetoes_total=vetoes_total,
        alarms=Alarm(alarms),
        bundle=bundle.decode("ascii"),
    )


def decode_any(frame: bytes | bytearray | memoryview) -> Beacon | Status:
    """A beacon or a status, told apart by length; raises ProtocolError on anything else."""
    n = len(frame) if isinstance(frame, bytes | bytearray | memoryview) else -1
    if n == BEACON_BYTES:
        return decode_beacon(frame)
    if n == STATUS_BYTES:
        return decode_status(frame)
    raise ProtocolError(f"shore-link frame is {n} bytes, need {BEACON_BYTES} (beacon) or {STATUS_BYTES} (status)")


def fix_time_s(seq: int, receive_time_s: float) -> float:
    """Sim second of a beacon's fix: the latest whole second <= receive time that matches `seq`.

    Exact while the frame spent under 256 s between fix and receipt (latency plus queueing).
    """
    now = math.floor(receive_time_s)
    return float(now - ((now - int(seq)) % SEQ_MOD))


_STAMP = struct.Struct("<d")


def stamp_attachment(stamp_s: float) -> bytes:
    """Zenoh attachment carrying the sim time a frame goes on air (f64 LE).

    Emulation metadata, not radio payload: the link emulator sits at the shore, so it needs to
    know when the vessel would have keyed the radio. Publish with
    `session.put(keys.beacon(i), out.frame, attachment=stamp_attachment(out.stamp_s))`.
    """
    return _STAMP.pack(float(stamp_s))


def parse_stamp_attachment(raw: bytes | None) -> float | None:
    """Inverse of `stamp_attachment`; None when absent or malformed (the shore then uses its clock)."""
    if raw is None or len(raw) != _STAMP.size:
        return None
    (v,) = _STAMP.unpack(raw)
    return v if math.isfinite(v) else None
