"""The deployment's router ACL, run for real on loopback: vessels hear and say only their own keys."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from protocol.keys import Keys
from services.fleet.acl import credentials, write_deploy_files
from tests.net import free_tcp_port

SECRET = "test-secret"


def _client(endpoint: str, user: str | None = None, pw: str | None = None) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if user:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(pw))
    return zenoh.open(c)


@pytest.fixture
def acl_router(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    conf_path, _ = write_deploy_files(tmp_path, n_usv=8, secret=SECRET, listen=endpoint)
    router = zenoh.open(zenoh.Config.from_file(str(conf_path)))
    try:
        yield endpoint
    finally:
        router.close()


def _drain(sub) -> list[bytes]:
    return [s.payload.to_bytes() for s in iter(sub.try_recv, None)]


def test_vessel_hears_only_its_own_streams_and_speaks_only_its_own_keys(acl_router):
    keys, creds = Keys("acl"), credentials(8, SECRET)
    sim = _client(acl_router, "sim", creds["sim"])
    usv3 = _client(acl_router, "usv3", creds["usv3"])
    try:
        own = usv3.declare_subscriber(keys.sensor(3, "nav"), zenoh.handlers.FifoChannel(100))
        other = usv3.declare_subscriber(keys.sensor(5, "nav"), zenoh.handlers.FifoChannel(100))
        wild = usv3.declare_subscriber("fleet/**", zenoh.handlers.FifoChannel(100))
        actions = sim.declare_subscriber(keys.all_actions(), zenoh.handlers.FifoChannel(100))
        time.sleep(0.5)
        sim.put(keys.sensor(3, "nav"), b"own")
        sim.put(keys.sensor(5, "nav"), b"usv5-nav")
        sim.put(keys.truth(), b"truth")
        usv3.put(keys.action(3), b"a3")
        usv3.put(keys.action(5), b"spoofed-a5")
        time.sleep(0.7)
        assert _drain(own) == [b"own"]
        assert _drain(other) == []
        assert b"usv5-nav" not in _drain(wild) and b"truth" not in _drain(wild)
        assert _drain(actions) == [b"a3"]
    finally:
        usv3.close()
        sim.close()


def test_unauthenticated_and_wrong_password_clients_get_nothing(acl_router):
    with pytest.raises(zenoh.ZError):
        _client(acl_router).close()
    with pytest.raises(zenoh.ZError):
        _client(acl_router, "usv3", "not-the-password").close()


def test_health_check_sees_own_token_under_acl(acl_router):
    from services.fleet.health import alive
    from services.transport import ZenohSettings

    keys, creds = Keys("acl"), credentials(8, SECRET)
    usv3 = _client(acl_router, "usv3", creds["usv3"])
    try:
        token = usv3.liveliness().declare_token(keys.alive("policy", 3))
        time.sleep(0.3)
        auth = {"transport/auth/usrpwd/user": json.dumps("usv3"), "transport/auth/usrpwd/password": json.dumps(creds["usv3"])}
        settings = ZenohSettings(connect=(acl_router,), extra=auth)
        assert alive(settings, keys.alive("policy", 3))
        assert not alive(settings, keys.alive("policy", 5), timeout_s=0.5)
        token.undeclare()
    finally:
        usv3.close()
