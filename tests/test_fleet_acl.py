"""The fleet's router ACL, run for real on loopback with the services' own Zenoh patterns.

For every identity and every key: a declared publisher with the decision QoS, a FIFO subscriber,
a query, a queryable, a liveliness token and a liveliness subscriber; what the router lets
through is printed as a matrix and must equal the rule set (`services.fleet.acl.grants`).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest
import zenoh

from protocol.keys import SENSOR_STREAMS, Keys
from services.fleet.acl import OPERATOR, allowed, grants, router_config, users, vessel_router_config, write_credentials
from services.transport import DECISION_QOS, ZenohSettings, open_session
from tests.e2e import ROOT, wait_for
from tests.net import free_tcp_port

N_USV = 2
SETTLE_S = 0.6


def fleet_keys(k: Keys, n_usv: int) -> list[str]:
    """Every concrete data key of a fleet of `n_usv` vessels (what the matrix's columns are)."""
    out = [k.sim_clock(), k.truth(), k.sim_control(), k.fault_events()]
    for i in range(n_usv):
        out += [k.sensor(i, s) for s in SENSOR_STREAMS]
        out += [k.entities(i), k.action(i), k.beacon(i), k.status(i), k.shore_command(i)]
    return out


def control_keys(k: Keys, n_usv: int) -> list[str]:
    return [k.sim_control(), *(k.policy_control(i) for i in range(n_usv))]


def alive_keys(k: Keys, n_usv: int) -> list[str]:
    return [k.alive("sim"), k.alive("shore"), *(k.alive(s, i) for i in range(n_usv) for s in ("perception", "policy"))]


class AclFleet:
    """A real router with the fleet's generated config, and sessions that log in as any identity."""

    def __init__(self, tmp_path, run: str, n_usv: int = N_USV, record: bool = False) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.rules = grants(n_usv, run, record=record)
        self.creds = write_credentials(tmp_path / "secrets", users(n_usv))
        conf = router_config(self.rules, self.endpoint, str(tmp_path / "secrets" / "credentials.txt"))
        path = tmp_path / "router.json5"
        path.write_text(json.dumps(conf))
        self.router = zenoh.open(zenoh.Config.from_file(str(path)))
        self.sessions: list[zenoh.Session] = []

    def login(self, who: str) -> zenoh.Session:
        s = open_session(ZenohSettings(connect=(self.endpoint,), auth=(who, self.creds[who])))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        self.router.close()


@pytest.fixture
def acl_fleet(tmp_path, run_name):
    fleet = AclFleet(tmp_path, run_name)
    try:
        yield fleet
    finally:
        fleet.close()


def _drain(handler) -> list:
    return list(iter(handler.try_recv, None))


def _print_matrix(title: str, who: list[str], keys: list[str], cell) -> None:
    root = keys[0].split("/", 2)[:2]
    short = [k.removeprefix("/".join(root) + "/") for k in keys]
    print(f"\n{title}  (P put, S subscribe, Q query, V serve, T token, W watch; - denied)")
    print(f"{'':<40}" + " ".join(f"{w:>11}" for w in who))
    for key, name in zip(keys, short):
        print(f"{name:<40}" + " ".join(f"{cell(w, key):>11}" for w in who))


def test_declared_publishers_and_fifo_subscribers_get_exactly_what_the_rules_allow(acl_fleet, run_name):
    k, rules = Keys(run_name), acl_fleet.rules
    keys, who = fleet_keys(k, N_USV), list(rules)
    # --- subscribe: each identity declares a FIFO subscriber on every key; the key's legitimate publisher puts once
    subs = {}
    for w in who:
        s = acl_fleet.login(w)
        for key in keys:
            subs[w, key] = s.declare_subscriber(key, zenoh.handlers.FifoChannel(64))
    # --- put: each identity puts on every key through a declared publisher with the decision QoS;
    #     the witnesses are second sessions of the key's legitimate subscribers
    witnesses = {w: acl_fleet.login(w) for w in who}
    heard = {}
    for w in who:
        for key in keys:
            if allowed(rules, w, "sub", key):
                heard[w, key] = witnesses[w].declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
    publishers = {}
    for w in who:
        s = acl_fleet.login(w)
        for key in keys:
            publishers[w, key] = s.declare_publisher(key, **DECISION_QOS)
    sources = {key: next((w for w in who if allowed(rules, w, "put", key)), None) for key in keys}
    time.sleep(SETTLE_S)
    for key, src in sources.items():
        if src is not None:
            publishers[src, key].put(b"legit:" + src.encode())
    time.sleep(SETTLE_S)
    got_sub = {(w, key): any(x.payload.to_bytes().startswith(b"legit:") for x in _drain(subs[w, key])) for w in who for key in keys}
    for h in heard.values():
        _drain(h)
    for (w, _key), pub in publishers.items():
        pub.put(b"from:" + w.encode())
    time.sleep(SETTLE_S)
    senders: dict[str, set[str]] = {key: set() for key in keys}
    for (_, key), h in heard.items():
        senders[key] |= {x.payload.to_bytes().decode().removeprefix("from:") for x in _drain(h) if x.payload.to_bytes().startswith(b"from:")}
    got_put = {(w, key): w in senders[key] for w in who for key in keys}

    def cell(w, key):
        return ("P" if got_put[w, key] else "-") + ("S" if got_sub[w, key] else "-")

    _print_matrix("measured on the router", who, keys, cell)
    want_put = {(w, key): allowed(rules, w, "put", key) and any(allowed(rules, o, "sub", key) for o in who) for w in who for key in keys}
    want_sub = {(w, key): allowed(rules, w, "sub", key) and sources[key] is not None for w in who for key in keys}
    assert [x for x in got_put if got_put[x] != want_put[x]] == []
    assert [x for x in got_sub if got_sub[x] != want_sub[x]] == []
    assert any(got_put.values()) and any(got_sub.values())


def test_queries_and_queryables_answer_only_the_operator(acl_fleet, run_name):
    k, rules = Keys(run_name), acl_fleet.rules
    keys, who = control_keys(k, N_USV), list(rules)
    served = []
    for w in who:
        s = acl_fleet.login(w)
        for key in keys:
            served.append(s.declare_queryable(key, lambda q, w=w: q.reply(q.key_expr, b"server:" + w.encode())))
    askers = {w: acl_fleet.login(w) for w in who}
    time.sleep(SETTLE_S)
    answers = {}
    for w in who:
        for key in keys:
            answers[w, key] = {r.ok.payload.to_bytes().decode().removeprefix("server:") for r in askers[w].get(key, timeout=1.0) if r.ok is not None}

    def cell(w, key):
        q = "Q" if answers[w, key] else "-"
        v = "V" if any(w in answers[o, key] for o in who) else "-"
        return q + v

    _print_matrix("queries (Q: got an answer, V: its queryable answered someone)", who, keys, cell)
    for w in who:
        for key in keys:
            want = {o for o in who if allowed(rules, o, "serve", key)} if allowed(rules, w, "query", key) else set()
            assert answers[w, key] == want, (w, key)
    assert answers[OPERATOR, k.policy_control(1)] == {"policy1"}
    assert answers[OPERATOR, k.sim_control()] == {"sim"}


def test_liveliness_tokens_and_watchers_follow_the_rules(acl_fleet, run_name):
    k, rules = Keys(run_name), acl_fleet.rules
    keys, who = alive_keys(k, N_USV), list(rules)
    observer = acl_fleet.login(OPERATOR).liveliness().declare_subscriber(k.alive_all(), zenoh.handlers.FifoChannel(1024))
    # --- tokens: one identity at a time declares every token; the operator sees which ones the router let through
    shown = {}
    for w in who:
        s = acl_fleet.login(w)
        tokens = [s.liveliness().declare_token(key) for key in keys]
        time.sleep(0.3)
        shown[w] = {str(x.key_expr) for x in _drain(observer) if x.kind == zenoh.SampleKind.PUT}
        for t in tokens:
            t.undeclare()
        time.sleep(0.2)
        _drain(observer)
    # --- watchers: the owners hold their tokens; every identity watches (subscriber with history, and a get)
    owners = {key: next(w for w in who if allowed(rules, w, "token", key)) for key in keys}
    held = [acl_fleet.login(o).liveliness().declare_token(key) for key, o in owners.items()]
    watchers = {}
    for w in who:
        s = acl_fleet.login(w)
        for key in keys:
            watchers[w, key] = s.liveliness().declare_subscriber(key, zenoh.handlers.FifoChannel(64), history=True)
        # the wide watcher in a session of its own: a session hands what it receives to all its matching subscribers
        watchers[w, k.alive_all()] = acl_fleet.login(w).liveliness().declare_subscriber(k.alive_all(), zenoh.handlers.FifoChannel(64), history=True)
    time.sleep(SETTLE_S)
    seen = {(w, key): {str(x.key_expr) for x in _drain(h)} for (w, key), h in watchers.items()}
    queried = {w: {str(r.ok.key_expr) for r in acl_fleet.login(w).liveliness().get(k.alive_all(), timeout=1.0) if r.ok is not None} for w in who}

    def cell(w, key):
        return ("T" if key in shown[w] else "-") + ("W" if key in seen[w, key] else "-")

    _print_matrix("liveliness (T: its token is seen, W: it sees the token)", who, keys, cell)
    assert len(held) == len(keys)
    for w in who:
        assert shown[w] == {key for key in keys if allowed(rules, w, "token", key)}, w
        wide = set(keys) if allowed(rules, w, "watch", k.alive_all()) else set()
        assert seen[w, k.alive_all()] == wide and queried[w] == wide, w
        for key in keys:
            assert seen[w, key] == ({key} if allowed(rules, w, "watch", key) else set()), (w, key)
    assert shown["policy0"] == {k.alive("policy", 0)} and seen["sim", k.alive_all()] == set(keys)


def test_unauthenticated_and_wrong_password_clients_cannot_connect(acl_fleet):
    with pytest.raises(zenoh.ZError):
        open_session(ZenohSettings(connect=(acl_fleet.endpoint,))).close()
    with pytest.raises(zenoh.ZError):
        open_session(ZenohSettings(connect=(acl_fleet.endpoint,), auth=("policy3", "not-the-password"))).close()


def test_health_check_sees_its_own_token_only(acl_fleet, run_name):
    from services.fleet.health import alive

    k = Keys(run_name)
    policy1 = acl_fleet.login("policy1")
    token = policy1.liveliness().declare_token(k.alive("policy", 1))
    other = acl_fleet.login("policy0").liveliness().declare_token(k.alive("policy", 0))
    time.sleep(0.3)
    settings = ZenohSettings(connect=(acl_fleet.endpoint,), auth=("policy1", acl_fleet.creds["policy1"]))
    assert alive(settings, k.alive("policy", 1))
    assert not alive(settings, k.alive("policy", 0), timeout_s=0.5)
    token.undeclare()
    other.undeclare()


def test_rule_set_is_least_privilege(run_name):
    """The statements of docs/security.md, checked on the model the router config is built from."""
    k, rules = Keys(run_name), grants(4, run_name)
    vessels = [w for w in rules if w.startswith(("perception", "policy"))]
    for key in (k.sim_clock(), k.truth(), k.sensor(2, "nav")):
        assert [w for w in rules if allowed(rules, w, "put", key)] == ["sim"]
    assert [w for w in rules if allowed(rules, w, "put", k.shore_command(2))] == ["shore"]
    assert [w for w in rules if allowed(rules, w, "put", k.action(2))] == ["policy2"]
    assert [w for w in rules if allowed(rules, w, "put", k.entities(2))] == ["perception2"]
    assert [w for w in rules if allowed(rules, w, "query", k.policy_control(2))] == [OPERATOR]
    assert [w for w in rules if allowed(rules, w, "query", k.sim_control())] == [OPERATOR]
    assert [w for w in rules if allowed(rules, w, "serve", k.policy_control(2))] == ["policy2"]
    for w in vessels:
        i = int(w.removeprefix("perception").removeprefix("policy"))
        heard = {key for key in fleet_keys(k, 4) if allowed(rules, w, "sub", key)}
        own = {k.sensor(i, s) for s in SENSOR_STREAMS} if w.startswith("perception") else {k.entities(i), k.shore_command(i)}
        assert heard == own | {k.sim_clock()}, w
        assert [key for key in alive_keys(k, 4) if allowed(rules, w, "token", key)] == [k.alive(w.rstrip("0123456789"), i)]
    assert not any(allowed(rules, OPERATOR, "put", key) for key in fleet_keys(k, 4) if key not in (k.sim_control(), k.fault_events()))
    assert not any(allowed(rules, w, op, f"fleet/other/usv/{0}/action") for w in rules for op in ("put", "sub"))


def test_a_vessel_router_logs_in_upstream_and_holds_its_vessel_to_its_own_keys(tmp_path, run_name):
    k = Keys(run_name)
    main_ep, vessel_port = f"tcp/127.0.0.1:{free_tcp_port()}", free_tcp_port()
    vessel_ep = f"tcp/127.0.0.1:{vessel_port}"
    rules = grants(2, run_name, vessel_routers=True)
    secrets = tmp_path / "secrets"
    creds = write_credentials(secrets, users(2, vessel_routers=True))
    dictionary = str(secrets / "credentials.txt")
    main_conf = router_config(rules, main_ep, dictionary) | {"id": "a1b2c3d4e5f60718293a4b5c6d7e8f90"}
    main = zenoh.open(zenoh.Config.from_json5(json.dumps(main_conf)))
    (tmp_path / "router-0.json5").write_text(json.dumps(vessel_router_config(rules, 0, vessel_ep, main_ep, main_conf["id"], dictionary)))
    env = dict(os.environ, FLEET_ZENOH_CREDENTIALS=str(secrets / "router0.cred"))
    vessel_router = subprocess.Popen([sys.executable, "-m", "services.fleet.router", "--config", str(tmp_path / "router-0.json5")],
                                     cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sessions = []

    def login(who: str, endpoint: str) -> zenoh.Session:
        sessions.append(open_session(ZenohSettings(connect=(endpoint,), auth=(who, creds[who]))))
        return sessions[-1]

    try:
        def listens() -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", vessel_port)) == 0

        assert wait_for(listens, 20)
        sim = login("sim", main_ep)
        actions = sim.declare_subscriber(k.all_actions(), zenoh.handlers.FifoChannel(64))
        own = login("perception0", vessel_ep).declare_subscriber(k.sensors_of(0), zenoh.handlers.FifoChannel(64))
        stranger = login("perception1", vessel_ep)  # a valid login, but not one of this router's vessel
        spied = stranger.declare_subscriber(k.sensors_of(1), zenoh.handlers.FifoChannel(64))
        policy0 = login("policy0", vessel_ep).declare_publisher(k.action(0), **DECISION_QOS)
        forged = stranger.declare_publisher(k.action(1), **DECISION_QOS)
        time.sleep(1.5)
        for i in (0, 1):
            sim.put(k.sensor(i, "nav"), f"nav{i}".encode())
        policy0.put(b"a0")
        forged.put(b"a1")
        stranger.put(k.action(1), b"a1-plain")
        time.sleep(0.8)
        with pytest.raises(zenoh.ZError):
            open_session(ZenohSettings(connect=(vessel_ep,))).close()
        assert [s.payload.to_bytes() for s in _drain(own)] == [b"nav0"]
        assert _drain(spied) == []
        assert [s.payload.to_bytes() for s in _drain(actions)] == [b"a0"]
    finally:
        for s in sessions:
            s.close()
        vessel_router.terminate()
        vessel_router.wait(timeout=20)
        main.close()
