"""Zenoh wiring of perception-i: its own sensor streams in, its own entity frames out.

Reads   Keys.sensors_of(i)   Nav / Camera / Sonar / Radar of vessel i only (never another vessel's)
        Keys.sim_clock()     Clock: the sim's tick (not a vessel topic): a decision is due, episode changes
Writes  Keys.entities(i)     EntityFrame, one per decision step
Token   Keys.alive("perception", i)

A decision for step k (time k·dt) is taken once: as soon as nav, camera and radar of step k
(and sonar on sonar steps) are in, or `grace_s` after the first sign of step k (its clock
tick or any of its samples), whichever comes first. Zenoh callbacks only enqueue; one worker
thread decodes, buffers and decides. Malformed, foreign, late, duplicated and out-of-order
samples are counted and logged once per kind; nothing of that kind stops the service.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass

from protocol import ProtocolError, decode, encode
from protocol.keys import SENSOR_STREAMS, Keys
from protocol.messages import Camera, Clock, Nav, Radar, Sonar
from services.transport import DECISION_QOS, ZenohSettings, open_session

log = logging.getLogger("perception")
STREAM_TYPES = {"nav": Nav, "camera": Camera, "sonar": Sonar, "radar": Radar}
POLL_S = 0.01


@dataclass
class PerceptionServiceConfig:
    usv: int
    run: str = "default"
    grace_s: float = 0.05
    """Wall-clock wait for the rest of a step's samples once the step has begun (late ones are dropped)."""
    sonar_period: int = 2
    """Sonar comes every this many steps: only those steps wait for it."""


class PerceptionService:
    """One vessel's perception process around a `PerceptionPipeline`; `start()`, then `stop()`."""

    def __init__(self, cfg: PerceptionServiceConfig, pipeline, zenoh_settings: ZenohSettings) -> None:
        self.cfg, self.pipe = cfg, pipeline
        self.keys = Keys(cfg.run)
        self.period_s = pipeline.settings.sync.period_s
        self.counters: Counter[str] = Counter()
        self._logged: set[str] = set()
        self._settings = zenoh_settings
        self._inbox: queue.Queue = queue.Queue()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = None
        self._pending: dict[int, tuple[float, set[str]]] = {}  # step -> (deadline, streams in)
        self._last_step = -1
        self._episode: int | None = None

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        self.pipe.encoders.warm_up()
        s = self._session = open_session(self._settings)
        k, i = self.keys, self.cfg.usv
        self._pub = s.declare_publisher(k.entities(i), **DECISION_QOS)
        self._sub_sensors = s.declare_subscriber(k.sensors_of(i), lambda smp: self._inbox.put((str(smp.key_expr), smp.payload.to_bytes())))
        self._sub_clock = s.declare_subscriber(k.sim_clock(), lambda smp: self._inbox.put(("clock", smp.payload.to_bytes())))
        self._token = s.liveliness().declare_token(k.alive("perception", i))
        self._thread = threading.Thread(target=self._loop, name=f"perception{i}", daemon=True)
        self._thread.start()
        log.info("perception %d: reading %s, writing %s (feature spec %s)", i, k.sensors_of(i), k.entities(i), self.pipe.feature_spec.id)

    def stop(self) -> None:
        if self._stopping.is_set() or self._session is None:
            return
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for ent in (self._sub_sensors, self._sub_clock, self._token, self._pub):
            ent.undeclare()
        self._session.close()

    # ------------------------------------------------------------------ worker
    def _count(self, kind: str, detail: str) -> None:
        self.counters[kind] += 1
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("perception %d: %s (%s); further ones are only counted", self.cfg.usv, kind, detail)

    def _loop(self) -> None:
        while not self._stopping.is_set():
            try:
                key, payload = self._inbox.get(timeout=POLL_S)
            except queue.Empty:
                key = None
            try:
                if key is not None:
                    self.handle(key, payload, time.monotonic())
                self.poll(time.monotonic())
            except Exception as exc:  # noqa: BLE001 - one bad input must never stop the vessel's perception
                self._count("internal_error", f"{type(exc).__name__}: {exc}")

    def handle(self, key: str, payload: bytes, now: float) -> None:
        """One received sample (wiring-free: tests call it directly)."""
        if key == "clock":
            try:
                clock = decode(payload, expect=Clock)
            except ProtocolError as exc:
                self._count("malformed_clock", str(exc))
                return
            if self._episode is not None and clock.episode != self._episode:
                self.pipe.reset()
                self._pending.clear()
                self._last_step = -1
            self._episode = clock.episode
            self._begin(int(clock.step), now)
            return
        stream = key.rsplit("/", 1)[-1]
        cls = STREAM_TYPES.get(stream)
        if cls is None:
            self._count("unknown_stream", key)
            return
        try:
            msg = decode(payload, expect=cls)
        except ProtocolError as exc:
            self._count("malformed", f"{stream}: {exc}")
            return
        if msg.usv != self.cfg.usv:
            self._count("foreign_vessel", f"{stream} of usv {msg.usv} on usv {self.cfg.usv}'s key")
            return
        if not math.isfinite(msg.stamp_s):
            self._count("bad_stamp", f"{stream} stamp {msg.stamp_s}")
            return
        before = Counter(self.pipe.sync.counts)
        self.pipe.sync.push(stream, msg)
        for kind, n in (self.pipe.sync.counts - before).items():
            self._count(kind, f"{stream} seq {msg.seq} stamp {msg.stamp_s:.2f}")
            if n > 1:
                self.counters[kind] += n - 1
        step = int(round(msg.stamp_s / self.period_s))
        if step <= self._last_step:
            self._count("after_decision", f"{stream} of step {step} came after that step's decision")
        else:
            self._begin(step, now)
            self._pending[step][1].add(stream)

    def _begin(self, step: int, now: float) -> None:
        if step <= self._last_step or step in self._pending:
            return
        self._pending[step] = (now + self.cfg.grace_s, set())

    def poll(self, now: float) -> None:
        """Take every decision that is complete or past its grace deadline, oldest first."""
        for step in sorted(self._pending):
            deadline, got = self._pending[step]
            need = {"nav", "camera", "radar"} | ({"sonar"} if step % self.cfg.sonar_period == 0 else set())
            if need <= got or now >= deadline:
                del self._pending[step]
                if step > self._last_step:
                    self._decide(step)

    def _decide(self, step: int) -> None:
        self._last_step = step
        frame = self.pipe.step(step * self.period_s, None, seq=step)
        self._pub.put(encode(frame))
        self.counters["frames"] += 1


__all__ = ["PerceptionService", "PerceptionServiceConfig", "SENSOR_STREAMS"]
