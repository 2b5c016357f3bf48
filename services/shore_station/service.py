"""Zenoh wiring of the shore station: frames in, link emulation, picture, map, API, commands out.

Reads:  `Keys.all_beacons()`, `Keys.all_status()` (raw `protocol.beacon` frames, sim stamp in
        the attachment), `Keys.sim_clock()` (`Clock`), `Keys.truth()` (`Truth`, overlay only).
Writes: `Keys.shore_command(i)` (`ShoreCommand`, after the downlink emulator),
        liveliness token `Keys.alive("shore")`.
Subscribers use FIFO/ring channels drained by one loop thread; nothing blocks in a callback.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from dataclasses import dataclass, field

import zenoh

from protocol.beacon import parse_stamp_attachment
from protocol.codec import decode
from protocol.errors import ProtocolError
from protocol.keys import Keys, parse_usv
from protocol.messages import Clock, Truth
from services.shore_station.access import Gate, allowed_hosts, is_loopback, resolve_token
from services.shore_station.link import FaultEvent
from services.shore_station.station import Station, StationConfig
from services.transport import DECISION_QOS, ZenohSettings, heartbeat, open_session


@dataclass(frozen=True)
class ServiceOptions:
    """Where the station listens and what it talks to."""

    zenoh: ZenohSettings
    run: str = "default"
    station: StationConfig = field(default_factory=StationConfig)
    faults: tuple[FaultEvent, ...] = ()
    map_host: str = "127.0.0.1"
    map_port: int | None = 8080
    """None: no map (benchmarks of the bare picture)."""
    api_host: str = "127.0.0.1"
    api_port: int | None = 8000
    """None: no API."""
    loop_period_s: float = 0.02
    """Loop tick: 50 Hz keeps the emulated latency honest to ~20 ms of wall time."""
    token: str | None = None
    """The operator token; None: `FLEET_API_TOKEN`, or a random one printed at start (`access.resolve_token`)."""
    allow_hosts: tuple[str, ...] = ()
    """Host header names accepted beyond loopback and the bound address (e.g. the machine's name when sharing)."""


class ShoreService:
    """`with ShoreService(opts) as svc: svc.run(stop_event)` — or call `svc.step()` yourself."""

    def __init__(self, opts: ServiceOptions, wall=time.monotonic) -> None:
        self.opts = opts
        self.wall = wall
        self.keys = Keys(opts.run)
        self.station = Station(opts.station)
        for ev in opts.faults:
            self.station.links.apply(ev)
        self.session: zenoh.Session | None = None
        self.map = None
        self.api_server = None
        self.api_url: str | None = None
        self.errors: dict[str, int] = {}
        self.token, self.token_generated = (opts.token, False) if opts.token else resolve_token()
        self.gate = Gate(self.token, open_reads=is_loopback(opts.api_host))

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> ShoreService:
        self.session = open_session(self.opts.zenoh)
        try:
            s, k = self.session, self.keys
            self._beacons = s.declare_subscriber(k.all_beacons(), zenoh.handlers.FifoChannel(8192))
            self._status = s.declare_subscriber(k.all_status(), zenoh.handlers.FifoChannel(1024))
            self._clock = s.declare_subscriber(k.sim_clock(), zenoh.handlers.RingChannel(64))
            self._truth = s.declare_subscriber(k.truth(), zenoh.handlers.RingChannel(2))
            self._alive = s.liveliness().declare_subscriber(k.alive_all(), zenoh.handlers.FifoChannel(1024), history=True)
            self._faults = s.declare_subscriber(k.fault_events(), zenoh.handlers.FifoChannel(256))
            self._pubs = {i: s.declare_publisher(k.shore_command(i), **DECISION_QOS) for i in range(self.station.n_usv)}
            if self.opts.map_port is not None:
                from services.shore_station.map import ShoreMap

                self.map = ShoreMap(self.station, self.opts.map_host, self.opts.map_port, wall=self.wall, gate=self.gate,
                                    allow_hosts=self.opts.allow_hosts)  # fmt: skip
            if self.opts.api_port is not None:
                self._start_api()
            # Alive only once the API listens: a lockstep sim told to wait for the shore (`--wait-for-shore`) starts
            # then, so a link fault played at t = 6 s finds an API to take it (in a fast lockstep run it was refused
            # and lost: the shore was still starting).
            self._token = s.liveliness().declare_token(k.alive("shore"))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.api_server is not None:
            self.api_server.should_exit = True
            self._api_thread.join(timeout=5)
            self.api_server = None
        if self.map is not None:
            self.map.close()
            self.map = None
        if self.session is not None:
            self.session.close()
            self.session = None

    def _start_api(self) -> None:
        from services.shore_station.api import create_app, serve_in_thread

        # The API and the map share the gate's counters; each has the Host allow-list of its own bind address.
        api_gate = self.gate.for_hosts(allowed_hosts(self.opts.api_host, self.opts.allow_hosts))
        app = create_app(self.station, gate=api_gate, wall=self.wall, zenoh_ok=lambda: self.session is not None,
                         map_url=self.map.url if self.map else None)  # fmt: skip
        self.api_server, self._api_thread, self.api_url = serve_in_thread(app, self.opts.api_host, self.opts.api_port)

    # ---------------------------------------------------------------- loop
    def step(self) -> int:
        """Drain the subscribers, advance the links, publish commands, refresh the map. Returns frames taken."""
        st, wall = self.station, self.wall()
        n = 0
        while (sample := self._clock.try_recv()) is not None:
            try:
                st.on_clock(decode(sample.payload.to_bytes(), Clock), wall)
            except ProtocolError as exc:
                self._count(exc)
        while (sample := self._truth.try_recv()) is not None:
            try:
                st.on_truth(decode(sample.payload.to_bytes(), Truth), wall)
            except ProtocolError as exc:
                self._count(exc)
        while (sample := self._alive.try_recv()) is not None:
            parts = str(sample.key_expr).split("/")
            if len(parts) >= 2 and parts[-1].isdigit():
                st.on_alive(parts[-2], int(parts[-1]), sample.kind == zenoh.SampleKind.PUT, wall)
        while (sample := self._faults.try_recv()) is not None:
            try:
                event = json.loads(sample.payload.to_bytes())
            except ValueError as exc:
                self._count(exc)
                continue
            if isinstance(event, dict):
                st.on_fault_event(event)
        for sub in (self._beacons, self._status):
            while (sample := sub.try_recv()) is not None:
                n += 1
                try:
                    usv = parse_usv(str(sample.key_expr))
                except ValueError as exc:
                    self._count(exc)
                    continue
                att = sample.attachment
                stamp = parse_stamp_attachment(att.to_bytes() if att is not None else None)
                st.on_uplink(usv, sample.payload.to_bytes(), stamp, wall)
                heartbeat()  # the container is healthy while it hears the vessels (services.fleet.health)
        for usv, frame in st.tick(wall):
            if usv in self._pubs:
                self._pubs[usv].put(frame)
        if self.map is not None:
            self.map.update(wall)
        return n

    def _count(self, exc: Exception) -> None:
        kind = type(exc).__name__
        self.errors[kind] = self.errors.get(kind, 0) + 1

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            t0 = time.monotonic()
            self.step()
            stop.wait(max(0.0, self.opts.loop_period_s - (time.monotonic() - t0)))


def serve(opts: ServiceOptions) -> int:
    """Run until SIGINT/SIGTERM, printing the map and API URLs."""
    logging.basicConfig(level=logging.WARNING, format="shore: %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with ShoreService(opts) as svc:
        # Like Jupyter: a token made here is printed in the URL; one from FLEET_API_TOKEN is never echoed.
        tail = f"/?token={svc.token}" if svc.token_generated else "/?token=$FLEET_API_TOKEN"
        print(f"shore: map  {svc.map.url + tail if svc.map else '(off)'}", flush=True)
        print(f"shore: API  {svc.api_url or '(off)'}  (OpenAPI at {svc.api_url}/docs; POSTs need "
              f"'Authorization: Bearer <token>')", flush=True)  # fmt: skip
        print(f"shore: {svc.station.n_usv} vessels, run {opts.run!r}, router {', '.join(opts.zenoh.connect)}", flush=True)
        svc.run(stop)
    print("shore: stopped", flush=True)
    return 0
