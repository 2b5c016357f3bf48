"""A fleet across hosts: the host plan, join bundles, the delaying relay, the ACL between routers, and a
three-host fleet in network namespaces that rides out a killed process, a killed router and a cut link.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh

from protocol import ProtocolError, decode
from protocol.faults import parse_faults
from protocol.keys import Keys
from protocol.messages import Clock
from services.fleet.acl import write_credentials
from services.fleet.hosts import (
    HOST_FILE,
    JoinPlan,
    LabFleet,
    NamespaceLab,
    RemoteHost,
    acl_fingerprint,
    faults_off_host,
    format_vessels,
    join_router_config,
    lab_unavailable,
    parse_remote_host,
    parse_vessels,
    read_bundle,
    rule_set,
    write_bundles,
)
from services.fleet.relay import Relay
from services.fleet.topology import FleetOptions, fleet_topology
from services.transport import ZenohSettings, open_session, read_credentials
from tests.e2e import ROOT, read_recording, wait_for
from tests.net import free_tcp_port

PLAN = (RemoteHost("b", (2, 3)), RemoteHost("c", shore=True))


def _plan(run: str, hub_zid: str = "a1b2c3d4e5f60718293a4b5c6d7e8f90") -> JoinPlan:
    rules = rule_set(4, run, False, False, PLAN)
    return JoinPlan(
        host="", run=run, n_usv=4, vessels=(), shore=False, scenario="simple", overrides=("n_usv=4",), seed=3,
        bundle="baseline:boustrophedon", mode="lockstep", record=False, vessel_routers=False, remote_hosts=PLAN,
        hub_zid=hub_zid, acl_sha256=acl_fingerprint(rules),
    )  # fmt: skip


def _hub_secrets(tmp_path: Path, plan: JoinPlan) -> tuple[Path, dict[str, str]]:
    from services.fleet.acl import users

    secrets = tmp_path / "secrets"
    creds = write_credentials(secrets, users(plan.n_usv) + [h.user for h in plan.remote_hosts])
    write_bundles(secrets, creds, "the-token", plan)
    return secrets, creds


# ------------------------------------------------------------------ the plan and the bundles
def test_remote_host_roles_parse_and_bad_ones_say_why():
    assert parse_remote_host("b=vessels:4-7", 8) == RemoteHost("b", (4, 5, 6, 7))
    assert parse_remote_host("d=shore+vessels:2,5", 8) == RemoteHost("d", (2, 5), shore=True)
    assert parse_vessels("0-1,3", 4) == (0, 1, 3) and format_vessels((0, 1, 3, 5, 6)) == "0-1,3,5-6"
    for text, why in [("B=shore", "NAME=ROLE"), ("b=sim", "must be shore or vessels"), ("b=vessels:3-9", "within 0-7"),
                      ("b=vessels:x", "indices or ranges"), ("b=vessels:1,1", "twice")]:  # fmt: skip
        with pytest.raises(ValueError, match=why):
            parse_remote_host(text, 8)


def test_the_sim_host_runs_what_no_other_host_was_given():
    from services.fleet.hosts import check_plan, local_vessels

    assert local_vessels(4, PLAN) == (0, 1)
    with pytest.raises(ValueError, match="vessel 3 is given to host b and to host d"):
        check_plan((*PLAN, RemoteHost("d", (3,))))
    names = [s.name for s in fleet_topology(FleetOptions(n_usv=4, vessels=(0, 1), shore=False))]
    assert names == ["sim", "perception-0", "policy-0", "perception-1", "policy-1"]
    joined = fleet_topology(FleetOptions(n_usv=4, vessels=(2, 3), shore=False, sim=False, host="b", secrets_dir="/s"))
    assert [s.name for s in joined] == ["router-b", "perception-2", "policy-2", "perception-3", "policy-3"]
    assert joined[0].identity == "host-b" and joined[0].args[:2] == ("--config", "/s/router.json5")


def test_a_fault_file_may_name_only_what_the_sim_host_runs():
    faults = parse_faults({"faults": [
        {"at_s": 1, "kind": "kill", "process": "policy-0"}, {"at_s": 2, "kind": "kill", "process": "policy-3"},
        {"at_s": 3, "kind": "sensor_drop", "usv": 3, "stream": "sonar", "duration_s": 5},
        {"at_s": 4, "kind": "link_cut", "usv": 0, "duration_s": 5}, {"at_s": 5, "kind": "vessel_cut", "usv": 2, "duration_s": 5},
    ]}, n_usv=4)  # fmt: skip
    problems = faults_off_host(faults, 4, PLAN)
    assert len(problems) == 3, problems
    assert "kill policy-3" in problems[0] and "vessel 3 runs on another host" in problems[0]
    assert "shore" in problems[1] and "vessel 2" in problems[2]


def test_a_join_bundle_holds_only_its_hosts_credentials(tmp_path, run_name):
    plan = _plan(run_name)
    secrets, creds = _hub_secrets(tmp_path, plan)
    b, c = secrets / "hosts" / "b", secrets / "hosts" / "c"
    assert sorted(p.name for p in b.iterdir()) == sorted(
        ["credentials.txt", HOST_FILE, "host-b.cred", *(f"{k}{i}.cred" for i in (2, 3) for k in ("perception", "policy"))]
    )
    assert (b / "credentials.txt").read_text().count("\n") == 4 and "host-b" not in (b / "credentials.txt").read_text()
    assert (c / "api-token").read_text().strip() == "the-token" and not (b / "api-token").exists()
    assert oct(b.stat().st_mode & 0o777) == "0o700" and all(oct(p.stat().st_mode & 0o777) == "0o600" for p in b.iterdir())
    assert read_credentials(b / "host-b.cred") == ("host-b", creds["host-b"])
    got = read_bundle(b)
    assert got.me == RemoteHost("b", (2, 3)) and got.run == run_name and got.remote_hosts == PLAN and got.overrides == ("n_usv=4",)
    (c / "api-token").unlink()
    with pytest.raises(ValueError, match="lacks api-token"):
        read_bundle(c)
    (b / "policy3.cred").unlink()
    with pytest.raises(ValueError, match="lacks policy3.cred"):
        read_bundle(b)
    with pytest.raises(ValueError, match="not a join bundle"):
        read_bundle(tmp_path)


def test_a_joining_host_refuses_a_rule_set_other_than_the_hubs(tmp_path, run_name):
    plan = _plan(run_name)
    secrets, _ = _hub_secrets(tmp_path, plan)
    conf = join_router_config(read_bundle(secrets / "hosts" / "b"), secrets / "hosts" / "b", "tcp/127.0.0.1:7447", "tcp/10.0.0.1:7447")
    acl = conf["access_control"]
    assert {s["id"] for s in acl["subjects"]} == {"perception2", "policy2", "perception3", "policy3", "upstream"}
    assert conf["connect"]["endpoints"] == ["tcp/10.0.0.1:7447"] and conf["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    raw = json.loads((secrets / "hosts" / "b" / HOST_FILE).read_text())
    raw["record"] = True  # the hub's sim records: a different rule set
    (secrets / "hosts" / "b" / HOST_FILE).write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="different ACL"):
        join_router_config(read_bundle(secrets / "hosts" / "b"), secrets / "hosts" / "b", "tcp/127.0.0.1:7447", "tcp/10.0.0.1:7447")


def test_fleet_up_join_refuses_options_that_belong_to_the_sim_host(tmp_path, run_name):
    plan = _plan(run_name)
    secrets, _ = _hub_secrets(tmp_path, plan)
    cmd = [sys.executable, "-m", "services.fleet", "up", "--join", "tcp/127.0.0.1:1", "--secrets", str(secrets / "hosts" / "b")]
    r = subprocess.run([*cmd, "--n-usv", "8"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--n-usv come from the sim host" in r.stderr
    r = subprocess.run([*cmd, "--dry-run"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert [p["name"] for p in json.loads(r.stdout)] == ["router-b", "perception-2", "policy-2", "perception-3", "policy-3"]


# ------------------------------------------------------------------ the relay
def test_relay_delays_each_way_keeps_order_counts_bytes_and_cuts():
    srv = socket.create_server(("127.0.0.1", 0))

    def echo() -> None:
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            with conn:
                while data := conn.recv(65536):
                    conn.sendall(data)

    threading.Thread(target=echo, daemon=True).start()
    with Relay("127.0.0.1:0", f"127.0.0.1:{srv.getsockname()[1]}", delay_ms=40) as relay:
        with socket.create_connection(("127.0.0.1", relay.port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t0 = time.perf_counter()
            for k in range(50):  # pipelined: 50 chunks take one round trip, not 50
                c.sendall(b"%03d" % k)
                time.sleep(0.001)
            got = b""
            while len(got) < 150:
                got += c.recv(4096)
            rtt_ms = 1000 * (time.perf_counter() - t0)
            assert got == b"".join(b"%03d" % k for k in range(50))
            assert 80 <= rtt_ms < 80 + 50 + 400, rtt_ms
            relay.cut()
            assert c.recv(10) == b""  # the carried connection is dropped
        with socket.create_connection(("127.0.0.1", relay.port)) as c2:
            assert c2.recv(10) == b""  # and a new one refused while cut
        relay.restore()
        with socket.create_connection(("127.0.0.1", relay.port)) as c3:
            c3.sendall(b"back")
            assert c3.recv(10) == b"back"
        assert relay.stats.bytes_forward == relay.stats.bytes_back == 154 and relay.stats.refused_while_cut == 1
    srv.close()
    with pytest.raises(ValueError, match="HOST:PORT"):
        Relay("nowhere", "127.0.0.1:1")


# ------------------------------------------------------------------ the ACL between routers, on loopback
def _drain(h) -> list:
    return list(iter(h.try_recv, None))


def test_another_hosts_router_is_held_to_its_processes_keys(tmp_path, run_name):
    """The hub's router (fleet up's config) and host b's router (the join config, a real subprocess), meshed."""
    from services.fleet.acl import router_config

    k = Keys(run_name)
    hub_ep, b_port = f"tcp/127.0.0.1:{free_tcp_port()}", free_tcp_port()
    plan = _plan(run_name)
    secrets, creds = _hub_secrets(tmp_path, plan)
    hub = zenoh.open(zenoh.Config.from_json5(json.dumps(
        router_config(plan.rules(), hub_ep, str(secrets / "credentials.txt")) | {"id": plan.hub_zid})))  # fmt: skip
    bdir = secrets / "hosts" / "b"
    (bdir / "router.json5").write_text(json.dumps(join_router_config(read_bundle(bdir), bdir, f"tcp/127.0.0.1:{b_port}", hub_ep)))
    env = dict(os.environ, FLEET_ZENOH_CREDENTIALS=str(bdir / "host-b.cred"))
    router_b = subprocess.Popen([sys.executable, "-m", "services.fleet.router", "--config", str(bdir / "router.json5")],
                                cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    sessions: list[zenoh.Session] = []

    def login(who: str, endpoint: str, cred: dict[str, str] = creds) -> zenoh.Session:
        sessions.append(open_session(ZenohSettings(connect=(endpoint,), auth=(who, cred[who]))))
        return sessions[-1]

    try:
        assert wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", b_port)) == 0, 20)
        b_local = f"tcp/127.0.0.1:{b_port}"
        sim = login("sim", hub_ep)
        actions = sim.declare_subscriber(k.all_actions(), zenoh.handlers.FifoChannel(64))
        own = login("perception2", b_local).declare_subscriber(k.sensors_of(2), zenoh.handlers.FifoChannel(64))
        policy3 = login("policy3", b_local).declare_publisher(k.action(3))
        # the host's own credential, used directly at the hub: what host b's router may, nothing more
        as_host = login("host-b", hub_ep)
        spied = as_host.declare_subscriber(k.sensors_of(0), zenoh.handlers.FifoChannel(64))
        forged = as_host.declare_publisher(k.action(0))
        time.sleep(1.5)
        for i in (0, 2):
            sim.put(k.sensor(i, "nav"), f"nav{i}".encode())
        policy3.put(b"a3")
        forged.put(b"a0-forged")
        as_host.put(k.action(1), b"a1-plain")
        time.sleep(0.8)
        assert [s.payload.to_bytes() for s in _drain(own)] == [b"nav2"], "vessel 2 on host b hears its own sensors across the mesh"
        assert _drain(spied) == [], "host b's login cannot hear vessel 0 (it runs on the sim host)"
        assert [s.payload.to_bytes() for s in _drain(actions)] == [b"a3"], "only host b's own vessels act through it"
        for who, where in (("sim", b_local), ("shore", b_local)):  # identities that do not live on host b
            with pytest.raises(zenoh.ZError):
                open_session(ZenohSettings(connect=(where,), auth=(who, creds[who]))).close()
        with pytest.raises(zenoh.ZError):
            open_session(ZenohSettings(connect=(hub_ep,), auth=("host-b", "not-the-password"))).close()
    finally:
        for s in sessions:
            s.close()
        router_b.terminate()
        router_b.wait(timeout=20)
        hub.close()


# ------------------------------------------------------------------ three hosts in network namespaces
N_USV, STEPS = 4, 120
KILL_POLICY_AT, KILL_ROUTER_AT, CUT_AT, CUT_WALL_S = 25, 50, 80, 6.0
HUB_FAULTS = {"faults": [
    {"at_s": 8, "kind": "sensor_drop", "usv": 2, "stream": "sonar", "duration_s": 20},  # the sim drops a remote vessel's sonar
    {"at_s": 14, "kind": "kill", "process": "policy-0"},  # the sim host's supervisor restarts its own process
]}  # fmt: skip


class ClockWatch:
    """The operator, from outside every lab host, follows the sim clock at the hub's listen address."""

    def __init__(self, settings: ZenohSettings, run: str) -> None:
        self.step = -1
        self.session = open_session(settings)
        self.sub = self.session.declare_subscriber(Keys(run).sim_clock(), self._on)

    def _on(self, sample) -> None:
        try:
            self.step = max(self.step, decode(sample.payload.to_bytes(), expect=Clock).step)
        except ProtocolError:
            pass

    def close(self) -> None:
        self.session.close()


def _pid(log: Path, name: str) -> int:
    pids = re.findall(rf"\[fleet\] {re.escape(name)}: started pid (\d+)", log.read_text())
    assert pids, f"{name} never started: {log.read_text()[-1500:]}"
    return int(pids[-1])


def _poll_shore(url: str, token: str, out: list[dict], stop: threading.Event) -> None:
    while not stop.is_set():
        req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
        try:
            with urllib.request.urlopen(req, timeout=2) as r:
                out.append(json.loads(r.read()))
        except (OSError, ValueError):
            pass
        stop.wait(0.25)


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.skipif(bool(lab_unavailable()), reason=f"a fleet across network namespaces: {lab_unavailable()}")
def test_two_host_fleet_with_the_shore_on_a_third_rides_out_faults(tmp_path, run_name):
    """Sim + vessels 0-1 on host a, vessels 2-3 on host b, the shore on host c; 20 ms relays between hosts.

    Host b loses a policy process, then its router, then its link; the vessels on a keep acting, b's
    vessels hold and come back each time, the shore on c sees it all; the ACL holds between the routers."""
    k = Keys(run_name)
    (tmp_path / "faults.yaml").write_text(yaml.safe_dump(HUB_FAULTS))
    rec = tmp_path / "run.mcap"
    args = ["--mode", "lockstep", "--episodes", "1", "--scenario", "simple", "--n-usv", str(N_USV), "--set", f"episode_steps={STEPS}",
            "--bundle", "baseline:boustrophedon", "--record", str(rec), "--faults", str(tmp_path / "faults.yaml")]  # fmt: skip
    samples: list[dict] = []
    stop_poll = threading.Event()
    marks: dict[str, int] = {}
    with NamespaceLab(("a", "b", "c")) as lab:
        fleet = LabFleet(lab, run_name, args, {"b": "vessels:2-3", "c": "shore"}, delay_ms=20.0, work=tmp_path)
        watch = None
        try:
            fleet.start()
            op = ZenohSettings(connect=(fleet.hub_endpoint,), auth=read_credentials(fleet.hub_secrets() / "operator.cred"))
            watch = ClockWatch(op, run_name)
            token = (fleet.bundle("c") / "api-token").read_text().strip()
            poller = threading.Thread(target=_poll_shore, args=(f"http://{lab.address('c')}:{fleet.api_port}/fleet", token, samples, stop_poll),
                                      daemon=True)  # fmt: skip
            poller.start()
            assert wait_for(lambda: watch.step >= 5, 240), fleet.log("a").read_text()[-3000:]
            # --- the ACL across hosts: host b's own login at the hub hears its vessels only
            with open_session(ZenohSettings(connect=(fleet.hub_endpoint,), auth=read_credentials(fleet.bundle("b") / "host-b.cred"))) as s:
                mine = s.declare_subscriber(k.sensors_of(2), zenoh.handlers.FifoChannel(256))
                other = s.declare_subscriber(k.sensors_of(0), zenoh.handlers.FifoChannel(256))
                time.sleep(3.0)
                assert _drain(mine) and not _drain(other)
            with pytest.raises(zenoh.ZError):  # no login, no fleet, also from outside every host
                open_session(ZenohSettings(connect=(fleet.hub_endpoint,))).close()
            b_log = fleet.log("b")
            assert wait_for(lambda: watch.step >= KILL_POLICY_AT, 240)
            marks["kill_policy"] = watch.step
            os.kill(_pid(b_log, "policy-3"), signal.SIGKILL)
            assert wait_for(lambda: watch.step >= KILL_ROUTER_AT, 240)
            marks["kill_router"] = watch.step
            os.kill(_pid(b_log, "router-b"), signal.SIGKILL)
            assert wait_for(lambda: watch.step >= CUT_AT, 240)
            marks["cut"] = watch.step
            fleet.relays["b"].cut()
            time.sleep(CUT_WALL_S)
            fleet.relays["b"].restore()
            marks["restore"] = watch.step
            code = fleet.wait_hub(300)
        finally:
            stop_poll.set()
            if watch is not None:
                watch.close()
            codes = fleet.stop()
        logs = {h: fleet.log(h).read_text() for h in ("a", "b", "c")}
    assert code == 0, logs["a"][-3000:]
    assert codes["b"] == 0 and codes["c"] == 0, (logs["b"][-2000:], logs["c"][-2000:])

    topics = read_recording(rec)
    applied = [m for _, m in topics["sim/applied"]]
    assert [a["step"] for a in applied] == list(range(STEPS)), "one applied-commands record per step, none lost"
    src = np.array([a["source"] for a in applied])  # (steps, usv)
    # --- before host b's faults every vessel, on either host, acts (the killed policy-0 aside)
    calm = src[16 : marks["kill_policy"]]
    assert (calm == "policy").mean() >= 0.9, calm
    # --- policy-3 killed on host b: its vessel holds, host b's supervisor restarts it, it decides again
    after = src[marks["kill_policy"] : marks["kill_router"], 3]
    first = next((i for i, s in enumerate(after) if s != "policy"), None)
    assert first is not None and "policy" in after[first:], after
    # --- host b's router killed: both of its vessels go blind and come back once it is restarted
    for u in (2, 3):
        after = src[marks["kill_router"] : marks["cut"], u]
        first = next((i for i, s in enumerate(after) if s != "policy"), None)
        assert first is not None and "policy" in after[first:], (u, after)
    # --- the link between host a and host b cut: b's vessels hold, a's keep acting, b's come back
    cut = src[marks["cut"] + 2 : marks["restore"]]
    assert len(cut) >= 3 and (cut[:, 2:] == "hold").mean() >= 0.8, cut
    assert (cut[:, :2] == "policy").mean() >= 0.8, cut
    assert (src[marks["restore"] + 8 :, 2:] == "policy").mean() >= 0.8, "host b's vessels act again once the link is back"
    assert (src[:, :2] == "policy").mean() >= 0.85, "the sim host's vessels kept acting through host b's faults"
    # --- the hub's fault file: the sim dropped a remote vessel's sonar; its own killed policy came back
    sonar2 = [m["stamp_s"] for _, m in topics[f"fleet/{run_name}/sim/usv/2/sonar"]]
    assert sonar2 and not [t for t in sonar2 if 9 <= t < 27] and [t for t in sonar2 if t >= 30]
    assert "policy" in src[8:KILL_POLICY_AT, 0] and any(s != "policy" for s in src[7:16, 0])
    # --- host b's supervisor restarted what was killed there
    assert re.search(r"policy-3: exited with code -9; restarting", logs["b"]) and re.search(r"router-b: exited with code -9; restarting", logs["b"])
    # --- the shore on host c saw every vessel, host b's going stale in the cut and live again, and the restart
    assert samples, logs["c"][-2000:]

    def states(u: int) -> list[str]:
        return [v["state"] for s in samples for v in s["vessels"] if v["usv"] == u]

    assert all("live" in states(u) for u in range(N_USV)), {u: set(states(u)) for u in range(N_USV)}
    assert any(st in ("stale", "lost") for st in states(2)), set(states(2))
    assert states(2)[-1] == "live" and states(0)[-1] == "live"
    restarts = max((v["processes"].get("policy", {}).get("restarts", 0) for s in samples for v in s["vessels"] if v["usv"] == 3), default=0)
    assert restarts >= 1, "the restart on host b is visible on host c"
    assert {"sensor_drop", "kill"} <= {e["kind"] for s in samples for e in s["fault_events"]}
    # --- the routers counted what they refused: host b's own login reaching for vessel 0's keys at the hub
    denials = json.loads((ROOT / "runs" / run_name / "acl-denials.json").read_text())
    assert any(kind.startswith("host-b ") for kind in denials["refused"]), denials["refused"]
    for name in ("sim", "perception-2", "policy-2", "shore"):
        log = (ROOT / "runs" / run_name / "logs" / f"{name}.log").read_text()
        assert "Traceback" not in log, (name, log[-2000:])
