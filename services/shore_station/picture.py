"""The fleet picture: what the shore knows about each vessel from the frames that got through.

Per vessel: the last fix, a dead-reckoned position with a growing uncertainty circle, a
live / stale / lost state from missed beacons, link statistics counted from sequence gaps,
the last status. Fleet-wide: a coverage grid swept from the beacon trails, and — when the
sim's truth is available — its error against the true coverage and each vessel's position
error. Pure: frames and times come in, views go out.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from protocol.beacon import (
    BEACON_BYTES,
    BEACON_PERIOD_S,
    STATUS_BYTES,
    Beacon,
    BeaconFlag,
    Status,
    decode_beacon,
    decode_status,
    fix_time_s,
)
from protocol.coverage import CELL_M, SWATH_RADIUS_M, CoverageGrid
from protocol.errors import ProtocolError
from protocol.messages import Truth


@dataclass(frozen=True)
class PictureConfig:
    """How the shore judges what it has heard."""

    harbour_w_m: float = 300.0
    """Harbour width (x): the complex scenario's 300 m."""
    harbour_h_m: float = 300.0
    """Harbour height (y)."""
    cell_m: float = CELL_M
    """Coverage cell: the sim's grid (`protocol.coverage`), so shore and truth grids compare cell for cell."""
    swath_radius_m: float = SWATH_RADIUS_M
    """A cell is covered when its centre lies within this of the vessel (`protocol.coverage`)."""
    stale_after_missed: int = 3
    """Missed beacons before a vessel is marked stale: 1-2 losses are routine on a lossy link."""
    lost_after_missed: int = 20
    """Missed beacons before a vessel is marked lost: 20 s without a word."""
    grace_s: float = 0.5
    """Lateness allowed before a beacon counts as missed (latency + jitter + queueing)."""
    fix_radius_m: float = 5.0
    """Uncertainty of a fresh fix: 2 sigma of the complex scenario's 2.5 m GPS noise."""
    max_accel: float = 0.5
    """Bound on acceleration (sim `max_accel`): a hull cannot leave its dead-reckoned line faster."""
    max_speed_og: float = 3.8
    """Bound on speed over ground: 3 m/s top speed plus 0.8 m/s current."""
    dr_horizon_s: float = 10.0
    """Beyond this the straight-line guess is no better than the last fix: stop extrapolating."""
    trail_len: int = 600
    """Fixes kept per vessel for the map trail (10 min at 1 Hz)."""
    trail_gap_s: float = 5.0
    """Consecutive fixes at most this far apart are joined when sweeping coverage."""
    rate_window_s: float = 10.0
    """Window of the received-bytes rate."""
    cap_bps: float = 5000.0
    """Link budget the received rate is compared with."""
    overhead_bytes: int = 28
    """Per-frame bytes on air beyond the payload (as `LinkParams.overhead_bytes`)."""


@dataclass
class LinkCounters:
    """What the shore counted on one vessel's uplink (from its own receipts, not the emulator)."""

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    corrupt: int = 0
    status_received: int = 0


@dataclass
class _Track:
    usv: int
    fix: Beacon | None = None
    fix_s: float = -math.inf
    rx_s: float = -math.inf
    status: Status | None = None
    status_rx_s: float = -math.inf
    counters: LinkCounters = field(default_factory=LinkCounters)
    trail: deque = field(default_factory=deque)
    seen: deque = field(default_factory=deque)
    bytes_window: deque = field(default_factory=deque)


@dataclass(frozen=True)
class VesselView:
    """The shore's view of one vessel at sim time `t_s`."""

    usv: int
    state: str  # "unknown" | "live" | "stale" | "lost"
    t_s: float
    fix_s: float | None
    age_s: float | None
    missed: int
    x: float | None
    y: float | None
    fix_x: float | None
    fix_y: float | None
    heading: float | None
    sog: float | None
    cog: float | None
    radius_m: float | None
    flags: list[str]
    counters: LinkCounters
    rx_bps: float
    cap_bps: float
    status: Status | None
    status_age_s: float | None
    truth_error_m: float | None = None
    truth_inside: bool | None = None
    trail_xy: np.ndarray | None = None


@dataclass(frozen=True)
class CoverageView:
    """Shore-side coverage and, with truth, its error (rates over all cells of the grid)."""

    rate: float
    cells_covered: int
    cells: int
    truth_rate: float | None = None
    truth_rate_reported: float | None = None
    rate_error: float | None = None
    iou: float | None = None
    false_covered: int | None = None
    missed: int | None = None


class FleetPicture:
    """Frames in (`on_frame`, `on_truth`), views out (`vessel`, `vessels`, `coverage`)."""

    def __init__(self, config: PictureConfig | None = None, n_usv: int = 0) -> None:
        self.config = c = config or PictureConfig()
        self._cov = CoverageGrid(c.harbour_w_m, c.harbour_h_m, c.cell_m, c.swath_radius_m)
        self.rows, self.cols = self._cov.shape
        self.grid = np.zeros((self.rows, self.cols), dtype=bool)
        self.covered_at_s = np.full((self.rows, self.cols), np.inf)
        """(rows, cols) sim time each cell was first swept by a beacon that had arrived (inf: not yet); `coverage_at`."""
        self.tracks: dict[int, _Track] = {}
        self.outages: deque[dict] = deque(maxlen=200)
        """Every silence long enough to make a vessel stale, once its next beacon ended it (newest last):
        usv, from_s (the sim time it turned stale), to_s (the beacon that ended it), worst state, beacons missed."""
        self.truth: Truth | None = None
        self.last_error: str | None = None
        for i in range(n_usv):
            self.track(i)

    def track(self, usv: int) -> _Track:
        if usv not in self.tracks:
            self.tracks[usv] = _Track(usv, trail=deque(maxlen=self.config.trail_len), seen=deque(maxlen=64))
        return self.tracks[usv]

    # ---------------------------------------------------------------- input
    def on_frame(self, usv: int, t_rx: float, frame: bytes) -> str:
        """Take one frame received from `usv`'s link at sim time `t_rx`: "beacon", "status" or "corrupt"."""
        tr = self.track(usv)
        tr.bytes_window.append((t_rx, len(frame) + self.config.overhead_bytes))
        try:
            if len(frame) == BEACON_BYTES:
                b = decode_beacon(frame)
                self._check_sender(usv, b.usv, "beacon")
                self._on_beacon(tr, t_rx, b)
                return "beacon"
            if len(frame) == STATUS_BYTES:
                s = decode_status(frame)
                self._check_sender(usv, s.usv, "status")
                tr.status, tr.status_rx_s = s, t_rx
                tr.counters.status_received += 1
                return "status"
            raise ProtocolError(f"frame from usv {usv} is {len(frame)} bytes, need {BEACON_BYTES} or {STATUS_BYTES}")
        except ProtocolError as exc:
            tr.counters.corrupt += 1
            self.last_error = str(exc)
            return "corrupt"

    @staticmethod
    def _check_sender(link_usv: int, frame_usv: int, kind: str) -> None:
        if link_usv != frame_usv:
            raise ProtocolError(f"{kind} on usv {link_usv}'s link says it is from usv {frame_usv}")

    def _on_beacon(self, tr: _Track, t_rx: float, b: Beacon) -> None:
        t_fix = fix_time_s(b.seq, t_rx)
        if t_fix in tr.seen:
            tr.counters.duplicates += 1
            return
        tr.seen.append(t_fix)
        tr.counters.received += 1
        if tr.fix is None:
            self._sweep(None, (b.x, b.y), t_rx)
        elif t_fix > tr.fix_s:
            gap = int(round((t_fix - tr.fix_s) / BEACON_PERIOD_S)) - 1
            tr.counters.lost += max(0, gap)
            self._note_outage(tr, t_rx)
            joined = t_fix - tr.fix_s <= self.config.trail_gap_s
            self._sweep((tr.fix.x, tr.fix.y) if joined else None, (b.x, b.y), t_rx)
        else:
            # A late frame filling a gap already counted lost: it was reordered, not lost.
            tr.counters.lost = max(0, tr.counters.lost - 1)
            tr.counters.reordered += 1
            self._sweep(None, (b.x, b.y), t_rx)
            return
        tr.fix, tr.fix_s, tr.rx_s = b, t_fix, t_rx
        tr.trail.append((t_fix, b.x, b.y))

    def _note_outage(self, tr: _Track, t_rx: float) -> None:
        """The silence a beacon arriving at `t_rx` ends, when it was long enough to make the vessel stale (as `vessel` judges)."""
        c = self.config
        missed = max(0, int(math.floor((t_rx - tr.fix_s - c.grace_s) / BEACON_PERIOD_S)))
        if missed < c.stale_after_missed:
            return
        worst = "lost" if missed >= c.lost_after_missed else "stale"
        start = tr.fix_s + c.grace_s + c.stale_after_missed * BEACON_PERIOD_S
        self.outages.append({"usv": tr.usv, "from_s": round(start, 3), "to_s": round(t_rx, 3), "worst": worst, "missed": missed})

    def on_truth(self, truth: Truth) -> None:
        self.truth = truth

    def _sweep(self, a: tuple[float, float] | None, b: tuple[float, float], t_rx: float) -> None:
        c = self.config
        if a is None:
            points = [b]
        else:
            n = max(1, int(math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / (c.cell_m / 2))))
            points = [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(n + 1)]
        for px, py in points:
            rows, cols, covered = self._cov.disc(px, py)
            self.grid[rows, cols] |= covered
            at = self.covered_at_s[rows, cols]
            at[covered] = np.minimum(at[covered], t_rx)

    # ---------------------------------------------------------------- output
    def vessel(self, usv: int, t_s: float, with_trail: bool = False) -> VesselView:
        """The view of one vessel at sim time `t_s` (KeyError if never heard of)."""
        c = self.config
        tr = self.tracks[usv]
        while tr.bytes_window and tr.bytes_window[0][0] < t_s - c.rate_window_s:
            tr.bytes_window.popleft()
        rx_bps = 8.0 * sum(n for _, n in tr.bytes_window) / c.rate_window_s
        status_age = None if tr.status is None else max(0.0, t_s - tr.status_rx_s)
        if tr.fix is None:
            return VesselView(
                usv=usv, state="unknown", t_s=t_s, fix_s=None, age_s=None, missed=0, x=None, y=None, fix_x=None,
                fix_y=None, heading=None, sog=None, cog=None, radius_m=None, flags=[], counters=tr.counters,
                rx_bps=rx_bps, cap_bps=c.cap_bps, status=tr.status, status_age_s=status_age,
            )  # fmt: skip
        b = tr.fix
        age = max(0.0, t_s - tr.fix_s)
        missed = max(0, int(math.floor((age - c.grace_s) / BEACON_PERIOD_S)))
        state = "lost" if missed >= c.lost_after_missed else "stale" if missed >= c.stale_after_missed else "live"
        x, y, radius = self._dead_reckon(b, age)
        truth_err = truth_inside = None
        if self.truth is not None and usv < len(self.truth.usv):
            tx, ty = float(self.truth.usv[usv, 0]), float(self.truth.usv[usv, 1])
            ex, ey, er = self._dead_reckon(b, max(0.0, float(self.truth.stamp_s) - tr.fix_s))
            truth_err = math.hypot(ex - tx, ey - ty)
            truth_inside = truth_err <= er
        trail = np.array([(p[1], p[2]) for p in tr.trail], dtype=np.float32).reshape(-1, 2) if with_trail else None
        return VesselView(
            usv=usv, state=state, t_s=t_s, fix_s=tr.fix_s, age_s=age, missed=missed, x=x, y=y, fix_x=b.x, fix_y=b.y,
            heading=b.heading, sog=b.sog, cog=b.cog, radius_m=radius,
            flags=[f.name for f in BeaconFlag if f in b.flags and f.name], counters=tr.counters, rx_bps=rx_bps,
            cap_bps=c.cap_bps, status=tr.status, status_age_s=status_age, truth_error_m=truth_err,
            truth_inside=truth_inside, trail_xy=trail,
        )  # fmt: skip

    def _dead_reckon(self, b: Beacon, age: float) -> tuple[float, float, float]:
        c = self.config
        h = min(age, c.dr_horizon_s)
        x = b.x + b.sog * math.cos(b.cog) * h
        y = b.y + b.sog * math.sin(b.cog) * h
        radius = c.fix_radius_m + min(0.5 * c.max_accel * age * age, c.max_speed_og * age + b.sog * h)
        return x, y, radius

    def vessels(self, t_s: float, with_trail: bool = False) -> list[VesselView]:
        return [self.vessel(u, t_s, with_trail) for u in sorted(self.tracks)]

    def coverage_at(self, t_s: float) -> int:
        """Cells covered by the beacons that had arrived by sim time `t_s`: the shore's estimate as of then.

        Depends only on which beacons arrived when, not on when the station got round to them, so a
        replay of the same frames gives the same number for every step (docs/replay.md)."""
        return int((self.covered_at_s <= t_s).sum())

    def coverage(self) -> CoverageView:
        covered = int(self.grid.sum())
        view = CoverageView(rate=covered / self.grid.size, cells_covered=covered, cells=int(self.grid.size))
        if self.truth is None:
            return view
        truth = np.asarray(self.truth.coverage) > 0
        if truth.shape != self.grid.shape:
            return view
        inter = int((truth & self.grid).sum())
        union = int((truth | self.grid).sum())
        truth_rate = float(truth.mean())
        return CoverageView(
            rate=view.rate,
            cells_covered=covered,
            cells=view.cells,
            truth_rate=truth_rate,
            truth_rate_reported=float(self.truth.coverage_rate),
            rate_error=view.rate - truth_rate,
            iou=inter / union if union else 1.0,
            false_covered=int((self.grid & ~truth).sum()),
            missed=int((truth & ~self.grid).sum()),
        )
