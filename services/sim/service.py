"""Zenoh wiring of the sim: one world of `BatchedSim`, ticked in lockstep or on the wall clock.

Writes  Keys.sensor(i, s)   Nav / Camera / Sonar / Radar of vessel i when due (after sensor faults)
        Keys.truth()        Truth, every step
        Keys.sim_clock()    Clock, every step, after that step's sensor samples
Reads   Keys.all_actions()  Action of every vessel; `seq` = the step it is for (taken only when the key's vessel is the message's `usv`)
        Keys.sim_control()  JSON sensor-stream faults from the fault injector
        Keys.alive_all()    liveliness: once policies announce themselves, lockstep stops waiting for lost ones
Token   Keys.alive("sim")
Records (--record FILE.mcap) every sample under fleet/<run>/ with its publisher's identity (Zenoh source
        info: the process its Zenoh id names, `services.transport.process_zid`), plus sim/applied, sim/state,
        /foxglove/scene, /foxglove/coverage, the per-vessel Foxglove views and /foxglove/log (docs/recording.md).

Every sample the sim publishes carries Zenoh source info (its publisher's id), so a recording (and any
subscriber) can tell the sim's clock, truth and sensor samples from anyone else's on the same keys.

Zenoh callbacks only enqueue; the main loop does the tick's work and hands the recording to a writer
thread (`BackgroundRecorder`), so recording does not make a real-time tick late; in real time the writer
also waits for the tick's slack (from the tick's last action to the next tick), so it does not take CPU
from the vessels while they decide.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, replace

import numpy as np
import zenoh

from protocol import ProtocolError, decode, encode
from protocol.keys import SENSOR_STREAMS, Keys
from protocol.messages import Action, Clock
from services.sim.config import ScenarioConfig
from services.sim.core import BatchedSim
from services.sim.foxglove import FoxgloveConfig
from services.sim.lockstep import ActionBook, SensorFaults
from services.sim.recording import (
    APPLIED_SCHEMA,
    APPLIED_TOPIC,
    STATE_SCHEMA,
    STATE_TOPIC,
    BackgroundRecorder,
    McapRecorder,
    record_time_s,
    write_truth_views,
)
from services.transport import DECISION_QOS, ZenohSettings, heartbeat, open_session

log = logging.getLogger("sim")
POLL_S = 0.002
TICK_WAIT_S = 0.05
"""Within a tick the loop sleeps until the next sample or the tick's deadline, looking at the stop flag at least this often
(polling every 2 ms instead was 500 wake-ups a second of the process every vessel waits on)."""


TX_QUEUE_BATCHES = 16
"""The sim session's send queue for its decision-priority traffic, in 64 kB batches (Zenoh's default: 2). A tick's
sensor samples are ~18 kB per vessel (16 vessels: ~300 kB) and go out in one burst; with two batches each `put` waited
for the router to read the last, which on two busy cores took 26 ms a tick on average (84 ms p99, 4 of 4 CPU ms in
Python) and made real-time ticks start late. With 16 (1 MB, allocated as used) the burst is queued at once."""
SLIP_SHARE = 0.5
"""A real-time tick that starts with less than this share of its period left is re-anchored to a full period."""


@dataclass
class SimServiceConfig:
    """How the sim service runs (the world itself is the ScenarioConfig)."""

    run: str = "default"
    mode: str = "lockstep"
    """lockstep: advance when every vessel has acted or `deadline_s` passed; realtime: `rate` steps per second."""
    rate: float = 5.0
    """Realtime decision steps per wall second (docs/architecture.md §2: 5, i.e. 10x real time at 2 s steps)."""
    fleet_wait_s: float = 0.0
    """Wall seconds to wait for every vessel's perception and policy before the first tick (0 = start at once)."""
    wait_for_shore: bool = False
    """The first tick also waits (within `fleet_wait_s`) for the shore station, alive once its API listens."""
    wait_for_lost: bool = False
    """Lockstep: also wait `deadline_s` for vessels whose policy is down (the rule of docs/architecture.md §2 as written:
    a dead process costs wall time, not sim time, so a fault scenario plays out the same way)."""
    deadline_s: float = 1.0
    """Lockstep: wall seconds to wait for a tick's actions before the failsafe takes the missing ones."""
    episodes: int = 1
    """Episodes to run; 0 = until stopped."""
    seed: int = 0
    record: str | None = None
    """MCAP file to record to."""
    record_images: bool = True
    """With `record`: also write each vessel's camera as a Foxglove image (off: a lighter recording; our camera channel stays)."""


class SimService:
    """`start()`, `run(stop_event)` -> per-episode metrics, `close()`."""

    def __init__(self, scenario: ScenarioConfig, cfg: SimServiceConfig, zenoh_settings: ZenohSettings) -> None:
        if cfg.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode {cfg.mode!r} must be lockstep or realtime")
        self.scenario, self.cfg = scenario, cfg
        self.keys = Keys(cfg.run)
        self.sim = BatchedSim(scenario, batch=1, seed=cfg.seed, sensors=True)
        self.book = ActionBook(scenario.n_usv)
        self._t_out = 0.0  # when this tick's first sensor sample went out
        self._t_last_action = None  # when the tick's last on-time action came in
        self._t_start = time.monotonic()  # `wall_s` of the applied records counts from here
        self.faults = SensorFaults()
        queue_key = "transport/link/tx/queue/size/interactive_high"  # DECISION_QOS's priority
        self._settings = replace(zenoh_settings, extra={queue_key: TX_QUEUE_BATCHES, **zenoh_settings.extra})
        self._inbox: queue.Queue = queue.Queue()
        self.recorder = McapRecorder(cfg.record, scenario, FoxgloveConfig(camera_images=cfg.record_images)) if cfg.record else None
        self._rec = BackgroundRecorder(self.recorder) if self.recorder is not None else None
        self.episode = 0
        self.failsafe_holds = 0
        self.schedule_slips = 0  # real-time ticks re-anchored because the sim started them late
        self._session = None
        self._entities: list = []
        self._policies_alive: set[int] = set()
        self._perception_alive: set[int] = set()
        self._shore_alive = False
        self._policy_seen = False  # once any policy announced itself, lockstep waits only for live ones
        self._sn = 0  # source sequence number of what the sim publishes
        self._zid = ""  # this session's Zenoh id: the recorder names its own samples "sim"

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        s = self._session = open_session(self._settings)
        self._zid = str(s.zid())
        k, n = self.keys, self.scenario.n_usv
        self._pub = {(i, st): s.declare_publisher(k.sensor(i, st), **DECISION_QOS) for i in range(n) for st in SENSOR_STREAMS}
        self._pub_truth = s.declare_publisher(k.truth())
        self._pub_clock = s.declare_publisher(k.sim_clock(), **DECISION_QOS)
        self._entities = [
            *self._pub.values(), self._pub_truth, self._pub_clock,
            s.declare_subscriber(k.all_actions(), lambda smp: self._inbox.put(("action", (str(smp.key_expr), smp.payload.to_bytes())))),
            s.declare_subscriber(k.sim_control(), lambda smp: self._inbox.put(("control", smp.payload.to_bytes()))),
            s.liveliness().declare_subscriber(k.alive_all(), lambda smp: self._inbox.put(("alive", (str(smp.key_expr), smp.kind))), history=True),
            s.liveliness().declare_token(k.alive("sim")),
        ]
        if self._rec is not None:
            self._entities.append(s.declare_subscriber(f"{k.root}/**", lambda smp: self._rec.sample(str(smp.key_expr), smp.payload.to_bytes(), _source_zid(smp))))
        log.info("sim: %s, %d vessels, %s mode, run %s", self.scenario.name, n, self.cfg.mode, self.cfg.run)

    def close(self) -> None:
        if self._session is not None:
            self._settle_recording()
            for ent in self._entities:
                ent.undeclare()
            self._session.close()
            self._session = None
        if self._rec is not None:
            self._rec.close()
            if self._rec.backlog_max > 100:
                log.info("sim: the recording's writer fell up to %d records behind the loop", self._rec.backlog_max)

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> list[dict]:
        """Run the configured episodes (or until `stop`); returns each finished episode's metrics."""
        results = []
        self._wait_for_fleet(stop)  # both clocks: the first tick waits for the processes to be up
        while not stop.is_set() and (self.cfg.episodes == 0 or self.episode < self.cfg.episodes):
            if self.episode > 0:
                self.sim.reset()
            self.book = ActionBook(self.scenario.n_usv)
            self.failsafe_holds = 0
            self.schedule_slips = 0
            metrics = self._episode(stop)
            if metrics is None:  # stopped mid-episode: report what it did so far
                m = self.sim.episode_metrics(0)
                print(f"[sim] episode {self.episode} stopped at step {m['steps']}: " + _fmt(m), flush=True)
                break
            metrics.update(episode=self.episode, failsafe_holds=self.failsafe_holds, schedule_slips=self.schedule_slips, **{f"actions_{k}": v for k, v in self.book.counts.items()})
            results.append(metrics)
            print(f"[sim] episode {self.episode}: " + _fmt(metrics), flush=True)
            self.episode += 1
        return results

    def _wait_for_fleet(self, stop: threading.Event) -> None:
        """The first tick waits until every vessel's perception and policy are up (or `fleet_wait_s` passed).

        Otherwise the first ticks of a reproducible run would be failsafe holds of processes
        still importing torch.
        """
        n = self.scenario.n_usv
        deadline = time.monotonic() + self.cfg.fleet_wait_s
        while not stop.is_set() and time.monotonic() < deadline:
            if len(self._policies_alive) >= n and len(self._perception_alive) >= n and (self._shore_alive or not self.cfg.wait_for_shore):
                log.info("sim: all %d vessels up%s; starting", n, " and the shore" if self.cfg.wait_for_shore else "")
                return
            self._handle_inbox(self.sim.step_index)
        if not stop.is_set() and self.cfg.fleet_wait_s > 0:
            log.warning("sim: starting without the whole fleet (%d/%d policies, %d/%d perception up after %.0f s)",
                        len(self._policies_alive), n, len(self._perception_alive), n, self.cfg.fleet_wait_s)  # fmt: skip

    def _episode(self, stop: threading.Event) -> dict | None:
        period = 1.0 / self.cfg.rate
        t0 = time.monotonic()
        done = False
        self._publish(done)
        while not done:
            tick = self.sim.step_index
            tick_start = time.monotonic()
            deadline = (t0 + (tick + 1) * period) if self.cfg.mode == "realtime" else time.monotonic() + self.cfg.deadline_s
            if self.cfg.mode == "realtime" and deadline - tick_start < SLIP_SHARE * period:
                # Started late (the process was starved or stalled): give the tick a full period from now
                # instead of firing the missed ones back to back, which no vessel could answer in time
                # (a stall of a few seconds became tens of all-hold ticks in the soak).
                t0 += tick_start + period - deadline
                deadline = tick_start + period
                self.schedule_slips += 1
                if self.schedule_slips == 1:
                    log.warning("sim: a real-time tick started late; re-anchored the schedule (further slips are only counted)")
            while (now := time.monotonic()) < deadline:
                if stop.is_set():
                    return None
                self._handle_inbox(tick, min(TICK_WAIT_S, deadline - now))  # a sample wakes it at once
                expected = self._policies_alive if self._policy_seen and not self.cfg.wait_for_lost else None
                if self.book.complete(expected):
                    if self.cfg.mode == "lockstep":
                        break
                    if self._rec is not None:
                        self._rec.release()  # the tick's slack: the recorder may write
            if self._rec is not None:
                # Real time: the writer keeps out of the step and the next tick's publications too (it runs in the slack
                # between the last action and the deadline), so the step does not wait on it for the GIL.
                if self.cfg.mode == "realtime":
                    self._rec.hold()
                else:
                    self._rec.release()
            actions, failsafe = self.book.resolve()
            self.failsafe_holds += int(failsafe.sum())
            res = self.sim.step(actions[None])
            done = bool(res.done_B[0] or res.truncated_B[0])
            if self.recorder is not None:
                self._record_applied(tick, actions, res, 1000.0 * (time.monotonic() - tick_start))
            self._publish(done)
        return self.sim.episode_metrics(0)

    def _handle_inbox(self, tick: int, timeout_s: float = POLL_S) -> None:
        try:
            kind, payload = self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            return
        if kind == "action":
            key, payload = payload
            try:
                a = decode(payload, expect=Action)
            except ProtocolError as exc:
                self.book.counts["invalid"] += 1
                if self.book.counts["invalid"] == 1:  # logged once; the count carries the rest
                    log.warning("sim: refused an action frame: %s (further ones are only counted)", exc)
                return
            key_usv = _key_vessel(key)
            if self.book.offer(int(a.usv), int(a.seq), int(a.action), tick, key_usv=key_usv):
                self._t_last_action = time.monotonic()
            if key_usv != int(a.usv) and self.book.counts["forged"] == 1:
                log.warning("sim: refused an action for usv %d published on %s (further ones are only counted)", a.usv, key)
        elif kind == "control":
            self.faults.command(payload)
            while self.faults.errors:
                log.warning("sim: %s", self.faults.errors.pop(0))
        elif kind == "alive":
            key, sample_kind = payload
            service, index = key.split("/")[-2:]
            up = sample_kind == zenoh.SampleKind.PUT
            if service == "policy" and index.isdigit():
                self._policy_seen = True
                (self._policies_alive.add if up else self._policies_alive.discard)(int(index))
            if service == "perception" and index.isdigit():
                (self._perception_alive.add if up else self._perception_alive.discard)(int(index))
            if service == "shore":
                self._shore_alive = up
            if service != "sim":
                log.info("sim: %s %s %s", service, index, "up" if up else "lost")
                if self._rec is not None:
                    name = service if service == "shore" else f"{service}-{index}"
                    self._rec.call(McapRecorder.log, self._record_time(self.sim.time_s), "INFO" if up else "WARNING", name, f"{name} {'up' if up else 'lost'} (liveliness)")

    def _publish(self, done: bool) -> None:
        sim, t = self.sim, self.sim.time_s
        if self._rec is not None and self.cfg.mode == "realtime":
            self._rec.hold()  # the vessels decide now: the recorder waits for the tick's slack
        t_out = time.monotonic()
        for i, msgs in enumerate(sim.sensor_messages_batch(0)):
            for stream, msg in msgs.items():
                if msg is not None and (msg := self.faults.filter(t, i, stream, msg)) is not None:
                    self._put(self._pub[(i, stream)], encode(msg))
        for i, stream, msg in self.faults.due(t):
            self._put(self._pub[(i, stream)], encode(msg))
        truth = sim.truth(0)
        self._put(self._pub_truth, encode(truth))
        self._put(self._pub_clock, encode(Clock(step=sim.step_index, stamp_s=t, episode=self.episode, done=done)))
        self._t_out, self._t_last_action = t_out, None
        heartbeat()  # the container is healthy while its clock advances (services.fleet.health)
        if self._rec is not None:
            t_rec = self._record_time(t)
            self._rec.call(write_truth_views, truth, t_rec, self.scenario.usv_radius, self.scenario.cell_m)
            state = {"step": sim.step_index, "episode": self.episode, "state": sim.global_state()[0].astype(float).tolist()}
            self._rec.call(McapRecorder.write_json, STATE_TOPIC, STATE_SCHEMA["title"], STATE_SCHEMA, state, t_rec)
            self._rec.drain(t_rec, self._zid)

    def _put(self, pub, data: bytes) -> None:
        self._sn += 1
        pub.put(data, source_info=zenoh.SourceInfo(pub.id, self._sn))

    def _record_applied(self, tick: int, actions: np.ndarray, res, tick_ms: float) -> None:
        """What every vessel did at this tick and why (its policy's action, the last one kept, or
        hold), and what the step gave: the shared reward, collisions, done/truncated.

        One record per step with one entry per vessel, so a recording accounts for every step
        of every vessel even when a vessel's actions never arrived; with the entity frames and
        `sim/state` it is also a training input (`services.mixer_trainer.live`).
        """
        source = ["policy" if m == 0 else "kept" if m == 1 else "hold" for m in self.book.missed.tolist()]
        rec = {
            "step": int(tick), "episode": self.episode, "actions": [int(a) for a in actions], "source": source,
            "reward": float(res.reward_B[0]), "collisions": int(res.collisions_B[0]),
            "done": bool(res.done_B[0]), "truncated": bool(res.truncated_B[0]),
            "tick_ms": round(tick_ms, 3),  # wall time from this tick's sensor samples to its last action (or deadline)
            # from the tick's first sensor sample going out to its last on-time action: the decision tick in
            # either mode (in real time `tick_ms` is the period); null when no action came in time
            "last_action_ms": None if self._t_last_action is None else round(1000.0 * (self._t_last_action - self._t_out), 3),
            "schedule_slips": self.schedule_slips,  # real-time ticks of this episode so far that started late (re-anchored)
            "wall_s": round(time.monotonic() - self._t_start, 4),  # the sim's wall clock when the step was applied
        }
        self._rec.call(McapRecorder.write_json, APPLIED_TOPIC, APPLIED_SCHEMA["title"], APPLIED_SCHEMA, rec, self._record_time(self.sim.time_s))

    def _record_time(self, t_s: float) -> float:
        """Recording time: sim time, episodes laid end to end so the log never runs backwards."""
        return record_time_s(self.scenario, self.episode, t_s)

    def _settle_recording(self, quiet_s: float = 0.25, max_s: float = 3.0) -> None:
        """Wait until no sample has arrived for `quiet_s` (at most `max_s`), then write what came.

        The recorder hears the sim's own publications back through the router; on a loaded
        machine the last step's samples can still be in flight when the run ends."""
        if self._rec is None:
            return
        self._rec.release()
        t_end = time.monotonic() + max_s
        while time.monotonic() < t_end and time.monotonic() - self._rec.last_sample_s < quiet_s:
            time.sleep(0.02)
        self._rec.drain(self._record_time(self.sim.time_s), self._zid)


def _source_zid(sample: zenoh.Sample) -> str:
    """The Zenoh id of the session that published `sample` ("" when it came without source info)."""
    info = sample.source_info
    return str(info.source_id.zid) if info is not None else ""


def _key_vessel(key: str) -> int:
    """Vessel index of `fleet/<run>/usv/<i>/action` (-1 if the key names none: then no action matches it)."""
    index = key.rsplit("/", 2)[-2]
    return int(index) if index.isdigit() else -1


def _fmt(metrics: dict) -> str:
    return ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items())


def metrics_summary(results: list[dict]) -> str:
    """One line of mean metrics over episodes, for the final print."""
    if not results:
        return "no episode finished"
    keys = ("coverage_rate", "collisions", "synergy", "path_efficiency", "energy")
    return ", ".join(f"{k}={np.mean([r[k] for r in results]):.3f}" for k in keys)
