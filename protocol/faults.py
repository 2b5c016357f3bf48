"""The fault-scenario file format, defined once: a YAML list of faults at given sim times.

The fleet's fault player (`services.fleet.fault_player`) fires every kind; the shore station's
link emulator reads the same files for its link faults (`services.shore_station.link.link_events`).
It sits in `protocol/` because fault events also travel on the wire (`Keys.fault_events`, as JSON).

```yaml
faults:
  - {at_s: 60,  kind: link_cut,    usv: 2, duration_s: 30}      # shore radio link down
  - {at_s: 80,  kind: link_degrade, usv: 1, duration_s: 60, loss: 0.3, bandwidth_bps: 1200}  # LINK_PARAMS
  - {at_s: 90,  kind: kill,        process: policy-3}           # supervisor restarts it
  - {at_s: 100, kind: sensor_drop, usv: 4, stream: sonar, duration_s: 40}
  - {at_s: 110, kind: sensor_delay, usv: 4, stream: camera, delay_s: 1.5, duration_s: 40}
  - {at_s: 120, kind: vessel_cut,  usv: 1, duration_s: 30}      # Zenoh transport sim <-> vessel 1
  - {at_s: 150, kind: restart,     process: shore}
```
Times are sim seconds since the run began (a decision step is 2 s; episodes are laid end to
end, so a scenario longer than an episode carries on into the next). Parsing is pure and strict: an unknown kind,
a missing field or a bad value is a `FaultFileError` naming the entry and the field.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from protocol.keys import SENSOR_STREAMS

KINDS: dict[str, tuple[str, ...]] = {
    # kind -> required fields besides at_s
    "link_cut": ("usv", "duration_s"),
    "link_degrade": ("usv", "duration_s"),
    "kill": ("process",),
    "restart": ("process",),
    "sensor_drop": ("usv", "stream", "duration_s"),
    "sensor_delay": ("usv", "stream", "delay_s", "duration_s"),
    "vessel_cut": ("usv", "duration_s"),
}
LINK_PARAMS = (
    "bandwidth_bps", "latency_s", "jitter_s", "loss", "ge_p_good_bad", "ge_p_bad_good", "ge_loss_bad",
    "corrupt", "duplicate", "reorder", "reorder_delay_s",
)
"""Link-degrade parameters of the shore station's link emulator (`LinkParamsIn` of its API)."""


class FaultFileError(ValueError):
    """A fault scenario file that cannot be played; the message names the entry and field."""


@dataclass(frozen=True)
class Fault:
    at_s: float
    kind: str
    usv: int | None = None
    process: str | None = None
    stream: str | None = None
    duration_s: float | None = None
    delay_s: float | None = None
    link: dict[str, float] = field(default_factory=dict)

    @property
    def end_s(self) -> float | None:
        return None if self.duration_s is None else self.at_s + self.duration_s

    def describe(self) -> str:
        who = self.process if self.process else f"usv {self.usv}" + (f" {self.stream}" if self.stream else "")
        span = f" for {self.duration_s:g} s" if self.duration_s else ""
        return f"{self.kind} {who}{span} at t={self.at_s:g} s"

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v not in (None, {})}


def parse_faults(data: Any, n_usv: int | None = None, source: str = "fault file") -> list[Fault]:
    if not isinstance(data, dict) or not isinstance(data.get("faults"), list):
        raise FaultFileError(f"{source}: expected a mapping with a 'faults' list")
    out: list[Fault] = []
    for idx, entry in enumerate(data["faults"]):
        where = f"{source}: fault #{idx}"
        if not isinstance(entry, dict):
            raise FaultFileError(f"{where} is not a mapping")
        kind = entry.get("kind")
        if kind not in KINDS:
            raise FaultFileError(f"{where}: unknown kind {kind!r}; expected one of {sorted(KINDS)}")
        missing = [f for f in ("at_s", *KINDS[kind]) if f not in entry]
        if missing:
            raise FaultFileError(f"{where} ({kind}) lacks {', '.join(missing)}")
        known = {"at_s", "kind", "usv", "process", "stream", "duration_s", "delay_s", *LINK_PARAMS}
        extra = sorted(set(entry) - known)
        if extra:
            raise FaultFileError(f"{where} ({kind}): unknown field(s) {', '.join(extra)}")
        try:
            fault = Fault(
                at_s=_num(entry["at_s"], "at_s", where),
                kind=kind,
                usv=_usv(entry.get("usv"), n_usv, where),
                process=_process(entry.get("process"), where),
                stream=_stream(entry.get("stream"), where),
                duration_s=_num(entry["duration_s"], "duration_s", where, positive=True) if "duration_s" in entry else None,
                delay_s=_num(entry["delay_s"], "delay_s", where, positive=True) if "delay_s" in entry else None,
                link={p: _num(entry[p], p, where) for p in LINK_PARAMS if p in entry},
            )
        except FaultFileError:
            raise
        if kind == "link_degrade" and not fault.link:
            raise FaultFileError(f"{where} (link_degrade) sets none of {', '.join(LINK_PARAMS)}")
        out.append(fault)
    return sorted(out, key=lambda f: f.at_s)


def load_faults(path: str | Path, n_usv: int | None = None) -> list[Fault]:
    p = Path(path)
    if not p.is_file():
        raise FaultFileError(f"fault file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise FaultFileError(f"fault file {p} is not valid YAML: {exc}") from exc
    return parse_faults(data, n_usv, source=str(p))


def _num(v: Any, name: str, where: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise FaultFileError(f"{where}: {name} must be a number, got {v!r}")
    if v < 0 or (positive and v == 0):
        raise FaultFileError(f"{where}: {name} must be {'> 0' if positive else '>= 0'}, got {v}")
    return float(v)


def _usv(v: Any, n_usv: int | None, where: str) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < 0 or (n_usv is not None and v >= n_usv):
        raise FaultFileError(f"{where}: usv must be an index in [0, {n_usv if n_usv is not None else 'n_usv'}), got {v!r}")
    return v


def _process(v: Any, where: str) -> str | None:
    if v is None:
        return None
    kind, _, usv = str(v).partition("-")
    if kind not in ("sim", "perception", "policy", "shore", "router") or (kind in ("perception", "policy", "router") and not usv.isdigit()):
        raise FaultFileError(f"{where}: process must be perception-<i>, policy-<i>, router-<i>, shore or sim, got {v!r}")
    return str(v)


def _stream(v: Any, where: str) -> str | None:
    if v is None:
        return None
    if v not in SENSOR_STREAMS:
        raise FaultFileError(f"{where}: stream must be one of {SENSOR_STREAMS}, got {v!r}")
    return str(v)
