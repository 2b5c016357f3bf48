"""The station over a real Zenoh router: a fake vessel's beacons reach the picture and the API; commands go out."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request

import pytest
import zenoh

from protocol.beacon import Mode, stamp_attachment
from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import Clock, Command, ShoreCommand
from services.policy.onboard import OnboardReporter
from services.shore_station.fake import entity_frame as make_frame
from services.shore_station.link import LinkParams
from services.shore_station.service import ServiceOptions, ShoreService
from services.shore_station.station import StationConfig
from services.transport import client_settings


def test_fake_vessel_beacons_over_a_router_reach_the_picture_and_commands_come_back(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    opts = ServiceOptions(
        zenoh=client_settings(zenoh_router), run=run_name, map_port=None, api_port=0,
        station=StationConfig(n_usv=2, link=LinkParams(latency_s=0.1, jitter_s=0.0)),
    )  # fmt: skip
    commands = zenoh_client.declare_subscriber(keys.shore_command(1), zenoh.handlers.FifoChannel(16))
    alive = zenoh_client.liveliness().declare_subscriber(keys.alive("shore"), history=True)
    stop = threading.Event()
    with ShoreService(opts) as svc:
        loop = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        loop.start()
        try:
            rep = OnboardReporter(1)
            for k in range(15):  # 30 s of sim time at 10x: a tick every 0.2 s of wall time
                t = 2.0 * k
                zenoh_client.put(keys.sim_clock(), encode(Clock(step=k, stamp_s=t, episode=0, done=False)))
                for o in rep.step(make_frame(1, t, 50 + t, 60), mode=Mode.COVERAGE, coverage=0.1, bundle="ggt-v7"):
                    key = keys.beacon(1) if o.kind == "beacon" else keys.status(1)
                    zenoh_client.put(key, o.frame, attachment=stamp_attachment(o.stamp_s))
                time.sleep(0.2)
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                with svc.station.lock:
                    v = svc.station.picture.vessel(1, svc.station.clock.now(time.monotonic()))
                if v.counters.received >= 28:
                    break
                time.sleep(0.05)
            assert v.state == "live" and v.counters.received >= 28 and v.counters.lost <= 1
            assert abs(v.fix_x - (50 + v.fix_s)) <= 0.5 and v.status.bundle == "ggt-v7"
            fleet = json.loads(urllib.request.urlopen(f"{svc.api_url}/fleet", timeout=5).read())
            assert fleet["vessels"][1]["state"] == "live" and fleet["vessels"][0]["state"] == "unknown"

            bare = urllib.request.Request(f"{svc.api_url}/vessels/1/command", data=b'{"command": "hold"}',
                                          headers={"Content-Type": "application/json"}, method="POST")  # fmt: skip
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(bare, timeout=5)
            assert refused.value.code == 401
            req = urllib.request.Request(f"{svc.api_url}/vessels/1/command", data=b'{"command": "return"}', method="POST",
                                         headers={"Content-Type": "application/json", "Authorization": f"Bearer {svc.token}"})  # fmt: skip
            assert urllib.request.urlopen(req, timeout=5).status == 202
            zenoh_client.put(keys.sim_clock(), encode(Clock(step=16, stamp_s=32.0, episode=0, done=False)))
            sample = commands.recv()
            msg = decode(sample.payload.to_bytes(), ShoreCommand)
            assert (msg.usv, msg.command) == (1, Command.RETURN_TO_START)
            token = alive.recv()
            assert str(token.key_expr) == keys.alive("shore")
        finally:
            stop.set()
            loop.join(timeout=5)


def test_process_restarts_and_fault_events_reach_the_station(zenoh_router, zenoh_client, run_name):
    keys = Keys(run_name)
    opts = ServiceOptions(zenoh=client_settings(zenoh_router), run=run_name, map_port=None, api_port=0, station=StationConfig(n_usv=2))
    stop = threading.Event()
    with ShoreService(opts) as svc:
        loop = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        loop.start()
        try:
            token = zenoh_client.liveliness().declare_token(keys.alive("policy", 1))
            time.sleep(0.3)
            token.undeclare()
            time.sleep(0.3)
            token = zenoh_client.liveliness().declare_token(keys.alive("policy", 1))
            zenoh_client.put(keys.fault_events(), json.dumps({"t_s": 8.0, "phase": "start", "kind": "kill", "process": "policy-1"}))
            zenoh_client.put(keys.fault_events(), b"not json")
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and not svc.station.processes_of(1).get("policy", {}).get("restarts"):
                time.sleep(0.05)
            vessel = json.loads(urllib.request.urlopen(f"{svc.api_url}/vessels/1", timeout=5).read())
            assert vessel["processes"]["policy"]["up"] is True
            assert vessel["processes"]["policy"]["restarts"] == 1 and vessel["processes"]["policy"]["downs"] == 1
            fleet = json.loads(urllib.request.urlopen(f"{svc.api_url}/fleet", timeout=5).read())
            assert fleet["fault_events"] == [{"t_s": 8.0, "phase": "start", "kind": "kill", "process": "policy-1"}]
            assert svc.errors.get("JSONDecodeError") == 1
            token.undeclare()
        finally:
            stop.set()
            loop.join(timeout=5)
