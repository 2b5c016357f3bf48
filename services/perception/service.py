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

Episodes. Samples carry no episode number, and Zenoh keeps order per publisher, not across
the sim's publishers: a tick's clock can overtake that tick's samples. So the clock is judged
by `protocol.clock.ClockGuard` (a forged or absurd tick is refused and counted), a sample more
than `sample_lead_steps` ahead of the accepted clock is refused (`ahead_of_clock`: a straggler
of the previous episode's last step, which would otherwise be decided as a step ahead and
lock out the whole new episode), and the first samples of a new episode that arrive before
its clock are held and replayed once that clock comes.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass

import zenoh

from protocol import ProtocolError, decode, encode
from protocol.clock import ClockGuard, ClockRules, Tick
from protocol.keys import SENSOR_STREAMS, Keys
from protocol.messages import Camera, Clock, Nav, Radar, Sonar
from services.sim.config import sensor_due
from services.transport import DECISION_QOS, ZenohSettings, heartbeat, open_session

log = logging.getLogger("perception")
STREAM_TYPES = {"nav": Nav, "camera": Camera, "sonar": Sonar, "radar": Radar}
POLL_S = 0.2
"""Longest wait for a sample while no step is pending (bounds shutdown time, not latency): the worker
otherwise sleeps exactly until the earliest pending step's grace deadline. (Waking every 10 ms instead
cost 16 vessels' perception ~1,600 wake-ups a second on two cores.)"""


@dataclass
class PerceptionServiceConfig:
    usv: int
    run: str = "default"
    grace_s: float = 0.05
    """Wall-clock wait for the rest of a step's samples once the step has begun (late ones are dropped)."""
    sonar_period: int = 2
    """Sonar comes every this many steps: only those steps wait for it."""
    sonar_phase: int = 0
    """This vessel's sonar phase (`services.sim.config.sensor_phase`): the steps that wait for sonar are those where
    `sensor_due(step, sonar_period, sonar_phase)`."""
    episode_steps: int | None = None
    """The scenario's episode length (`ScenarioConfig.episode_steps`): a clock tick beyond it is refused. None = not known."""
    sample_lead_steps: int = 2
    """A sample may be this many steps ahead of the last accepted clock tick (a tick's samples go out just
    before its clock, and may overtake it); further ahead it belongs to another episode (or is forged)."""
    holdover_s: float = 1.0
    """Wall seconds that samples arriving before their new episode's clock are kept for it."""
    holdover_max: int = 32
    """At most this many such samples are kept (a new episode's first step has 4)."""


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
        rules = ClockRules(dt_s=self.period_s)
        if cfg.episode_steps is not None:
            rules = ClockRules(dt_s=self.period_s, max_episode_steps=int(cfg.episode_steps))
        self.clock = ClockGuard(rules)
        self._holdover: list[tuple[float, str, object]] = []  # (arrival, stream, sample) of a next episode's first steps
        self._sn = 0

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
        log.info("perception %d: reading %s, writing %s (feature spec %s%s)", i, k.sensors_of(i), k.entities(i), self.pipe.feature_spec.id,
                 f"; {self.pipe.encoders.runtime_note}" if self.pipe.encoders.runtime_note else "")  # fmt: skip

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

    def _wait_s(self, now: float) -> float:
        """How long the worker may sleep: until the earliest pending step's grace deadline, else `POLL_S`."""
        if not self._pending:
            return POLL_S
        return min(POLL_S, max(0.0, min(deadline for deadline, _ in self._pending.values()) - now))

    def _loop(self) -> None:
        while not self._stopping.is_set():
            try:
                key, payload = self._inbox.get(timeout=self._wait_s(time.monotonic()))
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
            self._clock(payload, now)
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
        step = int(round(msg.stamp_s / self.period_s))
        clock_step = self.clock.step
        if clock_step is not None and step > clock_step + self.cfg.sample_lead_steps:
            self._count("ahead_of_clock", f"{stream} of step {step} while the clock is at step {clock_step}")
            return
        if self._starts_next_episode(step):
            self._holdover = [*self._holdover, (now, stream, msg)][-self.cfg.holdover_max :]
            return
        self._push(stream, msg, step, now)

    def _push(self, stream: str, msg, step: int, now: float) -> None:
        before = Counter(self.pipe.sync.counts)
        self.pipe.sync.push(stream, msg)
        for kind, n in (self.pipe.sync.counts - before).items():
            self._count(kind, f"{stream} seq {msg.seq} stamp {msg.stamp_s:.2f}")
            if n > 1:
                self.counters[kind] += n - 1
        if step <= self._last_step:
            self._count("after_decision", f"{stream} of step {step} came after that step's decision")
        else:
            self._begin(step, now)
            self._pending[step][1].add(stream)

    def _starts_next_episode(self, step: int) -> bool:
        """A sample of an episode's first steps, well behind this episode's decisions: the next episode's, ahead of its clock."""
        jump = self.clock.rules.max_step_jump
        if step > jump or step > self._last_step:
            return False
        return self.clock.done or self._last_step - step > 2 * jump

    def _clock(self, payload: bytes, now: float) -> None:
        try:
            clock = decode(payload, expect=Clock)
        except ProtocolError as exc:
            self._count("malformed_clock", str(exc))
            return
        verdict = self.clock.check(clock.episode, clock.step, clock.stamp_s, clock.done)
        if not verdict.accepted:
            if verdict != Tick.REPEAT:
                self._count(f"clock_{verdict.value}", f"episode {clock.episode} step {clock.step} stamp {clock.stamp_s}")
            return
        if verdict == Tick.RESYNC:
            self._count("clock_resync", f"back to episode {clock.episode} step {clock.step} after forged ticks")
        lead = self.cfg.sample_lead_steps
        # A first tick below what samples already made us decide: those samples were another episode's.
        if verdict in (Tick.NEW_EPISODE, Tick.RESYNC) or (verdict == Tick.FIRST and self._last_step > clock.step + lead):
            self._new_episode(now)
        self._begin(int(clock.step), now)

    def _new_episode(self, now: float) -> None:
        self.pipe.reset()
        self._pending.clear()
        self._last_step = -1
        held, self._holdover = self._holdover, []
        for arrived, stream, msg in held:
            if now - arrived <= self.cfg.holdover_s:
                self._push(stream, msg, int(round(msg.stamp_s / self.period_s)), now)

    def _begin(self, step: int, now: float) -> None:
        if step <= self._last_step or step in self._pending:
            return
        self._pending[step] = (now + self.cfg.grace_s, set())

    def poll(self, now: float) -> None:
        """Take every decision that is complete or past its grace deadline, oldest first."""
        for step in sorted(self._pending):
            deadline, got = self._pending[step]
            need = {"nav", "camera", "radar"} | ({"sonar"} if sensor_due(step, self.cfg.sonar_period, self.cfg.sonar_phase) else set())
            if need <= got or now >= deadline:
                del self._pending[step]
                if step > self._last_step:
                    self._decide(step)

    def _decide(self, step: int) -> None:
        self._last_step = step
        frame = self.pipe.step(step * self.period_s, None, seq=step)
        self._sn += 1
        # Who published it rides with the frame (the recorder writes it; the trainer checks it).
        self._pub.put(encode(frame), source_info=zenoh.SourceInfo(self._pub.id, self._sn))
        self.counters["frames"] += 1
        heartbeat()  # the container is healthy while frames go out (services.fleet.health)


__all__ = ["PerceptionService", "PerceptionServiceConfig", "SENSOR_STREAMS"]
