"""Who may talk to the shore station: the operator's token, the Host allow-list, counted refusals.

One `Gate` per station, shared by the API (`api.py`) and the map (`map.py`). The token comes
from `FLEET_API_TOKEN` (`./fleet up` generates one per run) or, when that is unset, is made
here and printed with the URLs, as Jupyter does. Tokens are compared in constant time; the
Host header must name this machine's loopback or the bound address (DNS rebinding). Every
refusal is counted by reason and logged at the 1st, 10th, 100th ... of its kind.
"""

from __future__ import annotations

import dataclasses
import hmac
import ipaddress
import logging
import os
import re
import secrets
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qsl, urlencode, urlsplit

TOKEN_ENV = "FLEET_API_TOKEN"
"""Environment variable carrying the operator token (set by `./fleet up`)."""
TOKEN_CHARS = re.compile(r"[A-Za-z0-9._~-]+")
"""What a token may hold: it travels in the map URL and its cookie unescaped."""
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
"""Host names every station answers to, whatever address it binds."""

log = logging.getLogger("shore.access")


def resolve_token(environ: Mapping[str, str] = os.environ) -> tuple[str, bool]:
    """(token, generated): `FLEET_API_TOKEN` when set and non-empty, else a fresh random one."""
    token = environ.get(TOKEN_ENV, "").strip()
    if token:
        return token, False
    return secrets.token_urlsafe(24), True


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and `localhost`; False for 0.0.0.0 and every other address."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def allowed_hosts(bound_host: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """Host names a server bound at `bound_host` answers to: loopback names, the bound one, `extra`.

    Names, not ports: DNS rebinding is a foreign name pointing at us, and a published container
    port (`-p 18080:8080`) must still work on localhost."""
    names = set(LOOPBACK_NAMES) | {h.lower() for h in extra}
    if bound_host not in ("0.0.0.0", "::", ""):
        names.add(f"[{bound_host}]" if ":" in bound_host else bound_host)
    return frozenset(names)


def host_name(host: str) -> str | None:
    """The name of a Host header value (`[::1]:8080` -> `[::1]`), or None when it is malformed."""
    host = host.strip().lower()
    if host.startswith("["):
        name, sep, rest = host.partition("]")
        if not sep or (rest and not rest.startswith(":")):
            return None
        name, port = name + "]", rest[1:]
    else:
        name, _, port = host.partition(":")
    if not name or (port and not port.isdigit()):
        return None
    return name


class DecadeLog:
    """Counts events by kind and logs the 1st, 10th, 100th ... of each: a flood costs a few lines."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, kind: str, message: str, level: int = logging.WARNING) -> int:
        with self._lock:
            n = self.counts[kind] = self.counts.get(kind, 0) + 1
        if n == 10 ** (len(str(n)) - 1):  # 1, 10, 100, ...
            self.logger.log(level, "%s (%s #%d; logged at 1, 10, 100, ...)", message, kind, n)
        return n


@dataclass
class Gate:
    """The token and the Host allow-list of one station, with its refusal counters."""

    token: str
    hosts: frozenset[str] = field(default_factory=lambda: allowed_hosts("127.0.0.1"))
    open_reads: bool = True
    """GETs without a token: yes when the API binds loopback only (docs/architecture.md §7)."""
    refusals: DecadeLog = field(default_factory=lambda: DecadeLog(log), repr=False)
    """Refusals by reason; shared by the gates `for_hosts` makes, so the API shows the map's too."""

    def __post_init__(self) -> None:
        if not TOKEN_CHARS.fullmatch(self.token):
            raise ValueError(f"{TOKEN_ENV} must be non-empty letters, digits and -._~ (it travels in a URL and a "
                             "cookie); `python -c 'import secrets; print(secrets.token_urlsafe(24))'` makes one")  # fmt: skip

    def for_hosts(self, hosts: frozenset[str]) -> Gate:
        """The same token and counters, for a server with its own Host allow-list (its own bind address)."""
        return dataclasses.replace(self, hosts=hosts)

    def host_ok(self, host: str | None) -> bool:
        return host is not None and host_name(host) in self.hosts

    def token_ok(self, presented: str | None) -> bool:
        """Constant-time comparison; None or empty never matches."""
        if not presented:
            return False
        return hmac.compare_digest(presented.encode("utf-8", "replace"), self.token.encode())

    def refuse(self, reason: str, detail: str) -> None:
        """Count one refusal of kind `reason` (host, no_token, bad_token, origin, bad_body)."""
        self.refusals(reason, f"shore refused a request: {detail}")

    @property
    def refused(self) -> dict[str, int]:
        return dict(self.refusals.counts)


def bearer(authorization: str | None) -> str | None:
    """The token of an `Authorization: Bearer <token>` header, else None."""
    if not authorization:
        return None
    scheme, _, value = authorization.strip().partition(" ")
    if scheme.lower() != "bearer":
        return None
    return value.strip() or None


@dataclass(frozen=True)
class Verdict:
    """What to do with one request for the map: pass it on (status 0), refuse it, or set the cookie and redirect."""

    status: int = 0
    message: str = ""
    redirect: str | None = None


def _cookie(headers, name: str) -> str | None:
    for raw in headers.get_all("Cookie") if hasattr(headers, "get_all") else [headers.get("Cookie") or ""]:
        jar = SimpleCookie()
        try:
            jar.load(raw)
        except CookieError:
            continue
        if name in jar:
            return jar[name].value
    return None


def page_verdict(gate: Gate, path: str, headers, cookie: str) -> Verdict:
    """The map's rule: Host on the allow-list; a websocket's Origin too; then the token from
    `?token=` (answered with a cookie and a redirect that drops it from the address bar), the
    cookie `cookie`, or `Authorization: Bearer`. 421 / 403 / 401 otherwise, each counted."""
    host = headers.get("Host")
    if not gate.host_ok(host):
        gate.refuse("host", f"map request with Host {host!r}")
        return Verdict(421, f"this map does not answer to Host {host!r}")
    upgrade = (headers.get("Upgrade") or "").lower() == "websocket"
    origin = headers.get("Origin")
    if upgrade and origin is not None and not gate.host_ok(urlsplit(origin).netloc):
        gate.refuse("origin", f"map websocket from Origin {origin!r}")
        return Verdict(403, f"this map does not take websockets from {origin!r}")
    url = urlsplit(path)
    query = parse_qsl(url.query, keep_blank_values=True)
    given = [v for k, v in query if k == "token"]
    if given:
        if not gate.token_ok(given[-1]):
            gate.refuse("bad_token", "map opened with a wrong ?token=")
            return Verdict(403, "that is not this station's token")
        if upgrade:
            return Verdict()
        rest = urlencode([(k, v) for k, v in query if k != "token"])
        return Verdict(redirect=(url.path or "/") + (f"?{rest}" if rest else ""))
    presented = [t for t in (_cookie(headers, cookie), bearer(headers.get("Authorization"))) if t]
    if any(gate.token_ok(t) for t in presented):
        return Verdict()
    if presented:
        gate.refuse("bad_token", "map request with a wrong token")
        return Verdict(403, "that is not this station's token: open the URL with ?token=... the station printed")
    gate.refuse("no_token", "map request without a token")
    return Verdict(401, "this map needs its token: open the URL the station printed, http://HOST:PORT/?token=...")
