"""Every Zenoh key expression of the fleet, built in one place (docs/architecture.md §2).

No service spells a key by hand: it asks `Keys(run)` for it, so renaming a key is one edit
and a test can list every key a process may touch.
"""

from __future__ import annotations

from dataclasses import dataclass

SENSOR_STREAMS: tuple[str, ...] = ("nav", "camera", "sonar", "radar")
SERVICES: tuple[str, ...] = ("sim", "perception", "policy", "shore", "planner", "trainer", "recorder")


@dataclass(frozen=True)
class Keys:
    """Key expressions under `fleet/<run>/`."""

    run: str = "default"

    def __post_init__(self) -> None:
        if not self.run or any(c in self.run for c in "/*$?#"):
            raise ValueError(f"run name {self.run!r} must be non-empty and free of / * $ ? #")

    @property
    def root(self) -> str:
        return f"fleet/{self.run}"

    # --- simulator -> one vessel -------------------------------------------------
    def sensor(self, usv: int, stream: str) -> str:
        """`fleet/<run>/sim/usv/<i>/<stream>` for stream in nav, camera, sonar, radar."""
        if stream not in SENSOR_STREAMS:
            raise ValueError(f"unknown sensor stream {stream!r}; expected one of {SENSOR_STREAMS}")
        return f"{self.root}/sim/usv/{_usv(usv)}/{stream}"

    def sensors_of(self, usv: int) -> str:
        """Wildcard over one vessel's sensor streams (that vessel's perception subscribes here)."""
        return f"{self.root}/sim/usv/{_usv(usv)}/*"

    def truth(self) -> str:
        """Ground truth: the recorder and the twin view only, never a vessel process."""
        return f"{self.root}/sim/truth"

    def sim_clock(self) -> str:
        """Tick announcements of the sim (step index and sim time)."""
        return f"{self.root}/sim/clock"

    def sim_control(self) -> str:
        """Fault injector -> sim: JSON sensor-stream faults (drop / delay one vessel's stream)."""
        return f"{self.root}/sim/control"

    def fault_events(self) -> str:
        """Every fault the injector fires or clears, as JSON (recorded; shown on the map)."""
        return f"{self.root}/faults"

    # --- per-vessel processes ----------------------------------------------------
    def entities(self, usv: int) -> str:
        return f"{self.root}/usv/{_usv(usv)}/entities"

    def action(self, usv: int) -> str:
        return f"{self.root}/usv/{_usv(usv)}/action"

    def all_actions(self) -> str:
        """The sim subscribes to every vessel's action; it is not a vessel process."""
        return f"{self.root}/usv/*/action"

    def beacon(self, usv: int) -> str:
        return f"{self.root}/usv/{_usv(usv)}/beacon"

    def status(self, usv: int) -> str:
        return f"{self.root}/usv/{_usv(usv)}/status"

    def all_beacons(self) -> str:
        return f"{self.root}/usv/*/beacon"

    def all_status(self) -> str:
        return f"{self.root}/usv/*/status"

    def policy_control(self, usv: int) -> str:
        """Operator -> policy-i: swap / rollback requests (queryable)."""
        return f"{self.root}/usv/{_usv(usv)}/policy/control"

    def usv_prefix(self, usv: int) -> str:
        """Everything a vessel's own processes may touch lives under this prefix."""
        return f"{self.root}/usv/{_usv(usv)}"

    # --- shore -------------------------------------------------------------------
    def shore_command(self, usv: int) -> str:
        """Supervisory command, after the downlink emulator, to policy-i."""
        return f"{self.root}/shore/cmd/{_usv(usv)}"

    # --- liveliness --------------------------------------------------------------
    def alive(self, service: str, usv: int | None = None) -> str:
        """Liveliness token `fleet/<run>/alive/<service>/<i>` (`.../<service>/0` for singletons)."""
        if service not in SERVICES:
            raise ValueError(f"unknown service {service!r}; expected one of {SERVICES}")
        return f"{self.root}/alive/{service}/{0 if usv is None else _usv(usv)}"

    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def own_keys(self, usv: int) -> tuple[str, ...]:
        """Every key a vessel's own processes may subscribe to (used by isolation tests)."""
        return (
            self.sensors_of(usv),
            *(self.sensor(usv, s) for s in SENSOR_STREAMS),
            self.entities(usv),
            self.shore_command(usv),
            self.policy_control(usv),
        )


def _usv(usv: int) -> int:
    if not isinstance(usv, int) or isinstance(usv, bool) or not 0 <= usv < 1024:
        raise ValueError(f"usv index {usv!r} must be an int in [0, 1024)")
    return usv


def parse_usv(key: str) -> int:
    """The vessel index in a key like `fleet/run/usv/3/action` or `.../sim/usv/3/nav`."""
    parts = str(key).split("/")
    for i, part in enumerate(parts[:-1]):
        if part in ("usv", "cmd") and parts[i + 1].isdigit():
            return int(parts[i + 1])
    raise ValueError(f"key {key!r} names no vessel")
