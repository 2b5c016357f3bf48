"""Play a fault scenario against a running fleet, clocked by the sim's own clock.

Process faults go to the supervisor (kill, restart, hold a vessel's router down); sensor
faults go to the sim over `Keys.sim_control()`; shore-link faults go to the shore station's
API (`POST /link/{usv}/faults`). Every fault fired or cleared is published on
`Keys.fault_events()` so the recording and the map show it.
"""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from dataclasses import dataclass, field

import zenoh

from protocol import ProtocolError, decode
from protocol.faults import Fault
from protocol.keys import Keys
from protocol.messages import Clock
from services.fleet.supervisor import Supervisor


@dataclass
class FaultLog:
    fired: list[tuple[float, str]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


class FaultPlayer:
    """Fires each fault when the sim clock passes its `at_s`, and clears it at `end_s`."""

    def __init__(
        self, faults: list[Fault], session: zenoh.Session, keys: Keys, sup: Supervisor, shore_api: str | None, api_token: str | None = None,
    ) -> None:
        self.keys, self.session, self.sup, self.shore_api, self.api_token = keys, session, sup, shore_api, api_token
        self._pending = sorted(((f.at_s, "start", f) for f in faults), key=lambda e: e[0])
        self._pending += sorted(((f.end_s, "end", f) for f in faults if f.end_s is not None and f.kind != "link_cut"), key=lambda e: e[0])
        self._pending.sort(key=lambda e: e[0])
        self.log = FaultLog()
        self._episode, self._offset_s, self._last_stamp_s = 0, 0.0, 0.0
        self._events = session.declare_publisher(keys.fault_events())
        self._control = session.declare_publisher(keys.sim_control())
        self._sub = session.declare_subscriber(keys.sim_clock(), zenoh.handlers.FifoChannel(256))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="fault-player", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._sub.undeclare()

    @property
    def done(self) -> bool:
        return not self._pending

    def _loop(self) -> None:
        while not self._stop.is_set():
            sample = self._sub.try_recv()  # polled: a blocking recv cannot be woken from another thread
            if sample is None:
                self._stop.wait(0.02)
                continue
            try:
                clock = decode(sample.payload.to_bytes(), expect=Clock)
            except ProtocolError:
                continue
            self.on_time(self.mission_time(clock))

    def mission_time(self, clock: Clock) -> float:
        """Sim time since the run began: episodes laid end to end (each restarts its own clock at 0)."""
        if clock.episode != self._episode:
            self._offset_s += self._last_stamp_s
            self._episode = clock.episode
        self._last_stamp_s = clock.stamp_s
        return self._offset_s + clock.stamp_s

    def on_time(self, t_s: float) -> None:
        while self._pending and self._pending[0][0] <= t_s:
            _, phase, fault = self._pending.pop(0)
            try:
                self._apply(fault, phase, t_s)
            except Exception as exc:  # noqa: BLE001 - a failed injection is logged, never fatal
                self.log.errors.append(f"{fault.describe()} ({phase}): {exc}")
                print(f"[faults] could not apply {fault.describe()} ({phase}): {exc}", flush=True)

    def _apply(self, f: Fault, phase: str, t_s: float) -> None:
        what = f"{phase} {f.describe()}"
        self.log.fired.append((t_s, what))
        print(f"[faults] t={t_s:.0f} s: {what}", flush=True)
        self._events.put(json.dumps({"t_s": t_s, "phase": phase, **f.to_json()}))
        if f.kind == "kill" and phase == "start":
            self.sup.kill(f.process)
        elif f.kind == "restart" and phase == "start":
            self.sup.kill(f.process, sig=15)
        elif f.kind == "vessel_cut":
            name = f"router-{f.usv}"
            if name not in self.sup.children:
                raise RuntimeError("vessel_cut needs per-vessel routers (fleet up --vessel-routers)")
            self.sup.suspend(name) if phase == "start" else self.sup.resume(name)
        elif f.kind in ("sensor_drop", "sensor_delay"):
            self._control.put(json.dumps({"phase": phase, **f.to_json()}))
        elif f.kind in ("link_cut", "link_degrade"):
            self._post_link(f, phase)

    def _post_link(self, f: Fault, phase: str) -> None:
        if self.shore_api is None:
            raise RuntimeError("link faults need the shore station")
        if f.kind == "link_cut":
            body: dict = {"cut_s": f.duration_s}  # the emulator ends the outage itself
        elif phase == "start":
            body = {"set": dict(f.link)}
        else:
            body = {"restore": True}
        req = urllib.request.Request(
            f"{self.shore_api}/link/{f.usv}/faults", data=json.dumps(body).encode(), method="POST",
            headers={"Content-Type": "application/json", **({"Authorization": f"Bearer {self.api_token}"} if self.api_token else {})},
        )
        try:
            with urllib.request.urlopen(req, timeout=3) as resp:
                resp.read()
        except urllib.error.HTTPError as exc:
            raise RuntimeError(f"shore API said {exc.code}: {exc.read()[:200]!r}") from exc
