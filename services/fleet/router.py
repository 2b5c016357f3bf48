"""The fleet's Zenoh router, and a count of what its access control refused.

`fleet up` runs the router inside its own process (`AclLog` + `zenoh.open`); containers, vessel
routers and tests run this module instead: `python -m services.fleet.router --config FILE`.

Zenoh 1.x keeps no counter of refused messages or failed logins (its admin space has none), but
it logs each decision: the ACL interceptor at trace level ("... is unauthorized to Put (ingress)
on KEY"), the usrpwd handshake at debug level ("Invalid password"). `AclLog` turns those lines
into counts: every refusal is counted, each kind is logged once (docs/security.md).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import zenoh

from services.transport import ZenohSettings, env_credentials, make_config

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
AUTH_TARGET = "zenoh_transport::unicast::establishment::accept"
LOG_DIRECTIVES = f"{ACL_TARGET}=trace,{AUTH_TARGET}=debug"
"""Zenoh log levels at which a refusal is written (per message for the ACL; per handshake for logins)."""
PIPE_BYTES = 1 << 20
"""The log pipe's buffer: Zenoh's routing threads write into it, so it must never fill while we read."""
WRITE_EVERY_S = 1.0
"""How often the counts file is rewritten while denials come in."""
MAX_KINDS = 1000
"""Distinct (who, message, key) entries kept per table; a client spraying random keys is counted under `OTHER`."""
OTHER = "(other kinds)"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_SUBJECT = re.compile(r"(?P<zid>[0-9a-f]{6,32}) on \S*?Username\((?P<user>[^)]*)\)")
_DENIED = re.compile(r"(?P<zid>[0-9a-f]{6,32}) (?:on \S+ )?is unauthorized to (?P<what>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_AUTH = re.compile(r"UsrPwd extension - (?P<why>.+?)\. at ")
_ALLOWED = re.compile(r"(?P<zid>[0-9a-f]{6,32}) (?:on \S+ )?is authorized to (?P<what>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_ALLOWED_MARK = " is authorized to "
"""In every line of a message the ACL passed, never in a refusal's (" is unauthorized to ")."""
_THREAD = re.compile(r"ThreadId\((?P<t>\d+)\)")
_CACHING = re.compile(r"ACL \((?P<flow>ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")


class AclLog:
    """Counts the router's refusals from Zenoh's log lines; `feed` takes one line.

    Ingress refusals (a client tried something it may not) are counted per kind and logged once per
    identity and message type; egress ones (the router not passing a client what it may not hear)
    are counted only."""

    def __init__(self, out: Path | None = None, emit: Callable[[str], None] = print) -> None:
        self.out, self.emit = out, emit
        self.refused: Counter[str] = Counter()
        self.filtered: Counter[str] = Counter()
        self.logins: Counter[str] = Counter()
        self._users: dict[str, str] = {}
        self._subjects: set[str] = set()
        """Subject prefixes of allowed-message lines already read for who is who (the same few repeat per message)."""
        self._logged: set[tuple[str, str]] = set()
        self._caching: dict[str, tuple[str, str]] = {}
        """thread -> (flow, key) while Zenoh precomputes every message type's answer for a new key (not a refusal)."""
        self._lock = threading.Lock()
        self._dirty = False
        self._written_at = 0.0

    def feed(self, line: str) -> bool:
        """True if the line was one of the ACL's or the login handshake's (consumed)."""
        if not self._caching and _ALLOWED_MARK in line and ACL_TARGET in line:
            # The bulk: one line per message the ACL let through (~90 per step for 4 vessels); only who is who matters.
            subject = line[line.find(ACL_TARGET) + len(ACL_TARGET) : line.find(_ALLOWED_MARK)]
            if "Username(" in subject and subject not in self._subjects:
                if len(self._subjects) >= MAX_KINDS:  # sessions come and go: forget the old ones, relearn the rest
                    self._subjects.clear()
                self._subjects.add(subject)
                for m in _SUBJECT.finditer(subject):
                    self._users[m["zid"]] = m["user"] or "(none)"
            return True
        line = _ANSI.sub("", line)
        if ACL_TARGET in line:
            for m in _SUBJECT.finditer(line):
                self._users[m["zid"]] = m["user"] or "(none)"
            t = _THREAD.search(line)
            thread = t["t"] if t else ""
            c = _CACHING.search(line)
            if c:
                self._caching[thread] = (c["flow"], c["key"])
                return True
            m = _DENIED.search(line) or _ALLOWED.search(line)
            if m and "Using cached result" not in line and self._caching.get(thread) == (m["flow"], m["key"]):
                return True  # part of the precomputation, not a message
            self._caching.pop(thread, None)
            m = _DENIED.search(line)
            if m:
                who = self._users.get(m["zid"], f"zid:{m['zid']}")
                kind = f"{who} {m['what']} ({m['flow']}) on {m['key']}"
                with self._lock:
                    table = self.refused if m["flow"] == "ingress" else self.filtered
                    table[kind if kind in table or len(table) < MAX_KINDS else OTHER] += 1
                    self._dirty = True
                    first = m["flow"] == "ingress" and (who, m["what"]) not in self._logged
                    self._logged.add((who, m["what"]))
                if first:
                    self.emit(f"[router] refused {kind} (this identity's further {m['what']} refusals are only counted, in {self.out or 'the router'})")
            self._maybe_write()
            return True
        if AUTH_TARGET in line:
            m = _AUTH.search(line)
            if m:
                with self._lock:
                    self.logins[m["why"]] += 1
                    self._dirty = True
                    first = self.logins[m["why"]] == 1
                if first:
                    self.emit(f"[router] refused a login: {m['why']} (logged once; counted)")
                self._maybe_write()
            return True
        return False

    def snapshot(self) -> dict:
        with self._lock:
            return {
                "refused_total": sum(self.refused.values()), "login_failures_total": sum(self.logins.values()),
                "refused": dict(self.refused), "login_failures": dict(self.logins), "filtered_egress": dict(self.filtered),
            }

    def _maybe_write(self) -> None:
        if self.out is not None and self._dirty and time.monotonic() - self._written_at >= WRITE_EVERY_S:
            self.write()

    def write(self) -> None:
        if self.out is None:
            return
        self._dirty, self._written_at = False, time.monotonic()
        tmp = self.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.snapshot(), indent=1, sort_keys=True) + "\n")
        os.replace(tmp, self.out)


class ZenohLogCapture:
    """Route this process's Zenoh log (Rust writes it to fd 1) through `AclLog`; other lines pass through.

    Python's `sys.stdout` keeps writing to the real stdout. Zenoh's log can be set up once per
    process, so this is for a process that runs one router: `fleet up`, or this module."""

    def __init__(self, log: AclLog) -> None:
        self.log = log
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        sys.stdout.flush()
        self._saved = os.dup(1)
        r, w = os.pipe()
        try:
            fcntl.fcntl(w, 1031, PIPE_BYTES)  # F_SETPIPE_SZ
        except OSError:
            pass
        os.dup2(w, 1)
        os.close(w)
        sys.stdout = open(self._saved, "w", buffering=1, closefd=False)
        self._thread = threading.Thread(target=self._pump, args=(r,), name="zenoh-log", daemon=True)
        self._thread.start()
        old = os.environ.get("RUST_LOG")
        os.environ["RUST_LOG"] = f"{old or 'warn'},{LOG_DIRECTIVES}"
        try:
            zenoh.init_log_from_env_or("warn")
        finally:
            if old is None:
                os.environ.pop("RUST_LOG")
            else:
                os.environ["RUST_LOG"] = old

    def _pump(self, r: int) -> None:
        with open(r, errors="replace") as pipe:
            for line in pipe:
                if not self.log.feed(line):
                    sys.stdout.write(_ANSI.sub("", line))
        self.log.write()

    def stop(self) -> None:
        """Give fd 1 back (the pipe closes, the reader drains it and writes the final counts)."""
        if self._thread is None:
            return
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        self._thread.join(timeout=5)
        self._thread = None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.router", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", default=None, help="endpoint to listen on (default: the config's, else tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], help="another router to connect to (repeatable)")
    p.add_argument("--config", default=None, help="Zenoh JSON5 config file, e.g. one with access control (services.fleet.acl)")
    p.add_argument("--denials", default=None, metavar="FILE.json", help="keep the counts of refused messages and logins here")
    args = p.parse_args(argv)
    capture = ZenohLogCapture(AclLog(Path(args.denials) if args.denials else None)) if args.config else None
    if capture:
        capture.start()
    if args.config:
        conf = zenoh.Config.from_file(args.config)
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        if args.listen:
            conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
        if args.connect:
            conf.insert_json5("connect/endpoints", json.dumps(args.connect))
        login = env_credentials()  # a vessel router logs in to the main router as router<i>
        if login:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(login[0]))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(login[1]))
    else:
        conf = make_config(ZenohSettings(connect=tuple(args.connect), listen=(args.listen or "tcp/127.0.0.1:7447",), mode="router"))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        with zenoh.open(conf):
            print(f"router listening on {args.listen or 'the config endpoints'}", flush=True)
            stop.wait()
    finally:
        if capture:
            capture.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
