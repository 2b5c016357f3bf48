"""Shore link and station benchmark: uplink bytes/s per vessel, beacon-to-map latency, station CPU per vessel.

    .venv/bin/python benchmarks/shore.py [--quick]

1. Uplink budget per vessel: the payload the onboard reporter emits, the same on the emulated
   radio (+ IPv4/UDP per frame), and Zenoh over TCP measured through a byte-counting proxy
   between a fake vessel's session and the router (plus an estimate of 52 B of IPv4+TCP
   headers, with timestamps, per TCP segment read), in real time so keep-alives count.
   Baseline: the 5 kbit/s cap.
2. Beacon-to-map latency on loopback: wall time from a fake vessel's put to the map redraw
   that shows that fix (link latency/jitter set to 0, so what remains is Zenoh, the 61 ms
   emulated airtime of a 38 B frame at 5 kbit/s, the 50 Hz loop and the 2 Hz map refresh). A
   sim clock tick (1 s of sim time per second) goes out with each round of beacons, as in a fleet.
   Baseline in the same run: beacon-to-picture (the same path, stopping at the picture).
3. Station CPU per vessel with 8, 32, 128 simulated vessels (station in its own process, map
   on, no browser): (CPU share with traffic - CPU share idle) / vessels, idle measured in the
   same run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from protocol.beacon import (  # noqa: E402
    BEACON_BYTES,
    STATUS_BYTES,
    Mode,
    stamp_attachment,  # noqa: E402
)
from protocol.keys import Keys  # noqa: E402
from services.policy.onboard import OnboardReporter  # noqa: E402
from services.shore_station.fake import entity_frame as make_frame  # noqa: E402
from services.shore_station.link import LinkParams  # noqa: E402
from services.shore_station.service import ServiceOptions, ShoreService  # noqa: E402
from services.shore_station.station import StationConfig  # noqa: E402
from services.transport import (  # noqa: E402
    LEASE_MS,
    ZenohSettings,
    client_settings,
    open_session,
    router_settings,
)
from tests.net import free_tcp_port  # noqa: E402

CAP_BPS = 5000.0
TCP_IP_HEADER_B = 52  # IPv4 20 + TCP 20 + timestamps option 12


class CountingProxy:
    """TCP proxy on loopback counting bytes and reads client->server (the vessel's uplink)."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.up_bytes = 0
        self.up_reads = 0
        self.lock = threading.Lock()
        self.stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.sock.settimeout(0.2)
        while not self.stop.is_set():
            try:
                client, _ = self.sock.accept()
            except TimeoutError:
                continue
            server = socket.create_connection(("127.0.0.1", self.target_port))
            threading.Thread(target=self._pump, args=(client, server, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(server, client, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, count: bool) -> None:
        try:
            while data := src.recv(65536):
                if count:
                    with self.lock:
                        self.up_bytes += len(data)
                        self.up_reads += 1
                dst.sendall(data)
        except OSError:
            pass

    def snapshot(self) -> tuple[int, int]:
        with self.lock:
            return self.up_bytes, self.up_reads


def bench_bytes(seconds: float) -> dict:
    rep = OnboardReporter(0)
    frames = []
    for k in range(300):  # 600 s of sim time at a 2 s decision step
        frames += rep.step(make_frame(0, 2.0 * k, 50 + k, 50), mode=Mode.COVERAGE, coverage=0.2, bundle="ggt-v1")
    sim_s = 600.0
    payload_bps = 8 * sum(len(o.frame) for o in frames) / sim_s
    radio_bps = 8 * sum(len(o.frame) + LinkParams().overhead_bytes for o in frames) / sim_s

    out = {
        "payload_bps": payload_bps,
        "radio_bps_ipv4_udp": radio_bps,
        "cap_bps": CAP_BPS,
        "frame_bytes": {"beacon": BEACON_BYTES, "status": STATUS_BYTES},
        "zenoh": {lease: _zenoh_uplink(seconds, lease) for lease in (LEASE_MS, 10_000)},
    }
    return out


def _zenoh_uplink(seconds: float, lease_ms: int) -> dict:
    """Bytes a vessel's Zenoh client sends to the router for its beacons + status, keep-alives included."""
    port = free_tcp_port()
    router = open_session(router_settings(f"tcp/127.0.0.1:{port}"))
    proxy = CountingProxy(port)
    keys = Keys("bench")
    try:
        # Zenoh only sends what some subscriber wants: the shore's subscriptions sit on the router side.
        with open_session(client_settings(f"tcp/127.0.0.1:{port}")) as shore, open_session(
            ZenohSettings(connect=(f"tcp/127.0.0.1:{proxy.port}",), lease_ms=lease_ms)
        ) as vessel:
            got_b = shore.declare_subscriber(keys.all_beacons(), zenoh.handlers.FifoChannel(4096))
            got_s = shore.declare_subscriber(keys.all_status(), zenoh.handlers.FifoChannel(4096))
            beacon_pub, status_pub = vessel.declare_publisher(keys.beacon(0)), vessel.declare_publisher(keys.status(0))
            time.sleep(1.5)  # session set-up and interest declarations are not steady-state
            b0, r0 = proxy.snapshot()
            t0 = time.monotonic()
            rep = OnboardReporter(0)
            k, sent = 0, 0
            while (now := time.monotonic() - t0) < seconds:
                for o in rep.step(make_frame(0, now, 50 + now, 50), mode=Mode.COVERAGE, coverage=0.2, bundle="ggt-v1"):
                    (beacon_pub if o.kind == "beacon" else status_pub).put(o.frame, attachment=stamp_attachment(o.stamp_s))
                    sent += 1
                k += 1
                time.sleep(max(0.0, k * 1.0 - (time.monotonic() - t0)))
            elapsed = time.monotonic() - t0
            b1, r1 = proxy.snapshot()
            time.sleep(0.3)
            received = sum(1 for _ in iter(got_b.try_recv, None)) + sum(1 for _ in iter(got_s.try_recv, None))
    finally:
        proxy.stop.set()
        router.close()
    return {
        "lease_ms": lease_ms,
        "frames_sent": sent,
        "frames_received_by_shore": received,
        "tcp_payload_bps": 8 * (b1 - b0) / elapsed,
        "tcp_ip_bps": 8 * ((b1 - b0) + TCP_IP_HEADER_B * (r1 - r0)) / elapsed,
        "tcp_segments_per_s": (r1 - r0) / elapsed,
        "measured_s": elapsed,
    }


def bench_latency(seconds: float, n_usv: int = 4) -> dict:
    from protocol.codec import encode
    from protocol.messages import Clock

    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = open_session(router_settings(endpoint))
    keys = Keys("benchlat")
    opts = ServiceOptions(zenoh=client_settings(endpoint), run="benchlat", map_port=0, api_port=None,
                          station=StationConfig(n_usv=n_usv, link=LinkParams(latency_s=0.0, jitter_s=0.0)))  # fmt: skip
    stop = threading.Event()
    try:
        with ShoreService(opts) as svc, open_session(client_settings(endpoint)) as vessel:
            svc.station.delivered_log = []
            svc.map.shown_log = []
            pubs = [vessel.declare_publisher(keys.beacon(i)) for i in range(n_usv)]
            loop = threading.Thread(target=svc.run, args=(stop,), daemon=True)
            loop.start()
            time.sleep(0.5)
            reps = [OnboardReporter(i) for i in range(n_usv)]
            t0 = time.monotonic()
            sent: dict[tuple[int, float], float] = {}
            k = 0
            while k < seconds:
                time.sleep(max(0.0, t0 + k + 0.37 * (k % 3) / 3 - time.monotonic()))  # vary the phase vs the map tick
                now = float(k)
                vessel.put(keys.sim_clock(), encode(Clock(step=k, stamp_s=now, episode=0, done=False)))
                for i, rep in enumerate(reps):
                    for o in rep.step(make_frame(i, now, 50 + now, 40 + 30 * i), mode=Mode.COVERAGE, coverage=0.2, bundle="b"):
                        if o.kind == "beacon":
                            sent[(i, o.stamp_s)] = time.monotonic()
                            pubs[i].put(o.frame, attachment=stamp_attachment(o.stamp_s))
                k += 1
            time.sleep(1.5)
            stop.set()
            loop.join(timeout=5)
            shown = [(u, fs, w) for u, fs, w in svc.map.shown_log if (u, fs) in sent]
            delivered = [(u, fs, w) for u, fs, w in svc.station.delivered_log if (u, fs) in sent]
    finally:
        router.close()
    to_map = np.array([w - sent[(u, fs)] for u, fs, w in shown]) * 1000
    to_pic = np.array([w - sent[(u, fs)] for u, fs, w in delivered]) * 1000
    return {
        "beacons_sent": len(sent),
        "beacons_shown": len(shown),
        "map_p50_ms": float(np.percentile(to_map, 50)),
        "map_p99_ms": float(np.percentile(to_map, 99)),
        "picture_p50_ms": float(np.percentile(to_pic, 50)),
        "picture_p99_ms": float(np.percentile(to_pic, 99)),
    }


def _fleet_publisher(endpoint: str, run: str, n_usv: int, stop: threading.Event) -> None:
    from protocol.codec import encode
    from protocol.messages import Clock

    keys = Keys(run)
    with open_session(client_settings(endpoint)) as s:
        reps = [OnboardReporter(i) for i in range(n_usv)]
        bp = [s.declare_publisher(keys.beacon(i)) for i in range(n_usv)]
        sp = [s.declare_publisher(keys.status(i)) for i in range(n_usv)]
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            now = 2.0 * k
            s.put(keys.sim_clock(), encode(Clock(step=k, stamp_s=now, episode=0, done=False)))
            for i, rep in enumerate(reps):
                x = 20 + (now * 1.5 + 7 * i) % 260
                y = 20 + (11 * i) % 260
                for o in rep.step(make_frame(i, now, x, y, vx=1.5), mode=Mode.COVERAGE, coverage=0.2, bundle="ggt-v1"):
                    (bp[i] if o.kind == "beacon" else sp[i]).put(o.frame, attachment=stamp_attachment(o.stamp_s))
            k += 1
            stop.wait(max(0.0, t0 + 2.0 * k - time.monotonic()))


def _cpu_share(proc: psutil.Process, seconds: float) -> float:
    c0, t0 = proc.cpu_times(), time.monotonic()
    time.sleep(seconds)
    c1, t1 = proc.cpu_times(), time.monotonic()
    return ((c1.user + c1.system) - (c0.user + c0.system)) / (t1 - t0)


def bench_cpu(sizes: list[int], warm_s: float, window_s: float) -> dict:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = open_session(router_settings(endpoint))
    out: dict = {"window_s": window_s, "sizes": {}}
    try:
        for n in [0, *sizes]:
            run = f"benchcpu{n}"
            station = subprocess.Popen(
                [sys.executable, "-m", "services.shore_station", "--n-usv", str(max(n, 8)), "--router", endpoint,
                 "--run", run, "--map-port", "0", "--api-port", "-1"],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                env={**os.environ, "OMP_NUM_THREADS": "1"},
            )  # fmt: skip
            for line in station.stdout:  # wait until it is up (imports and servers take seconds)
                if "vessels, run" in line:
                    break
            threading.Thread(target=station.stdout.read, daemon=True).start()
            stop = threading.Event()
            pub = threading.Thread(target=_fleet_publisher, args=(endpoint, run, n, stop), daemon=True) if n else None
            try:
                proc = psutil.Process(station.pid)
                time.sleep(warm_s)
                if pub:
                    pub.start()
                    time.sleep(warm_s)
                share = _cpu_share(proc, window_s)
            finally:
                stop.set()
                if pub:
                    pub.join(timeout=10)
                station.terminate()
                station.wait(timeout=20)
            out["sizes"][n] = {"cpu_share": share}
            print(f"  cpu: {n:4d} vessels -> {100 * share:.1f} % of a core", flush=True)
    finally:
        router.close()
    idle = out["sizes"][0]["cpu_share"]
    out["idle_cpu_share"] = idle
    for n in sizes:
        d = out["sizes"][n]
        d["per_vessel_pct_core"] = 100 * (d["cpu_share"] - idle) / n
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter windows (noisier numbers)")
    args = ap.parse_args()
    scale = 0.5 if args.quick else 1.0
    print("shore benchmark: uplink bytes ...", flush=True)
    b = bench_bytes(20 * scale)
    print("shore benchmark: beacon-to-map latency ...", flush=True)
    lat = bench_latency(int(30 * scale))
    print("shore benchmark: station CPU ...", flush=True)
    cpu = bench_cpu([8, 32, 128], warm_s=4 * scale, window_s=12 * scale)
    result = {"bytes": b, "latency": lat, "cpu": cpu, "cpu_count": psutil.cpu_count(), "load_avg": os.getloadavg()}

    print()
    print("| uplink per vessel                                    | bit/s  | share of 5 kbit/s |")
    print("|------------------------------------------------------|--------|-------------------|")
    rows = [("payload (beacon 10 B @1 Hz, status 42 B @0.1 Hz)", b["payload_bps"]),
            ("emulated radio (+28 B IPv4/UDP per frame)", b["radio_bps_ipv4_udp"])]  # fmt: skip
    for lease, z in b["zenoh"].items():
        rows += [(f"Zenoh/TCP payload, lease {lease} ms (measured)", z["tcp_payload_bps"]),
                 (f"  + 52 B IPv4/TCP per segment ({z['tcp_segments_per_s']:.1f} seg/s)", z["tcp_ip_bps"])]  # fmt: skip
    for name, v in rows:
        print(f"| {name:<52} | {v:6.0f} | {v / CAP_BPS:17.1%} |")
    print(f"| {'baseline: link cap':<52} | {CAP_BPS:6.0f} | {1:17.0%} |")
    print()
    print("| latency (loopback, link latency 0)   | p50 ms | p99 ms |")
    print("|--------------------------------------|--------|--------|")
    print(f"| baseline: beacon -> picture          | {lat['picture_p50_ms']:6.0f} | {lat['picture_p99_ms']:6.0f} |")
    print(f"| beacon -> map redraw                 | {lat['map_p50_ms']:6.0f} | {lat['map_p99_ms']:6.0f} |")
    print()
    print("| vessels | station CPU (% core) | per vessel (% core, minus idle) |")
    print("|---------|----------------------|---------------------------------|")
    print(f"| idle (baseline) | {100 * cpu['idle_cpu_share']:.1f} | - |")
    for n in (8, 32, 128):
        d = cpu["sizes"][n]
        print(f"| {n:7d} | {100 * d['cpu_share']:20.1f} | {d['per_vessel_pct_core']:31.2f} |")
    out = ROOT / "benchmarks" / "results" / "shore.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=lambda o: o if not isinstance(o, float) or math.isfinite(o) else None))
    print(f"\nwrote {out}")
    ok = all(z["tcp_ip_bps"] < CAP_BPS for z in b["zenoh"].values())
    print("uplink under 5 kbit/s incl. headers:", "yes" if ok else "NO")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
