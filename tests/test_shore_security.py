"""Who may talk to the shore station: token on every POST and on the map, Host allow-list,
hostile bodies refused and counted, and a schema-driven fuzz run against a live uvicorn."""

from __future__ import annotations

import http.client
import json
import logging
import threading
import time

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, given, settings
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from services.shore_station.access import DecadeLog, Gate, allowed_hosts, bearer, page_verdict, resolve_token
from services.shore_station.api import create_app
from services.shore_station.fake import fed_station
from services.shore_station.map import ShoreMap
from tests.net import free_tcp_port

TOKEN = "sec-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class LiveApi:
    """A real Station behind a real uvicorn on a free loopback port."""

    def __init__(self, open_reads: bool = True) -> None:
        self.port = free_tcp_port()
        self.station, wall = fed_station(n_usv=2, t_end=10.0)
        self.gate = Gate(TOKEN, hosts=allowed_hosts("127.0.0.1"), open_reads=open_reads)
        app = create_app(self.station, gate=self.gate, wall=wall)
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    lifespan="off", access_log=False))  # fmt: skip
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveApi:
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started and time.monotonic() < deadline:
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5)

    def request(self, method: str, path: str, body: str | bytes | None = None, headers: dict | None = None):
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        hdrs = {"Content-Type": "application/json", **(headers or {})}
        c.request(method, path, body=body, headers=hdrs)
        r = c.getresponse()
        data = r.read()
        c.close()
        return r.status, dict(r.getheaders()), data


@pytest.fixture(scope="module")
def live():
    with LiveApi() as api:
        yield api


def test_posts_need_the_token_and_refusals_are_counted_in_health(live):
    before = dict(live.gate.refused)
    status, headers, _ = live.request("POST", "/vessels/0/command", '{"command": "hold"}')
    assert status == 401 and headers.get("www-authenticate") == "Bearer"
    status, _, _ = live.request("POST", "/link/0/faults", '{"cut_s": 3}', {"Authorization": "Bearer wrong"})
    assert status == 403
    status, _, _ = live.request("POST", "/vessels/0/command", '{"command": "hold"}', AUTH)
    assert status == 202
    status, _, body = live.request("GET", "/health")  # reads stay open on loopback
    refused = json.loads(body)["refused"]
    assert status == 200
    assert refused["no_token"] == before.get("no_token", 0) + 1 and refused["bad_token"] == before.get("bad_token", 0) + 1
    assert "token" not in (json.loads(body)["map_url"] or "")


def test_a_foreign_host_header_is_refused_with_421(live):
    status, _, body = live.request("GET", "/fleet", headers={"Host": "attacker.example:8000"})
    assert status == 421 and b"attacker.example" in body
    for host in (f"127.0.0.1:{live.port}", f"localhost:{live.port}", f"[::1]:{live.port}"):
        assert live.request("GET", "/fleet", headers={"Host": host})[0] == 200
    assert live.gate.refused["host"] >= 1


@pytest.mark.parametrize("body", ['{"set": {"loss": NaN}}', '{"cut_s": Infinity}', '{"set": {"latency_s": -Infinity}}',
                                  '{"at_s": NaN, "cut_s": 1}', '{"set": {"up": NaN}}'])  # fmt: skip
def test_non_finite_numbers_are_a_short_422_not_a_500(live, body):
    status, _, data = live.request("POST", "/link/0/faults", body, AUTH)
    assert status == 422 and len(data) < 1000, data
    json.loads(data)  # valid JSON: the NaN it quotes is spelled as a string


def test_a_flood_of_hostile_bodies_costs_a_few_log_lines(live, caplog):
    caplog.set_level(logging.WARNING)
    sizes = [len(live.request("POST", "/link/1/faults", '{"set": {"loss": NaN}}', AUTH)[2]) for _ in range(200)]
    assert max(sizes) < 1000
    assert len([r for r in caplog.records if r.name.startswith("shore")]) <= 3  # at the 1st, 10th, 100th ... only


def test_reads_need_the_token_when_the_api_is_not_on_loopback_only():
    with LiveApi(open_reads=False) as api:
        assert api.request("GET", "/fleet")[0] == 401
        assert api.request("GET", "/fleet", headers=AUTH)[0] == 200
        doc = json.loads(api.request("GET", "/openapi.json")[2])
        assert doc["paths"]["/fleet"]["get"].get("security"), "closed reads are declared in the OpenAPI document"


def test_token_comes_from_the_environment_or_is_made_fresh():
    assert resolve_token({"FLEET_API_TOKEN": "abc"}) == ("abc", False)
    made, generated = resolve_token({"FLEET_API_TOKEN": " "})
    assert generated and len(made) >= 32 and made != resolve_token({})[0]
    for bad in ("", "a b", "x;y"):
        with pytest.raises(ValueError, match="FLEET_API_TOKEN"):
            Gate(bad)
    assert bearer("Bearer xyz") == "xyz" and bearer("Basic xyz") is None and bearer("Bearer ") is None
    g = Gate("t")
    assert g.for_hosts(frozenset()).refusals is g.refusals  # map and API refusals land in one counter


@pytest.mark.parametrize("host,ok", [("127.0.0.1:8000", True), ("localhost:18080", True), ("[::1]:80", True),
                                     ("LOCALHOST", True), ("evil.example:8000", False), ("127.0.0.1.evil.example", False),
                                     ("127.0.0.1:80x", False), ("[::1]x", False), ("", False)])  # fmt: skip
def test_host_allow_list_is_by_name(host, ok):
    assert Gate("t").host_ok(host) is ok


def test_refusals_are_logged_at_1_10_100(caplog):
    caplog.set_level(logging.WARNING)
    d = DecadeLog(logging.getLogger("shore.test"))
    for _ in range(150):
        d("x", "refused")
    assert [r.getMessage().split("#")[1].split(";")[0] for r in caplog.records] == ["1", "10", "100"]


def test_map_rule_host_origin_token_cookie():
    gate = Gate(TOKEN, hosts=allowed_hosts("127.0.0.1"))
    ok = {"Host": "127.0.0.1:8080"}
    assert page_verdict(gate, "/", ok, "c").status == 401
    assert page_verdict(gate, "/?token=nope", ok, "c").status == 403
    v = page_verdict(gate, f"/?token={TOKEN}&websocket=x", ok, "c")
    assert v.redirect == "/?websocket=x"
    assert page_verdict(gate, "/", {**ok, "Cookie": f"c={TOKEN}"}, "c").status == 0
    assert page_verdict(gate, "/", {**ok, "Cookie": "c=nope"}, "c").status == 403
    assert page_verdict(gate, "/", {"Host": "evil.example:8080", "Cookie": f"c={TOKEN}"}, "c").status == 421
    ws = {**ok, "Upgrade": "websocket", "Cookie": f"c={TOKEN}"}
    assert page_verdict(gate, "/", {**ws, "Origin": "http://127.0.0.1:8080"}, "c").status == 0
    assert page_verdict(gate, "/", {**ws, "Origin": "http://evil.example"}, "c").status == 403


def test_the_viser_page_and_websocket_refuse_a_client_without_the_token():
    st, wall = fed_station(n_usv=1, t_end=4.0)
    m = ShoreMap(st, port=0, wall=wall, gate=Gate(TOKEN))
    try:
        port = m.server.get_port()
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        c.request("GET", "/")
        assert c.getresponse().status == 401
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        c.request("GET", f"/?token={TOKEN}")
        r = c.getresponse()
        cookie = r.getheader("Set-Cookie").split(";")[0]
        assert r.status == 303 and r.getheader("Location") == "/" and "HttpOnly" in r.getheader("Set-Cookie")
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        c.request("GET", "/", headers={"Cookie": cookie})
        r = c.getresponse()
        assert r.status == 200 and b"Software WebGL rendering detected" in r.read()  # the notice closer is in the page
        with pytest.raises(InvalidStatus) as no_token:
            connect(f"ws://127.0.0.1:{port}/", subprotocols=["viser-v1.1.1"], open_timeout=5)
        assert no_token.value.response.status_code == 401
        with pytest.raises(InvalidStatus) as foreign:
            connect(f"ws://127.0.0.1:{port}/", origin="http://evil.example", additional_headers={"Cookie": cookie},
                    open_timeout=5)  # fmt: skip
        assert foreign.value.response.status_code == 403
        with connect(f"ws://127.0.0.1:{port}/", origin=f"http://127.0.0.1:{port}", additional_headers={"Cookie": cookie},
                     subprotocols=["viser-v1.1.1"], open_timeout=5) as ws:  # fmt: skip
            assert ws.recv(timeout=10)  # viser starts sending the scene
        assert m.gate.refused["no_token"] >= 2 and m.gate.refused["origin"] == 1
    finally:
        m.close()


# ------------------------------------------------------------------ schemathesis, live


def fuzz_live(api: LiveApi, examples: int) -> int:
    """Every operation of the live station's own OpenAPI document, `examples` cases each; returns cases run."""
    schema = schemathesis.openapi.from_url(f"{api.url}/openapi.json")
    ran = 0
    for result in schema.get_all_operations():
        op = result.ok()

        @given(case=op.as_strategy())
        @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def check(case):
            nonlocal ran
            ran += 1
            response = case.call(headers=AUTH)
            assert response.status_code < 500, (case.method, case.path, response.text)
            case.validate_response(response)  # positive_data_acceptance included: no schema-valid body refused

        check()
    return ran


def test_live_station_fuzz_no_5xx_and_no_schema_valid_body_refused(live):
    assert fuzz_live(live, examples=50) >= 6 * 20


@pytest.mark.slow
def test_live_station_fuzz_long(live):
    assert fuzz_live(live, examples=500) >= 6 * 200


def test_the_service_takes_fleet_api_token_or_makes_and_prints_its_own(monkeypatch):
    from services.shore_station.service import ServiceOptions, ShoreService
    from services.transport import client_settings

    opts = ServiceOptions(zenoh=client_settings("tcp/127.0.0.1:1"), map_port=None, api_port=None)
    monkeypatch.setenv("FLEET_API_TOKEN", "from-the-fleet")
    svc = ShoreService(opts)  # not entered: no Zenoh, no servers
    assert (svc.token, svc.token_generated) == ("from-the-fleet", False)
    monkeypatch.delenv("FLEET_API_TOKEN")
    svc = ShoreService(opts)
    assert svc.token_generated and len(svc.token) >= 32
    assert svc.gate.open_reads  # loopback API: reads open
    closed = ShoreService(ServiceOptions(zenoh=opts.zenoh, map_port=None, api_port=None, api_host="0.0.0.0"))
    assert not closed.gate.open_reads


def test_an_unexpected_error_is_a_short_500_counted_and_logged_once_per_decade(caplog):
    from fastapi.testclient import TestClient

    st, wall = fed_station(n_usv=1, t_end=4.0)
    app = create_app(st, gate=Gate(TOKEN, hosts=frozenset({"testserver"})), wall=wall)

    def boom() -> None:
        raise RuntimeError("a bug")

    app.app.add_api_route("/boom", boom)  # a route that fails, on the real app
    caplog.set_level(logging.WARNING)
    with TestClient(app) as c:
        replies = [c.get("/boom") for _ in range(20)]
        assert {r.status_code for r in replies} == {500} and max(len(r.content) for r in replies) < 200
        assert c.get("/health").json()["errors"] == {"RuntimeError": 20}
    assert len([r for r in caplog.records if "a bug" in r.getMessage()]) == 2  # the 1st and the 10th
    assert not any(r.exc_info for r in caplog.records)


def test_the_api_docs_need_no_internet():
    from fastapi.testclient import TestClient

    from services.shore_station.access import Gate
    from services.shore_station.api import create_app
    from services.shore_station.station import Station, StationConfig

    with TestClient(create_app(Station(StationConfig(n_usv=1)), gate=Gate("t" * 32)), base_url="http://127.0.0.1") as client:
        page = client.get("/docs")
        assert page.status_code == 200
        assert "cdn" not in page.text.lower() and "https://" not in page.text
        for src in [s.split('"')[0] for s in page.text.split('src="')[1:]]:
            assert client.get(src).status_code == 200, src
