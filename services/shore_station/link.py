"""Emulated radio link between each vessel and the shore (docs/architecture.md §7). Pure, seeded, sim-clocked.

One `Link` is one direction. A frame handed in at sim time t waits in a byte-bounded queue,
is serialised at the bandwidth cap, then meets the channel — scheduled outages, a
Gilbert–Elliott burst-loss chain, independent loss, bit corruption, duplication, an extra
reordering delay — and arrives after latency plus jitter. All randomness comes from one
generator per direction, and parameter changes are scheduled at sim times and applied in
time order with the transmissions, so the same inputs give the same deliveries, bit for bit.

Over the cap the queue drops the **oldest** waiting frame: a position report loses value
as it ages, so under congestion the freshest beacon (or the operator's latest command) is
the one worth the air time, and the queue delay stays bounded by `queue_bytes / bandwidth`.
"""

from __future__ import annotations

import bisect
import dataclasses
import heapq
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.faults import Fault, FaultFileError


@dataclass(frozen=True)
class LinkParams:
    """Settings of one link direction. Rates are probabilities per frame."""

    bandwidth_bps: float = 5000.0
    """5 kbit/s: the paper's per-vessel budget (LTE primary, VHF/satellite backup)."""
    overhead_bytes: int = 28
    """Per-frame bytes on air beyond the payload: IPv4 (20) + UDP (8), the least an IP bearer adds."""
    queue_bytes: int = 1250
    """Waiting-room of the modem: 2 s at 5 kbit/s, so congestion adds at most 2 s of delay."""
    latency_s: float = 0.15
    """One-way latency of a loaded LTE bearer."""
    jitter_s: float = 0.05
    """Std-dev of the per-frame latency (normal, truncated at zero total delay)."""
    loss: float = 0.0
    """Independent loss probability in the Gilbert–Elliott good state."""
    ge_p_good_bad: float = 0.0
    """Gilbert–Elliott: probability per frame of entering the bad (fading) state; 0 = off."""
    ge_p_bad_good: float = 0.25
    """Gilbert–Elliott: probability per frame of leaving the bad state (mean burst 1/p frames)."""
    ge_loss_bad: float = 1.0
    """Loss probability in the bad state."""
    corrupt: float = 0.0
    """Probability a delivered frame has 1-3 bits flipped (the receiver's CRC must catch it)."""
    duplicate: float = 0.0
    """Probability a frame is delivered twice (independent delays)."""
    reorder: float = 0.0
    """Probability a frame is held back by `reorder_delay_s` (arrives after later frames)."""
    reorder_delay_s: float = 1.5
    """Extra delay of a held-back frame: longer than the 1 s beacon period, so it really reorders."""
    up: bool = True
    """False: the link is cut (every frame on air is lost) until set up again."""

    def validate(self) -> LinkParams:
        """Raise ValueError naming the bad field; return self."""
        if not (math.isfinite(self.bandwidth_bps) and self.bandwidth_bps > 0):
            raise ValueError(f"bandwidth_bps={self.bandwidth_bps} must be a positive number (cut the link with up=false)")
        for name in ("overhead_bytes", "queue_bytes"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 3600):
                raise ValueError(f"{name}={v} must be in [0, 3600] s")
        for name in ("loss", "ge_p_good_bad", "ge_p_bad_good", "ge_loss_bad", "corrupt", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise ValueError(f"{name}={v} must be a probability in [0, 1]")
        return self

    def replace(self, **changes: Any) -> LinkParams:
        known = {f.name for f in dataclasses.fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise ValueError(f"unknown link parameter(s) {sorted(unknown)}; valid: {sorted(known)}")
        return dataclasses.replace(self, **changes).validate()


@dataclass(frozen=True)
class Delivery:
    """A frame leaving the link: sent at `sent_s`, arriving at `arrive_s` (sim seconds)."""

    arrive_s: float
    sent_s: float
    frame: bytes


@dataclass
class LinkStats:
    """Counters of one direction since it was made."""

    offered: int = 0
    on_air: int = 0
    delivered: int = 0
    dropped_queue: int = 0
    lost_outage: int = 0
    lost_random: int = 0
    lost_burst: int = 0
    corrupted: int = 0
    duplicated: int = 0
    reordered: int = 0
    bytes_on_air: int = 0

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


@dataclass(order=True)
class _Change:
    at_s: float
    order: int
    changes: dict = field(compare=False)
    restore: bool = field(compare=False, default=False)


class Link:
    """One direction of one vessel's radio link."""

    def __init__(self, params: LinkParams | None = None, seed: int | np.random.SeedSequence = 0) -> None:
        self.base = (params or LinkParams()).validate()
        self.params = self.base
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.stats = LinkStats()
        self.now_s = -math.inf
        self._queue: deque[tuple[float, bytes, int]] = deque()
        self._queued_bytes = 0
        self._busy_until = -math.inf
        self._in_flight: list[tuple[float, int, float, bytes]] = []
        self._order = 0
        self._bad = False
        self._changes: list[_Change] = []
        self._outages: list[tuple[float, float]] = []

    # ---------------------------------------------------------------- faults
    def schedule(self, at_s: float, restore: bool = False, **changes: Any) -> None:
        """Change parameters at sim time `at_s` (validated now); `restore` first resets to the base."""
        (self.base if restore else self.params).replace(**changes)
        self._order += 1
        bisect.insort(self._changes, _Change(float(at_s), self._order, dict(changes), restore))

    def cut(self, at_s: float, duration_s: float) -> None:
        """Scheduled outage: every frame put on air in [at_s, at_s + duration_s) is lost."""
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"outage duration {duration_s} s must be positive")
        self._outages.append((float(at_s), float(at_s) + float(duration_s)))

    def in_outage(self, t: float) -> bool:
        return (not self.params.up) or any(a <= t < b for a, b in self._outages)

    # ---------------------------------------------------------------- traffic
    def send(self, t_s: float, frame: bytes) -> None:
        """Hand a frame to the link at sim time `t_s` (times must not go backwards by more than jitter)."""
        self.advance(t_s)
        nbytes = len(frame) + self.params.overhead_bytes
        self.stats.offered += 1
        self._queue.append((t_s, bytes(frame), nbytes))
        self._queued_bytes += nbytes
        while self._queued_bytes > self.params.queue_bytes and len(self._queue) > 1:
            _, _, n = self._queue.popleft()
            self._queued_bytes -= n
            self.stats.dropped_queue += 1
        self.advance(t_s)

    def poll(self, t_s: float) -> list[Delivery]:
        """Frames that have arrived by sim time `t_s`, in arrival order."""
        self.advance(t_s)
        out = []
        while self._in_flight and self._in_flight[0][0] <= t_s:
            arrive, _, sent, frame = heapq.heappop(self._in_flight)
            out.append(Delivery(arrive, sent, frame))
        return out

    def pending(self) -> int:
        return len(self._queue) + len(self._in_flight)

    def advance(self, t_s: float) -> None:
        """Run transmissions and parameter changes up to sim time `t_s`, in time order."""
        t_s = float(t_s)
        while True:
            next_tx = max(self._busy_until, self._queue[0][0]) if self._queue else math.inf
            next_change = self._changes[0].at_s if self._changes else math.inf
            if min(next_tx, next_change) > t_s:
                break
            if next_change <= next_tx:
                c = self._changes.pop(0)
                self.params = (self.base if c.restore else self.params).replace(**c.changes)
                if c.restore:
                    self._outages = [(a, b) for a, b in self._outages if a > c.at_s]
                continue
            self._transmit(next_tx)
        self.now_s = max(self.now_s, t_s)

    def _transmit(self, start: float) -> None:
        sent, frame, nbytes = self._queue.popleft()
        self._queued_bytes -= nbytes
        p = self.params
        end = start + 8.0 * nbytes / p.bandwidth_bps
        self._busy_until = end
        self.stats.on_air += 1
        self.stats.bytes_on_air += nbytes
        rng = self.rng
        u = rng.random(6)  # a fixed number of draws per frame keeps replays aligned
        if p.ge_p_good_bad > 0:
            self._bad = (u[0] >= p.ge_p_bad_good) if self._bad else (u[0] < p.ge_p_good_bad)
        else:
            self._bad = False
        if self.in_outage(start):
            self.stats.lost_outage += 1
            return
        if self._bad and u[1] < p.ge_loss_bad:
            self.stats.lost_burst += 1
            return
        if not self._bad and u[1] < p.loss:
            self.stats.lost_random += 1
            return
        if u[2] < p.corrupt:
            frame = _flip_bits(frame, rng)
            self.stats.corrupted += 1
        copies = 2 if u[3] < p.duplicate else 1
        self.stats.duplicated += copies - 1
        for i in range(copies):
            delay = max(0.0, p.latency_s + p.jitter_s * float(rng.standard_normal()))
            if i == 0 and u[4] < p.reorder:
                delay += p.reorder_delay_s
                self.stats.reordered += 1
            self._order += 1
            heapq.heappush(self._in_flight, (end + delay, self._order, sent, frame))
            self.stats.delivered += 1


def _flip_bits(frame: bytes, rng: np.random.Generator) -> bytes:
    if not frame:
        return frame
    buf = bytearray(frame)
    for bit in rng.choice(8 * len(buf), size=min(int(rng.integers(1, 4)), 8 * len(buf)), replace=False):
        buf[bit // 8] ^= 1 << (bit % 8)
    return bytes(buf)


# ----------------------------------------------------------------------------- per vessel

DIRECTIONS = ("up", "down")


class VesselLink:
    """Uplink (beacons, status) and downlink (commands) of one vessel, each with its own generator."""

    def __init__(self, usv: int, params: LinkParams | None = None, seed: int = 0) -> None:
        self.usv = usv
        seeds = np.random.SeedSequence([int(seed), int(usv)]).spawn(2)
        self.up = Link(params, seeds[0])
        self.down = Link(params, seeds[1])

    def direction(self, name: str) -> list[Link]:
        if name == "both":
            return [self.up, self.down]
        if name not in DIRECTIONS:
            raise ValueError(f"direction {name!r} must be 'up', 'down' or 'both'")
        return [getattr(self, name)]


@dataclass(frozen=True)
class FaultEvent:
    """One line of a fault scenario: at sim time `at_s`, for `usv` (None = every vessel)."""

    at_s: float
    usv: int | None = None
    direction: str = "both"
    set: dict = field(default_factory=dict)
    cut_s: float | None = None
    restore: bool = False


class LinkBank:
    """Every vessel's link, made on first use, all from one seed."""

    def __init__(self, n_usv: int = 0, params: LinkParams | None = None, seed: int = 0) -> None:
        self.params = (params or LinkParams()).validate()
        self.seed = int(seed)
        self.links: dict[int, VesselLink] = {}
        self._pending_all: list[FaultEvent] = []
        for i in range(n_usv):
            self.link(i)

    def link(self, usv: int) -> VesselLink:
        if usv not in self.links:
            vl = VesselLink(usv, self.params, self.seed)
            self.links[usv] = vl
            for ev in self._pending_all:
                _apply(vl, ev)
        return self.links[usv]

    def apply(self, ev: FaultEvent) -> None:
        """Schedule a fault event (validated now; raises ValueError with the reason)."""
        if ev.usv is None:
            self._pending_all.append(ev)
            targets = list(self.links.values())
        else:
            targets = [self.link(ev.usv)]
        for vl in targets:
            _apply(vl, ev)

    def stats(self) -> dict[int, dict[str, dict]]:
        return {u: {d: getattr(vl, d).stats.as_dict() for d in DIRECTIONS} for u, vl in sorted(self.links.items())}


def _apply(vl: VesselLink, ev: FaultEvent) -> None:
    for link in vl.direction(ev.direction):
        if ev.restore or ev.set:
            link.schedule(ev.at_s, restore=ev.restore, **ev.set)
        if ev.cut_s is not None:
            link.cut(ev.at_s, ev.cut_s)


def link_events(faults: Iterable[Fault]) -> list[FaultEvent]:
    """The link emulator's events for the link faults of a fault scenario (`protocol.faults`).

    `link_cut` is one outage the emulator ends itself; `link_degrade` sets its parameters at
    `at_s` and restores the defaults at its end. Other kinds are not the link's and are skipped.
    A parameter the emulator refuses raises `FaultFileError` naming the fault.
    """
    events: list[FaultEvent] = []
    for f in faults:
        if f.kind == "link_cut":
            new = [FaultEvent(at_s=f.at_s, usv=f.usv, cut_s=f.duration_s)]
        elif f.kind == "link_degrade":
            new = [FaultEvent(at_s=f.at_s, usv=f.usv, set=dict(f.link)), FaultEvent(at_s=f.end_s, usv=f.usv, restore=True)]
        else:
            continue
        try:
            for ev in new:
                _apply(VesselLink(0), ev)
        except ValueError as exc:
            raise FaultFileError(f"{f.describe()}: {exc}") from exc
        events += new
    return sorted(events, key=lambda ev: ev.at_s)
