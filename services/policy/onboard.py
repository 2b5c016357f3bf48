"""The vessel side of the shore link: beacon and status frames from the vessel's own estimate.

The policy process calls `OnboardReporter.step(...)` once per decision with its entity frame
(whose `nav` is the vessel's noisy estimate, never the sim's truth) and publishes what comes
back. Pure: no I/O, no clock of its own; everything is driven by the frame's sim time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.beacon import (
    BEACON_PERIOD_S,
    BUNDLE_BYTES,
    POS_MAX_M,
    POS_MIN_M,
    SEQ_MOD,
    STATUS_PERIOD_S,
    STATUS_TIME_MAX_S,
    Alarm,
    Beacon,
    BeaconFlag,
    Mode,
    Status,
    encode_beacon,
    encode_status,
)
from protocol.messages import NAV_COLUMNS, ActionFlag, EntityFrame, StreamFlag

_NAV = {name: i for i, name in enumerate(NAV_COLUMNS)}


@dataclass(frozen=True)
class ReporterConfig:
    """Rates and thresholds of the onboard reporter."""

    status_period_s: float = STATUS_PERIOD_S
    """0.1 Hz: the paper's status budget (100 B at 0.1 Hz)."""
    max_catch_up: int = 3
    """Beacons sent at most for one call after a gap: older seconds are gone, not worth the air time."""
    low_energy_frac: float = 0.15
    """Below this remaining fraction the LOW_ENERGY alarm is raised."""
    min_cog_speed: float = 0.1
    """Below this ground speed (m/s) course over ground is noise: send the heading instead."""


@dataclass(frozen=True)
class Outgoing:
    """One frame due now: `kind` is "beacon" or "status"; `stamp_s` the sim time it goes on air."""

    kind: str
    stamp_s: float
    frame: bytes


def mode_from_action_flags(flags: int, has_bundle: bool = True) -> Mode:
    """The status mode that `protocol.messages.ActionFlag` bits of a decision stand for."""
    if not has_bundle:
        return Mode.IDLE
    if flags & ActionFlag.FAILSAFE:
        return Mode.FAILSAFE
    if flags & ActionFlag.RETURNING:
        return Mode.RETURNING
    if flags & ActionFlag.HOLD_COMMANDED:
        return Mode.HOLD
    return Mode.COVERAGE


@dataclass(frozen=True)
class _Estimate:
    t: float
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    nav_ok: bool


class OnboardReporter:
    """Turns a vessel's per-decision estimate into the beacon/status frames due at that sim time.

    Beacons are due at every whole sim second (the v1 layout's sequence number is that second
    mod 256); between decisions the previous estimate is dead-reckoned to each second, so a
    2 s decision step still yields 1 Hz beacons. A status goes out on the first call and then
    every `status_period_s`.
    """

    def __init__(self, usv: int, config: ReporterConfig | None = None) -> None:
        self.usv = int(usv)
        self.config = config or ReporterConfig()
        self._last_beacon_s: float | None = None
        self._next_status_s: float | None = None
        self._prev: _Estimate | None = None
        self._status_seq = 0
        self._vetoes_recent = 0
        self._vetoes_total = 0

    def step(
        self,
        frame: EntityFrame,
        *,
        mode: Mode,
        coverage: float | None,
        bundle: str,
        vetoes: int = 0,
        alarms: int = 0,
    ) -> list[Outgoing]:
        """Frames due at `frame.stamp_s`. `vetoes`: shield vetoes in this decision; `coverage` 0..1."""
        now = float(frame.stamp_s)
        if self._prev is not None and now < self._prev.t:
            self.__init__(self.usv, self.config)  # sim time went back: a new episode starts afresh
        nav = np.asarray(frame.nav, dtype=np.float64)
        nav_ok = not (int(frame.flags) & (StreamFlag.NAV_MISSING | StreamFlag.NAV_STALE)) and bool(np.isfinite(nav).all())
        est = _Estimate(
            t=now,
            x=_num(nav[_NAV["x"]]),
            y=_num(nav[_NAV["y"]]),
            heading=_num(nav[_NAV["heading"]]),
            vx=_num(nav[_NAV["vx"]]),
            vy=_num(nav[_NAV["vy"]]),
            nav_ok=nav_ok,
        )
        self._vetoes_recent += max(0, int(vetoes))
        self._vetoes_total += max(0, int(vetoes))
        energy_frac = _clip01(_num(nav[_NAV["energy"]], math.nan))  # nav already carries the remaining fraction (0..1)
        alarms = Alarm(int(alarms) | (int(frame.flags) & 0xFF))
        if energy_frac is not None and energy_frac < self.config.low_energy_frac:
            alarms |= Alarm.LOW_ENERGY
        if mode == Mode.FAILSAFE:
            alarms |= Alarm.FAILSAFE
        if self._vetoes_recent:
            alarms |= Alarm.SHIELD_ACTIVE

        out: list[Outgoing] = []
        for t_k in self._beacon_times(now):
            base = self._prev if self._prev is not None and self._prev.t <= t_k < now else est
            beacon, clamped = self._beacon(base, t_k, mode, alarms)
            if clamped:
                alarms |= Alarm.POSITION_CLAMPED
            out.append(Outgoing("beacon", t_k, encode_beacon(beacon)))
        self._prev = est

        if self._next_status_s is None or now >= self._next_status_s:
            period = self.config.status_period_s
            self._next_status_s = (math.floor(now / period) + 1) * period
            status = Status(
                usv=self.usv,
                seq=self._status_seq,
                time_s=min(max(0, int(math.floor(now))), STATUS_TIME_MAX_S),
                mode=mode,
                energy_frac=energy_frac,
                coverage=_clip01(coverage),
                vetoes_recent=self._vetoes_recent,
                vetoes_total=self._vetoes_total,
                alarms=alarms,
                bundle=_ascii(bundle),
            )
            out.append(Outgoing("status", now, encode_status(status)))
            self._status_seq = (self._status_seq + 1) % SEQ_MOD
            self._vetoes_recent = 0
        return out

    def _beacon_times(self, now: float) -> list[float]:
        last_k = math.floor(now / BEACON_PERIOD_S)
        if self._last_beacon_s is None:
            first_k = last_k
        else:
            first_k = max(math.floor(self._last_beacon_s / BEACON_PERIOD_S) + 1, last_k - self.config.max_catch_up + 1)
        if last_k < first_k:
            return []
        self._last_beacon_s = last_k * BEACON_PERIOD_S
        return [k * BEACON_PERIOD_S for k in range(first_k, last_k + 1)]

    def _beacon(self, est: _Estimate, t: float, mode: Mode, alarms: Alarm) -> tuple[Beacon, bool]:
        dt = t - est.t
        x, y = est.x + est.vx * dt, est.y + est.vy * dt
        cx, cy = min(max(x, POS_MIN_M), POS_MAX_M), min(max(y, POS_MIN_M), POS_MAX_M)
        clamped = (cx, cy) != (x, y)
        sog = math.hypot(est.vx, est.vy)
        cog = math.atan2(est.vy, est.vx) if sog >= self.config.min_cog_speed else est.heading
        flags = BeaconFlag(0)
        if est.nav_ok and not clamped:
            flags |= BeaconFlag.NAV_OK
        flags |= {Mode.HOLD: BeaconFlag.HOLD, Mode.RETURNING: BeaconFlag.RETURNING, Mode.FAILSAFE: BeaconFlag.FAILSAFE}.get(
            mode, BeaconFlag(0)
        )
        if alarms:
            flags |= BeaconFlag.ALARM
        seq = int(round(t / BEACON_PERIOD_S)) % SEQ_MOD
        return Beacon(usv=self.usv, seq=seq, x=cx, y=cy, heading=est.heading, sog=sog, cog=cog, flags=flags), clamped


def _num(v: float, default: float = 0.0) -> float:
    f = float(v)
    return f if math.isfinite(f) else default


def _clip01(v: float | None) -> float | None:
    if v is None or not math.isfinite(float(v)):
        return None
    return min(max(float(v), 0.0), 1.0)


def _ascii(text: str) -> str:
    clean = "".join(c if 0x20 <= ord(c) < 0x7F else "?" for c in str(text))
    return clean[:BUNDLE_BYTES]
