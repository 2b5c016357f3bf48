"""Shore API: endpoints with TestClient, the OpenAPI document, and a schema-driven fuzz run (no 500s).

Access rules (tokens, Host, hostile bodies) are in tests/test_shore_security.py; the fuzz run
against a live uvicorn is there too."""

from __future__ import annotations

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings

from protocol.beacon import Mode
from protocol.codec import decode
from protocol.messages import Clock, Command, ShoreCommand
from services.policy.onboard import OnboardReporter
from services.shore_station.access import Gate
from services.shore_station.api import create_app
from services.shore_station.fake import entity_frame as make_frame
from services.shore_station.fake import fed_station

TOKEN = "api-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def gate() -> Gate:
    """TestClient sends `Host: testserver`."""
    return Gate(TOKEN, hosts=frozenset({"testserver"}))


@pytest.fixture
def client():
    st, wall = fed_station()
    with TestClient(create_app(st, gate=gate(), wall=wall), headers=AUTH) as c:
        c.station, c.wall = st, wall
        yield c


def test_fleet_lists_every_vessel_live_with_its_bundle(client):
    r = client.get("/fleet")
    assert r.status_code == 200
    body = r.json()
    assert body["n_usv"] == 3 and body["counts"]["live"] == 3
    assert [v["status"]["bundle"] for v in body["vessels"]] == ["ggt-v0", "ggt-v1", "ggt-v2"]
    assert body["coverage"]["rate"] > 0


def test_vessel_view_and_unknown_vessel_is_404_with_a_reason(client):
    v = client.get("/vessels/1").json()
    assert v["state"] == "live" and abs(v["fix_y"] - (120 + 0.3 * 30)) < 0.5 and v["link"]["received"] >= 29
    r = client.get("/vessels/7")
    assert r.status_code == 404 and "not in this fleet" in r.json()["detail"]
    assert client.get("/vessels/-1").status_code == 422
    assert client.get("/vessels/abc").status_code == 422


def test_fault_cut_makes_the_vessel_stale_and_restore_brings_it_back(client):
    st, wall = client.station, client.wall
    r = client.post("/link/2/faults", json={"cut_s": 30})
    assert r.status_code == 200, r.text
    assert client.get("/link").json()["links"][2]["up"]["in_outage"] is True
    rep = OnboardReporter(2)
    for t in range(32, 80, 2):
        wall.t = 1000.0 + t
        st.on_clock(Clock(step=t // 2, stamp_s=float(t), episode=0, done=False), wall.t)
        for o in rep.step(make_frame(2, float(t), 40 + 1.5 * t, 200 + 0.3 * t, vx=1.5, vy=0.3), mode=Mode.COVERAGE, coverage=0.3, bundle="ggt-v2"):
            st.on_uplink(2, o.frame, o.stamp_s, wall.t)
        st.tick(wall.t)
        if t == 50:
            assert client.get("/vessels/2").json()["state"] == "stale"
    assert client.get("/vessels/2").json()["state"] == "live"
    assert client.get("/link").json()["links"][2]["up"]["stats"]["lost_outage"] >= 29


def test_bad_fault_bodies_are_422_with_a_reason(client):
    r = client.post("/link/0/faults", json={})
    assert r.status_code == 422 and "does nothing" in r.json()["detail"][0]["msg"]
    assert client.post("/link/0/faults", json={"set": {"loss": 2}}).status_code == 422
    assert client.post("/link/0/faults", json={"set": {"lossy": 0.1}}).status_code == 422
    assert client.post("/link/0/faults", json={"direction": "sideways", "cut_s": 3}).status_code == 422
    assert client.post("/link/9/faults", json={"cut_s": 3}).status_code == 404
    r = client.post("/link/0/faults", json={"set": {"loss": 0.5, "latency_s": 1.0}, "direction": "up"})
    assert r.status_code == 200 and r.json()["set"] == {"loss": 0.5, "latency_s": 1.0}


def test_command_goes_out_on_the_downlink_as_a_shore_command(client):
    st, wall = client.station, client.wall
    r = client.post("/vessels/1/command", json={"command": "hold"})
    assert r.status_code == 202, r.text
    wall.t += 1.0
    out = st.tick(wall.t)
    assert [u for u, _ in out] == [1]
    msg = decode(out[0][1], ShoreCommand)
    assert (msg.usv, msg.command) == (1, Command.HOLD)
    assert client.post("/vessels/1/command", json={"command": "dance"}).status_code == 422
    assert client.post("/vessels/5/command", json={"command": "hold"}).status_code == 404


def test_health_and_openapi_document(client):
    h = client.get("/health").json()
    assert h["ok"] and h["n_usv"] == 3 and h["frames_in"] > 0
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for p in ("/fleet", "/vessels/{usv}", "/link", "/link/{usv}/faults", "/vessels/{usv}/command", "/health"):
        assert p in paths
    assert "FaultIn" in doc["components"]["schemas"]


_st, _wall = fed_station(n_usv=2, t_end=10.0)
schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(_st, gate=gate(), wall=_wall))


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_fuzz_every_endpoint_never_500s_and_accepts_every_schema_valid_body(case):
    response = case.call(headers=AUTH)
    assert response.status_code < 500, (case.method, case.path, response.text)
    case.validate_response(response)  # positive_data_acceptance included: a schema-valid body is never a 4xx
