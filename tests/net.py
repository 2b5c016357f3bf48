"""Loopback helpers for tests and benchmarks (never used by the services themselves)."""

from __future__ import annotations

import socket


def free_tcp_port() -> int:
    """A TCP port free on loopback right now (tests give every router its own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
