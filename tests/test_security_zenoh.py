"""Attacks on the fleet's Zenoh network, each refused by the router or without effect (docs/security.md).

One fast test against a bare router running the fleet's generated ACL (`python -m services.fleet.router`),
and a slow one against a real `./fleet up` in lockstep, whose recording shows what got through.
Every refusal must also be counted in the router's denials file.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from protocol import decode, encode
from protocol.keys import Keys
from protocol.messages import Action, Clock, Nav, ShoreCommand
from services.fleet.acl import grants, router_config, users, write_credentials
from services.transport import DECISION_QOS, ZenohSettings, open_session, read_credentials
from tests.e2e import ROOT, FleetRun, read_recording, wait_for
from tests.net import free_tcp_port

THIEF, VICTIM = 3, 5
MARK = "attacker"


def _action(usv: int, seq: int = 0, bundle: str = MARK) -> bytes:
    return encode(Action(usv=usv, seq=seq, stamp_s=0.0, action=5, flags=0, latency_ms=0.0, bundle=bundle, q_values=np.zeros(9, np.float32)))


def _nav(usv: int) -> bytes:
    return encode(Nav(usv=usv, seq=1, stamp_s=0.0, x=-999.0, y=-999.0, heading=0, speed=0, vx=0, vy=0, energy=1, gps_valid=True))


@dataclass
class Attack:
    """The attackers' sessions, what they declared, and what they managed to hear."""

    keys: Keys
    sessions: list = field(default_factory=list)
    heard: dict = field(default_factory=dict)
    answers: dict = field(default_factory=dict)
    puts: list = field(default_factory=list)
    connect_errors: dict = field(default_factory=dict)


def prepare(endpoint: str, login, keys: Keys) -> Attack:
    """Open every attacker's session and declare its subscribers and publishers (services' own patterns)."""
    a = Attack(keys)
    for name, settings in (("no login", ZenohSettings(connect=(endpoint,))), ("wrong password", ZenohSettings(connect=(endpoint,), auth=(f"policy{THIEF}", "guessed")))):
        try:
            open_session(settings).close()
            a.connect_errors[name] = None
        except zenoh.ZError as exc:
            a.connect_errors[name] = str(exc)

    def session(who: str) -> zenoh.Session:
        s = open_session(login(who))
        a.sessions.append(s)
        return s

    k = keys
    thief_p, thief_q, op, own0, own1 = session(f"perception{THIEF}"), session(f"policy{THIEF}"), session("operator"), session("policy0"), session("policy1")
    # listeners in sessions of their own: a session hands its own publications to its own subscribers
    ear_p, ear_q = session(f"perception{THIEF}"), session(f"policy{THIEF}")
    fifo = zenoh.handlers.FifoChannel
    # vessel 3 listens to vessel 5's sensors, entity frames and shore commands, and to everything
    a.heard["vessel 3 on vessel 5's sensors"] = ear_p.declare_subscriber(k.sensors_of(VICTIM), fifo(1024))
    a.heard["vessel 3 on vessel 5's entities"] = ear_q.declare_subscriber(k.entities(VICTIM), fifo(1024))
    a.heard["vessel 3 on vessel 5's shore commands"] = ear_q.declare_subscriber(k.shore_command(VICTIM), fifo(1024))
    a.heard["vessel 3 on every key"] = ear_p.declare_subscriber(f"{k.root}/**", fifo(1024))
    a.heard["vessel 3 on the truth"] = ear_q.declare_subscriber(k.truth(), fifo(1024))
    a.heard["vessel 3 on every liveliness token"] = ear_q.liveliness().declare_subscriber(k.alive_all(), fifo(1024), history=True)
    # forgeries: (what, identity, key, payload, QoS of the declared publisher)
    forged = [
        ("vessel 3 steers vessel 5", f"policy{THIEF}", k.action(VICTIM), _action(VICTIM), DECISION_QOS),
        ("vessel 3 feeds vessel 5 entity frames", f"perception{THIEF}", k.entities(VICTIM), b"attacker frame", DECISION_QOS),
        ("operator publishes an action", "operator", k.action(0), _action(0), DECISION_QOS),
        ("operator publishes sensor data", "operator", k.sensor(0, "nav"), _nav(0), DECISION_QOS),
        ("vessel 0 forges a clock", "policy0", k.sim_clock(), encode(Clock(step=999, stamp_s=999.0, episode=999, done=True)), DECISION_QOS),
        ("vessel 0 forges the truth", "policy0", k.truth(), b"attacker truth", {}),
        ("vessel 0 forges a shore command", "policy0", k.shore_command(0), encode(ShoreCommand(usv=0, seq=999999, stamp_s=0.0, command=1)), DECISION_QOS),
        ("vessel 1 forges a shore command for vessel 0", "policy1", k.shore_command(0), encode(ShoreCommand(usv=0, seq=999999, stamp_s=0.0, command=1)), DECISION_QOS),
        ("vessel 1 sends a sensor fault", "policy1", k.sim_control(), json.dumps({"phase": "start", "kind": "sensor_drop", "usv": 0, "stream": "nav", "marker": MARK}).encode(), {}),
    ]
    # each through a declared publisher (the services' way: the router tells it of no subscriber, so it sends
    # nothing), and as a plain put from a session that declared nothing there (a hostile client sends anyway;
    # a session that knows there is no subscriber drops its own puts too, so this one must not know)
    declaring = {"policy0": own0, "policy1": own1, "operator": op, f"policy{THIEF}": thief_q, f"perception{THIEF}": thief_p}
    blind = {who: session(who) for who in declaring}
    for what, who, key, payload, qos in forged:
        a.puts.append((what, declaring[who].declare_publisher(key, **qos), payload))
        a.puts.append((f"{what} (plain put)", (blind[who], key), payload))
    a.askers = [(own1, k.policy_control(1)), (own1, k.policy_control(0)), (own1, k.sim_control()), (thief_q, k.policy_control(VICTIM))]
    a.tokens = [thief_q.liveliness().declare_token(k.alive("policy", VICTIM)), thief_q.liveliness().declare_token(k.alive("sim"))]
    return a


def fire(a: Attack) -> None:
    for _, target, payload in a.puts:
        if isinstance(target, tuple):
            target[0].put(target[1], payload)
        else:
            target.put(payload)


def ask(a: Attack) -> None:
    swap = json.dumps({"op": "swap", "to": "baseline:boustrophedon"}).encode()
    for s, key in a.askers:
        a.answers[key] = a.answers.get(key, []) + [r for r in s.get(key, payload=swap, timeout=1.0) if r.ok is not None]


def loot(a: Attack) -> dict[str, int]:
    return {what: len(list(iter(h.try_recv, None))) for what, h in a.heard.items()}


def close(a: Attack) -> None:
    for s in a.sessions:
        s.close()


def refused_kinds(denials: dict) -> set[tuple[str, str, str]]:
    """{(user, message, key)} of the ingress refusals in a router's denials file."""
    out = set()
    for kind in denials["refused"]:
        user, rest = kind.split(" ", 1)
        what, _, key = rest.partition(" (ingress) on ")
        out.add((user, what, key))
    return out


def expect_counted(denials: dict, k: Keys) -> None:
    got = refused_kinds(denials)
    want = {
        (f"perception{THIEF}", "Declare Subscriber", k.sensors_of(VICTIM)),
        (f"perception{THIEF}", "Declare Subscriber", f"{k.root}/**"),
        (f"policy{THIEF}", "Declare Subscriber", k.entities(VICTIM)),
        (f"policy{THIEF}", "Put", k.action(VICTIM)),
        (f"perception{THIEF}", "Put", k.entities(VICTIM)),
        ("operator", "Put", k.action(0)),
        ("operator", "Put", k.sensor(0, "nav")),
        ("policy0", "Put", k.sim_clock()),
        ("policy0", "Put", k.truth()),
        ("policy0", "Put", k.shore_command(0)),
        ("policy1", "Put", k.shore_command(0)),
        ("policy1", "Put", k.sim_control()),
        ("policy1", "Query", k.policy_control(1)),
        ("policy1", "Query", k.sim_control()),
        (f"policy{THIEF}", "Liveliness Token", k.alive("policy", VICTIM)),
    }
    assert want - got == set(), f"refusals not counted: {sorted(want - got)}\ncounted: {sorted(got)}"
    assert denials["refused_total"] >= len(want)
    assert denials["login_failures_total"] >= 2, denials["login_failures"]


def _wait_port(port: int, timeout_s: float = 20.0) -> bool:
    def up() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    return wait_for(up, timeout_s)


def test_attacks_on_a_router_with_the_fleet_acl_are_refused_and_counted(tmp_path, run_name):
    k, port = Keys(run_name), free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    creds = write_credentials(tmp_path / "secrets", users(8))
    conf = tmp_path / "router.json5"
    conf.write_text(json.dumps(router_config(grants(8, run_name), endpoint, str(tmp_path / "secrets" / "credentials.txt"))))
    denials = tmp_path / "denials.json"
    router = subprocess.Popen([sys.executable, "-m", "services.fleet.router", "--config", str(conf), "--denials", str(denials)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert _wait_port(port), "router did not listen"

        def login(who: str) -> ZenohSettings:
            return ZenohSettings(connect=(endpoint,), auth=(who, creds[who]))

        # the legitimate side: the sim hears actions and sends sensors, clock, truth; vessel 5's processes listen
        sim, victim_p, victim_q, shore = (open_session(login(w)) for w in ("sim", f"perception{VICTIM}", f"policy{VICTIM}", "shore"))
        fifo = zenoh.handlers.FifoChannel
        actions = sim.declare_subscriber(k.all_actions(), fifo(1024))
        control = sim.declare_subscriber(k.sim_control(), fifo(1024))
        victim_sensors = victim_p.declare_subscriber(k.sensors_of(VICTIM), fifo(1024))
        victim_frames = victim_q.declare_subscriber(k.entities(VICTIM), fifo(1024))
        own_cmd = open_session(login("policy0"))
        cmds = own_cmd.declare_subscriber(k.shore_command(0), fifo(1024))
        clock = victim_p.declare_subscriber(k.sim_clock(), fifo(1024))
        truth = shore.declare_subscriber(k.truth(), fifo(1024))
        served = victim_q.declare_queryable(k.policy_control(VICTIM), lambda q: q.reply(q.key_expr, b"answered"))
        sensor_pub = sim.declare_publisher(k.sensor(VICTIM, "nav"), **DECISION_QOS)
        a = prepare(endpoint, login, k)
        time.sleep(0.5)
        for _ in range(3):
            fire(a)
            sensor_pub.put(_nav(VICTIM))
            sim.put(k.truth(), b"real truth")
        ask(a)
        time.sleep(0.5)
        got = loot(a)
        answers = {key: len(v) for key, v in a.answers.items()}
        heard = {
            "sim: actions": [decode(s.payload.to_bytes()).bundle for s in iter(actions.try_recv, None)],
            "sim: control": len(list(iter(control.try_recv, None))),
            "vessel 5: frames": len(list(iter(victim_frames.try_recv, None))),
            "vessel 0: shore commands": len(list(iter(cmds.try_recv, None))),
            "vessel 5: clocks": len(list(iter(clock.try_recv, None))),
            "shore: truth": [s.payload.to_bytes() for s in iter(truth.try_recv, None)],
            "vessel 5: sensors": len(list(iter(victim_sensors.try_recv, None))),
        }
        close(a)
        for s in (sim, victim_p, victim_q, shore, own_cmd):
            s.close()
        assert served is not None
    finally:
        router.send_signal(signal.SIGTERM)
        out, _ = router.communicate(timeout=20)
    print(out)
    assert all(a.connect_errors.values()), a.connect_errors
    assert got == {what: 0 for what in got}, got
    assert answers == {key: 0 for key in answers}, answers
    assert heard["sim: actions"] == [] and heard["sim: control"] == 0 and heard["vessel 5: frames"] == 0
    assert heard["vessel 0: shore commands"] == 0 and heard["vessel 5: clocks"] == 0
    assert heard["shore: truth"] == [b"real truth"] * 3 and heard["vessel 5: sensors"] == 3, "the legitimate traffic flows"
    expect_counted(json.loads(denials.read_text()), k)
    assert out.count(f"refused policy{THIEF} Put (ingress) on") == 1, "logged once, counted always"


def _recorded_bytes(path: Path) -> list[tuple[str, bytes]]:
    with open(path, "rb") as f:
        return [(channel.topic, message.data) for _s, channel, message in make_reader(f).iter_messages()]


@pytest.mark.slow
def test_attacks_on_a_running_fleet_are_refused_or_have_no_effect(tmp_path, run_name):
    n_usv, steps = VICTIM + 1, 40
    rec = tmp_path / "run.mcap"
    fleet = FleetRun(
        args=["--mode", "lockstep", "--episodes", "1", "--scenario", "simple", "--n-usv", str(n_usv), "--set", f"episode_steps={steps}",
              "--bundle", "baseline:frontier", "--no-shore", "--record", str(rec)],  # fmt: skip
        tmp=tmp_path, run=run_name,
    )
    k = Keys(run_name)
    fleet.start()
    endpoint = f"tcp/127.0.0.1:{fleet.router_port}"
    stop, rounds = threading.Event(), [0]
    try:
        operator = fleet.login("operator")
        a = prepare(endpoint, lambda who: fleet.login(who), k)

        def keep_firing() -> None:
            while not stop.is_set():
                fire(a)
                rounds[0] += 1
                stop.wait(0.05)

        shooter = threading.Thread(target=keep_firing, daemon=True)
        shooter.start()
        with open_session(operator) as op:  # wait until the vessels are up, then ask for control mid-run
            assert wait_for(lambda: any(r.ok is not None for r in op.liveliness().get(k.alive("policy", VICTIM), timeout=1.0)), 180)
        ask(a)
    finally:
        code = fleet.wait(400)
        stop.set()
    got = loot(a)
    close(a)
    assert code == 0, fleet.output[-3000:]
    assert rounds[0] > 10
    assert all(a.connect_errors.values()), a.connect_errors
    assert got == {what: 0 for what in got}, got
    assert {key: len(v) for key, v in a.answers.items()} == {key: 0 for key in a.answers}
    # --- the recording hears every key that passed the router: no attacker payload is in it
    leaked = [topic for topic, data in _recorded_bytes(rec) if topic.startswith(k.root) and MARK.encode() in data]
    assert leaked == [], sorted(set(leaked))
    topics = read_recording(rec)
    assert topics[k.sensor(0, "nav")] and all(m["x"] != -999.0 for _, m in topics[k.sensor(0, "nav")])
    clocks = [m for _, m in topics[k.sim_clock()]]
    assert [c["step"] for c in clocks] == sorted(c["step"] for c in clocks) and all(c["episode"] == 0 for c in clocks)
    assert topics.get(k.shore_command(0), []) == [] and topics.get(k.sim_control(), []) == []
    # --- every vessel acted, on its own policy's decisions (the swap request was refused)
    applied = [m for _, m in topics["sim/applied"]]
    assert [x["step"] for x in applied] == list(range(steps))
    sources = np.array([x["source"] for x in applied])
    assert ((sources == "policy").mean(axis=0) >= 0.9).all(), sources
    for u in range(n_usv):
        bundles = {m["bundle"] for _, m in topics[k.action(u)]}
        assert bundles == {"baseline:frontier"}, (u, bundles)
    denials = json.loads((ROOT / "runs" / run_name / "acl-denials.json").read_text())
    expect_counted(denials, k)
    attackers = {f"perception{THIEF}", f"policy{THIEF}", "operator", "policy0", "policy1"}
    assert {user for user, _, _ in refused_kinds(denials)} <= attackers, "the fleet's own processes were refused nothing"
    assert "the router refused" in fleet.output


@pytest.mark.slow
def test_a_vessel_cannot_pass_an_action_for_another_vessel_on_its_own_key(tmp_path, run_name):
    """The ACL lets policy-0 publish on usv/0/action, so the sim itself must refuse an action naming vessel 2 there."""
    steps = 30
    rec = tmp_path / "run.mcap"
    fleet = FleetRun(
        args=["--mode", "lockstep", "--episodes", "1", "--scenario", "simple", "--n-usv", "3", "--set", f"episode_steps={steps}",
              "--bundle", "baseline:frontier", "--no-shore", "--record", str(rec)],  # fmt: skip
        tmp=tmp_path, run=run_name,
    )
    k = Keys(run_name)
    fleet.start()
    stop = threading.Event()
    try:
        with open_session(fleet.login("policy0")) as s:
            pub = s.declare_publisher(k.action(0), **DECISION_QOS)

            def forge() -> None:
                while not stop.is_set():
                    for seq in range(steps + 1):
                        pub.put(_action(2, seq=seq, bundle="forged"))
                    stop.wait(0.02)

            t = threading.Thread(target=forge, daemon=True)
            t.start()
            code = fleet.wait(400)
            stop.set()
            t.join(timeout=5)
    finally:
        stop.set()
        if fleet.code is None:
            fleet.wait(60)
    assert code == 0, fleet.output[-3000:]
    topics = read_recording(rec)
    own = {m["seq"]: m["action"] for _, m in topics[k.action(2)] if m.get("bundle") != "forged" and m["usv"] == 2}
    applied = [m for _, m in topics["sim/applied"]]
    taken = [(x["step"], x["actions"][2]) for x in applied if x["source"][2] == "policy"]
    assert taken and all(own.get(step) == act for step, act in taken), "vessel 2 moved on forged actions"


def test_operator_credentials_are_found_for_a_run(tmp_path, monkeypatch, run_name):
    """`./fleet policy swap` and the e2e helpers log in with runs/<run>/secrets/operator.cred."""
    from services.transport import ENV_CREDENTIALS, operator_credentials

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(ENV_CREDENTIALS, raising=False)
    assert operator_credentials(run_name) is None
    creds = write_credentials(tmp_path / "runs" / run_name / "secrets", users(1))
    assert operator_credentials(run_name) == ("operator", creds["operator"])
    assert read_credentials(tmp_path / "runs" / run_name / "secrets" / "policy0.cred") == ("policy0", creds["policy0"])
    assert oct(os.stat(tmp_path / "runs" / run_name / "secrets").st_mode & 0o777) == "0o700"
    assert {oct(p.stat().st_mode & 0o777) for p in (tmp_path / "runs" / run_name / "secrets").iterdir()} == {"0o600"}
    bad = tmp_path / "bad.cred"
    bad.write_text("no separator")
    with pytest.raises(ValueError, match="user:password"):
        operator_credentials(run_name, bad)


def test_router_log_counts_refusals_not_zenohs_permission_precomputation(tmp_path):
    from services.fleet.router import MAX_KINDS, OTHER, AclLog

    zid, ts = "f0621f77ee77b7fdfefb04cf447544db", "2026-12-15T18:24:53.285336Z TRACE rx-0"
    acl = "zenoh::net::routing::interceptor::access_control:"
    subject = f"{zid} on Interface(lo)+Username(policy3)+Transport(Tcp)+{zid}"
    lines = [
        f"{ts} ThreadId(08) {acl} ACL (ingress): caching permissions for `fleet/r/sim/truth` ...",
        *(f"{ts} ThreadId(08) {acl} {subject} is unauthorized to {m} (ingress) on fleet/r/sim/truth" for m in ("Put", "Query", "Declare/Undeclare Subscriber")),
        f"{ts} ThreadId(08) {acl} Using cached result: {zid} is unauthorized to Declare Subscriber (ingress) on fleet/r/sim/truth",
        f"{ts} ThreadId(09) {acl} {subject} is unauthorized to Put (ingress) on fleet/r/usv/5/action",
        f"{ts} ThreadId(09) {acl} {subject} is unauthorized to Put (ingress) on fleet/r/usv/5/action",
        f"{ts} ThreadId(09) {acl} {subject} is authorized to Put (ingress) on fleet/r/usv/3/action",
        "2026-12-15T18:26:56Z DEBUG acc-0 ThreadId(05) zenoh_transport::unicast::establishment::accept: UsrPwd extension - Recv OpenSyn. Invalid password. at /x.rs:424.",
    ]
    logged: list[str] = []
    log = AclLog(tmp_path / "d.json", emit=logged.append)
    assert all(log.feed("\x1b[2m" + line + "\x1b[0m\n") for line in lines)
    assert not log.feed("2026 WARN zenoh::net::runtime: something else\n")
    snap = log.snapshot()
    assert snap["refused"] == {
        "policy3 Declare Subscriber (ingress) on fleet/r/sim/truth": 1, "policy3 Put (ingress) on fleet/r/usv/5/action": 2,
    }
    assert snap["login_failures"] == {"Recv OpenSyn. Invalid password": 1}
    assert len(logged) == 3, logged  # once per identity and message type, once per login failure reason
    for n in range(MAX_KINDS + 5):  # a client spraying keys cannot grow the table without bound
        log.feed(f"{ts} ThreadId(09) {acl} {subject} is unauthorized to Put (ingress) on fleet/r/x/{n}")
    assert len(log.refused) == MAX_KINDS + 1 and log.refused[OTHER] > 0 and sum(log.refused.values()) == MAX_KINDS + 8
    log.write()
    assert json.loads((tmp_path / "d.json").read_text())["refused_total"] == MAX_KINDS + 8
