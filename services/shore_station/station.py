"""The station's state in one place: links, picture, sim clock, commands. No I/O of its own.

`service.py` feeds it frames from Zenoh and publishes what it hands back; the API and the
map read it and send commands through it. Every method takes the lock, so the loop thread,
HTTP threads and viser callbacks can share one `Station`.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from protocol.clock import ClockGuard, ClockRules, Tick
from protocol.codec import encode
from protocol.messages import Clock, Command, ShoreCommand, Truth
from services.shore_station.link import FaultEvent, LinkBank, LinkParams
from services.shore_station.picture import FleetPicture, PictureConfig

log = logging.getLogger("services.shore_station")

COMMAND_NAMES = {"hold": Command.HOLD, "resume": Command.RESUME, "return": Command.RETURN_TO_START}


@dataclass(frozen=True)
class StationConfig:
    """Settings of the station as a whole."""

    n_usv: int = 4
    """Vessels in the fleet: their links and tracks exist from the start."""
    seed: int = 0
    """Seed of every link emulator: same seed + same frames = same faults."""
    link: LinkParams = field(default_factory=LinkParams)
    picture: PictureConfig = field(default_factory=PictureConfig)
    max_extrapolation_s: float = 2.0
    """How far the station's sim clock runs ahead of the last tick it heard (one decision step)."""
    frame_ahead_s: float = 20.0
    """A frame stamped this far ahead of the sim clock is a late one of the last episode (ten steps: never a live one)."""
    clock: ClockRules = field(default_factory=ClockRules)
    """Bounds of a legitimate sim clock (`protocol.clock`): a new episode starts the picture afresh, a forged tick is refused."""
    coverage_episodes_kept: int = 20
    """Finished episodes whose per-step coverage estimate `coverage_steps` keeps (400 small rows each at most)."""


class SimClock:
    """The station's estimate of sim time between ticks: last tick + rate x wall time, capped."""

    def __init__(self, max_extrapolation_s: float = 2.0) -> None:
        self.max_extrapolation_s = max_extrapolation_s
        self.stamp_s: float | None = None
        self.wall_s = 0.0
        self.rate = 1.0
        self.from_clock = False

    def observe(self, stamp_s: float, wall_s: float, is_clock: bool) -> None:
        """A sim time seen at a wall time: a sim tick (`is_clock`) or a frame's stamp."""
        if is_clock:
            if self.from_clock and self.stamp_s is not None and wall_s > self.wall_s and stamp_s > self.stamp_s:
                self.rate = 0.7 * self.rate + 0.3 * (stamp_s - self.stamp_s) / (wall_s - self.wall_s)
            self.stamp_s, self.wall_s, self.from_clock = float(stamp_s), float(wall_s), True
        elif self.stamp_s is None:
            self.stamp_s, self.wall_s = float(stamp_s), float(wall_s)
        elif not self.from_clock:
            # Without sim ticks, frames are the clock: each one re-anchors the extrapolation (so it
            # never stalls at the cap while frames flow) and time never runs backwards. With ticks
            # the sim's clock rules: a late frame of the last episode must not move it.
            self.stamp_s, self.wall_s = max(float(stamp_s), self.now(wall_s)), float(wall_s)

    def now(self, wall_s: float) -> float:
        if self.stamp_s is None:
            return 0.0
        ahead = min(self.rate * max(0.0, wall_s - self.wall_s), self.max_extrapolation_s)
        return self.stamp_s + ahead


VESSEL_PROCESSES = ("perception", "policy")
"""Per-vessel services; singletons (sim, shore) hold index 0 in their tokens and are not a vessel's."""


class Station:
    """Links + picture + clock + command counter behind one lock."""

    def __init__(self, config: StationConfig | None = None) -> None:
        self.config = config or StationConfig()
        self.lock = threading.RLock()
        self._fresh()

    def reset(self) -> None:
        """Forget everything heard, as if just started (a replay seeking backwards); the lock and config stay."""
        with self.lock:
            self._fresh()

    def _fresh(self) -> None:
        c = self.config
        self.clock = SimClock(c.max_extrapolation_s)
        self.links = LinkBank(c.n_usv, c.link, c.seed)
        self.picture = FleetPicture(c.picture, c.n_usv)
        self.truth: Truth | None = None
        self.truth_wall_s: float | None = None
        self._cmd_seq = itertools.count(1)
        self.commands: deque[dict] = deque(maxlen=100)
        self.faults: deque[dict] = deque(maxlen=100)
        self.delivered_log: deque[tuple[int, float, float]] | None = None
        self.frames_in = 0
        self.episode = 0
        self.guard = ClockGuard(c.clock)
        self.refused: Counter[str] = Counter()
        """Sim ticks and truth snapshots refused as not the sim's clock (`clock_jump`, `clock_backwards`, `truth`, ...)."""
        # Twin infrastructure view (not radio): fleet processes' liveliness and injected faults.
        self.processes: dict[tuple[str, int], dict] = {}
        self.fault_events: deque[dict] = deque(maxlen=200)
        self.ticks: list[tuple[int, int, float]] = []
        """(sim episode, step, stamp_s) of every tick accepted since the picture last started afresh."""
        self.coverage_log: deque[dict] = deque(maxlen=c.coverage_episodes_kept * 401)
        """Per-step coverage estimates of finished episodes (`coverage_steps`)."""

    @property
    def n_usv(self) -> int:
        return self.config.n_usv

    def known(self, usv: int) -> bool:
        return 0 <= usv < self.config.n_usv

    def now(self, wall_s: float) -> float:
        with self.lock:
            return self.clock.now(wall_s)

    # ---------------------------------------------------------------- inputs
    def on_uplink(self, usv: int, frame: bytes, stamp_s: float | None, wall_s: float) -> None:
        """A frame a vessel put on the air at sim time `stamp_s` (None: now by the station's clock)."""
        with self.lock:
            if not self.known(usv):
                return
            if stamp_s is None or not math.isfinite(stamp_s):
                stamp_s = self.clock.now(wall_s)
            elif self.clock.from_clock and stamp_s > self.clock.now(wall_s) + self.config.frame_ahead_s:
                # A late frame of the last episode: into the new episode's link it would hold the
                # queue until sim time caught up with it, and every newer beacon would be dropped.
                self._refuse("frame_from_last_episode", f"usv {usv} frame stamped {stamp_s:.0f} s, the sim clock is at {self.clock.now(wall_s):.0f} s")
                return
            else:
                self.clock.observe(stamp_s, wall_s, is_clock=False)
            self.frames_in += 1
            self.links.link(usv).up.send(stamp_s, frame)

    def on_clock(self, clock: Clock, wall_s: float) -> Tick:
        """A sim tick: believed only if it is the sim's clock (`protocol.clock.ClockGuard`); a new episode starts afresh."""
        with self.lock:
            verdict = self.guard.check(clock.episode, clock.step, clock.stamp_s, clock.done)
            if not verdict.accepted:
                if verdict is not Tick.REPEAT:
                    self._refuse(f"clock_{verdict.value}", f"sim clock tick episode {clock.episode} step {clock.step} refused ({verdict.value})")
                return verdict
            if verdict in (Tick.NEW_EPISODE, Tick.RESYNC):
                self._new_episode()
            self.clock.observe(clock.stamp_s, wall_s, is_clock=True)
            self.ticks.append((int(clock.episode), int(clock.step), float(clock.stamp_s)))
            return verdict

    def on_truth(self, truth: Truth, wall_s: float) -> bool:
        """A truth snapshot for the overlay: refused unless it fits the current tick."""
        with self.lock:
            if self.guard.step is not None and not self.guard.truth_ok(truth.step, truth.stamp_s):
                self._refuse("truth", f"truth snapshot step {truth.step} does not fit the sim clock (step {self.guard.step})")
                return False
            self.truth, self.truth_wall_s = truth, wall_s
            self.picture.on_truth(truth)
            return True

    def _refuse(self, reason: str, what: str) -> None:
        self.refused[reason] += 1
        n = self.refused[reason]
        if str(n).rstrip("0") == "1":  # 1, 10, 100, ...: say so without flooding the log
            log.warning("shore: %s (%d so far)", what, n)

    def on_alive(self, service: str, usv: int, up: bool, wall_s: float) -> None:
        """A fleet process's liveliness token appeared or vanished (restarts are counted)."""
        with self.lock:
            t = self.clock.now(wall_s)
            rec = self.processes.setdefault((service, usv), {"up": False, "since_s": t, "restarts": 0, "downs": 0, "seen": False})
            if up and not rec["up"] and rec["seen"]:
                rec["restarts"] += 1
            if not up and rec["up"]:
                rec["downs"] += 1
            rec.update(up=up, since_s=t)
            rec["seen"] |= up

    def processes_of(self, usv: int) -> dict[str, dict]:
        with self.lock:
            return {
                svc: {k: v for k, v in rec.items() if k != "seen"}
                for (svc, u), rec in self.processes.items() if u == usv and svc in VESSEL_PROCESSES
            }

    def on_fault_event(self, event: dict) -> None:
        with self.lock:
            self.fault_events.append(event)

    def _new_episode(self) -> None:
        self._close_coverage_log()
        self.episode += 1
        self.clock = SimClock(self.config.max_extrapolation_s)
        self.picture = FleetPicture(self.config.picture, self.config.n_usv)
        old = self.links
        self.links = LinkBank(self.config.n_usv, self.config.link, self.config.seed + self.episode)
        for u, vl in old.links.items():  # faults set by the operator outlive the episode
            for name in ("up", "down"):
                getattr(self.links.link(u), name).params = getattr(vl, name).params

    def _close_coverage_log(self) -> None:
        """Log the ending picture's per-step coverage, after what its links had delivered by its last tick.

        That flush only touches the links and picture about to be dropped, so the new episode is as
        before; it makes the log independent of how often the loop happened to poll."""
        if self.ticks:
            last_s = max(t for _, _, t in self.ticks)
            for usv, vl in self.links.links.items():
                for d in vl.up.poll(last_s):
                    self.picture.on_frame(usv, d.arrive_s, d.frame)
        self.coverage_log.extend(self._coverage_rows())
        self.ticks = []

    def _coverage_rows(self) -> list[dict]:
        cells = int(self.picture.grid.size)
        at = np.sort(self.picture.covered_at_s, axis=None)
        rows = []
        for episode, step, stamp_s in self.ticks:
            n = int(np.searchsorted(at, stamp_s, side="right"))
            rows.append({"episode": episode, "step": step, "t_s": stamp_s, "cells_covered": n, "cells": cells, "rate": n / cells})
        return rows

    def coverage_steps(self) -> list[dict]:
        """The shore's coverage estimate at every sim step heard, oldest first: finished episodes, then this one.

        A step's row counts the cells swept by beacons that had arrived by that step's sim time
        (`FleetPicture.coverage_at`); this episode's latest step may still grow as its frames arrive."""
        with self.lock:
            return [*self.coverage_log, *self._coverage_rows()]

    # ---------------------------------------------------------------- loop
    def tick(self, wall_s: float) -> list[tuple[int, bytes]]:
        """Advance every link to now: uplink deliveries go into the picture, downlink frames come back."""
        out: list[tuple[int, bytes]] = []
        with self.lock:
            t = self.clock.now(wall_s)
            for usv, vl in self.links.links.items():
                for d in vl.up.poll(t):
                    kind = self.picture.on_frame(usv, d.arrive_s, d.frame)
                    if self.delivered_log is not None and kind == "beacon":
                        self.delivered_log.append((usv, d.sent_s, wall_s))
                out += [(usv, d.frame) for d in vl.down.poll(t)]
        return out

    # ---------------------------------------------------------------- operator
    def command(self, usv: int, name: str, wall_s: float) -> dict:
        """Queue a supervisory command on `usv`'s downlink; KeyError / ValueError say what is wrong."""
        if name not in COMMAND_NAMES:
            raise ValueError(f"command {name!r} must be one of {sorted(COMMAND_NAMES)}")
        with self.lock:
            if not self.known(usv):
                raise KeyError(f"usv {usv} is not in this fleet (0..{self.n_usv - 1})")
            t = self.clock.now(wall_s)
            msg = ShoreCommand(usv=usv, seq=next(self._cmd_seq) % 2**32, stamp_s=t, command=int(COMMAND_NAMES[name]))
            self.links.link(usv).down.send(t, encode(msg))
            rec = {"usv": usv, "seq": msg.seq, "command": name, "sent_s": t}
            self.commands.append(rec)
            return rec

    def fault(self, ev: FaultEvent, wall_s: float) -> FaultEvent:
        """Apply a fault now (or at `ev.at_s` if later); ValueError / KeyError say what is wrong."""
        with self.lock:
            if ev.usv is not None and not self.known(ev.usv):
                raise KeyError(f"usv {ev.usv} is not in this fleet (0..{self.n_usv - 1})")
            t = self.clock.now(wall_s)
            ev = FaultEvent(max(ev.at_s, t), ev.usv, ev.direction, dict(ev.set), ev.cut_s, ev.restore)
            self.links.apply(ev)
            self.faults.append({"at_s": ev.at_s, "usv": ev.usv, "direction": ev.direction, "set": ev.set,
                                "cut_s": ev.cut_s, "restore": ev.restore})  # fmt: skip
            return ev
