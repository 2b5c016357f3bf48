"""A supervised process waits for its router instead of exiting: `open_session` retries while `FLEET_PROCESS` is set."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from services import transport
from services.transport import ENV_PROCESS, client_settings, open_session, router_settings
from tests.net import free_tcp_port


def test_supervised_client_connects_once_its_router_comes_up(monkeypatch):
    monkeypatch.setenv(ENV_PROCESS, "policy-3")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    result: dict = {}

    def connect() -> None:
        t0 = time.monotonic()
        try:
            result["session"] = open_session(client_settings(endpoint))
        except zenoh.ZError as exc:  # pragma: no cover - the failure the test reports
            result["error"] = exc
        result["s"] = time.monotonic() - t0

    thread = threading.Thread(target=connect)
    thread.start()
    time.sleep(1.0)  # the router is down for the first second, as while a vessel's router restarts
    router = open_session(router_settings(endpoint))
    try:
        thread.join(timeout=transport.SUPERVISED_OPEN_RETRY_S + 5)
        assert "session" in result, result.get("error")
        assert 1.0 <= result["s"] < 1.0 + 2.0, f"connected {result['s']:.2f} s after the start (router up at 1.0 s)"
        result["session"].close()
    finally:
        router.close()


def test_unsupervised_client_fails_at_once_and_a_supervised_one_gives_up(monkeypatch):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    monkeypatch.delenv(ENV_PROCESS, raising=False)
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        open_session(client_settings(endpoint))
    assert time.monotonic() - t0 < transport.SUPERVISED_OPEN_RETRY_S / 2, (
        "a tool or test run by hand is not kept waiting"
    )
    monkeypatch.setenv(ENV_PROCESS, "perception-0")
    monkeypatch.setattr(transport, "SUPERVISED_OPEN_RETRY_S", 0.6)
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        open_session(client_settings(endpoint))
    assert 0.6 <= time.monotonic() - t0 < 3.0, "the retry has a deadline: no router at all still ends in the error"
