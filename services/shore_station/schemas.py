"""Pydantic schemas of the shore API: what `GET /fleet` and friends return and accept."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from services.shore_station.picture import CoverageView, VesselView


def _integral(v: object) -> object:
    """JSON has one number type: 2035.0 is the integer 2035 (JSON Schema agrees), 2035.5 is not."""
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


WholeNumber = Annotated[int, BeforeValidator(_integral)]
Prob = Field(default=None, ge=0.0, le=1.0, allow_inf_nan=False)
Seconds = Field(default=None, ge=0.0, le=3600.0, allow_inf_nan=False)


class StatusOut(BaseModel):
    """The last status frame heard from a vessel."""

    seq: int
    time_s: int
    mode: str
    energy_frac: float | None
    coverage: float | None
    vetoes_recent: int
    vetoes_total: int
    alarms: list[str]
    bundle: str
    age_s: float | None = Field(description="sim seconds since it was received")


class LinkCountersOut(BaseModel):
    """Counted by the shore from what arrived (lost = sequence gaps)."""

    received: int
    lost: int
    duplicates: int
    reordered: int
    corrupt: int
    status_received: int
    rx_bps: float = Field(description="bits/s received over the last window, incl. per-frame overhead")
    cap_bps: float


class ProcessOut(BaseModel):
    """A fleet process of this vessel, from its Zenoh liveliness token (twin infrastructure, not radio)."""

    up: bool
    since_s: float
    restarts: int
    downs: int


class VesselOut(BaseModel):
    """The shore's view of one vessel: last fix, dead-reckoned estimate, state, link, status."""

    usv: int
    state: Literal["unknown", "live", "stale", "lost"]
    t_s: float
    fix_s: float | None
    age_s: float | None
    missed: int
    x: float | None = Field(description="dead-reckoned east position, m")
    y: float | None = Field(description="dead-reckoned north position, m")
    fix_x: float | None
    fix_y: float | None
    heading: float | None
    sog: float | None
    cog: float | None
    radius_m: float | None = Field(description="uncertainty circle around (x, y)")
    flags: list[str]
    link: LinkCountersOut
    status: StatusOut | None
    truth_error_m: float | None = None
    truth_inside: bool | None = None
    processes: dict[str, ProcessOut] = Field(default_factory=dict, description="perception / policy liveliness and restarts")

    @classmethod
    def of(cls, v: VesselView) -> VesselOut:
        c = v.counters
        s = v.status
        status = None
        if s is not None:
            status = StatusOut(
                seq=s.seq, time_s=s.time_s, mode=s.mode.name, energy_frac=s.energy_frac, coverage=s.coverage,
                vetoes_recent=s.vetoes_recent, vetoes_total=s.vetoes_total,
                alarms=[a.name for a in type(s.alarms) if a in s.alarms and a.name], bundle=s.bundle, age_s=v.status_age_s,
            )  # fmt: skip
        return cls(
            usv=v.usv, state=v.state, t_s=v.t_s, fix_s=v.fix_s, age_s=v.age_s, missed=v.missed, x=v.x, y=v.y,
            fix_x=v.fix_x, fix_y=v.fix_y, heading=v.heading, sog=v.sog, cog=v.cog, radius_m=v.radius_m, flags=v.flags,
            link=LinkCountersOut(
                received=c.received, lost=c.lost, duplicates=c.duplicates, reordered=c.reordered, corrupt=c.corrupt,
                status_received=c.status_received, rx_bps=v.rx_bps, cap_bps=v.cap_bps,
            ),
            status=status, truth_error_m=v.truth_error_m, truth_inside=v.truth_inside,
        )  # fmt: skip


class CoverageOut(BaseModel):
    """Shore-side coverage from beacon trails; the truth fields are null without the truth channel."""

    rate: float
    cells_covered: int
    cells: int
    truth_rate: float | None = None
    truth_rate_reported: float | None = None
    rate_error: float | None = None
    iou: float | None = None
    false_covered: int | None = None
    missed: int | None = None

    @classmethod
    def of(cls, c: CoverageView) -> CoverageOut:
        return cls(**c.__dict__)


class FleetOut(BaseModel):
    t_s: float
    n_usv: int
    counts: dict[str, int] = Field(description="vessels per state")
    coverage: CoverageOut
    vessels: list[VesselOut]
    fault_events: list[dict] = Field(default_factory=list, description="faults the injector fired or cleared, newest last")
    outages: list[dict] = Field(
        default_factory=list,
        description="silences that made a vessel stale, each once its next beacon ended it (usv, from_s, to_s, worst, missed), newest last",
    )


class LinkParamsOut(BaseModel):
    bandwidth_bps: float
    overhead_bytes: int
    queue_bytes: int
    latency_s: float
    jitter_s: float
    loss: float
    ge_p_good_bad: float
    ge_p_bad_good: float
    ge_loss_bad: float
    corrupt: float
    duplicate: float
    reorder: float
    reorder_delay_s: float
    up: bool


class LinkDirectionOut(BaseModel):
    params: LinkParamsOut
    in_outage: bool
    stats: dict[str, int] = Field(description="emulator counters: offered, on_air, delivered, dropped_queue, lost_*, ...")


class VesselLinkOut(BaseModel):
    usv: int
    up: LinkDirectionOut
    down: LinkDirectionOut


class LinkOut(BaseModel):
    t_s: float
    links: list[VesselLinkOut]


class LinkParamsIn(BaseModel):
    """Link parameters to change; omitted ones keep their value (null is not a value: omit the field)."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"minProperties": 1})

    bandwidth_bps: float = Field(default=None, gt=0.0, le=1e9, allow_inf_nan=False)
    overhead_bytes: WholeNumber = Field(default=None, ge=0, le=65535)
    queue_bytes: WholeNumber = Field(default=None, ge=0, le=10_000_000)
    latency_s: float = Seconds
    jitter_s: float = Seconds
    loss: float = Prob
    ge_p_good_bad: float = Prob
    ge_p_bad_good: float = Prob
    ge_loss_bad: float = Prob
    corrupt: float = Prob
    duplicate: float = Prob
    reorder: float = Prob
    reorder_delay_s: float = Seconds
    up: bool = Field(default=None)

    @model_validator(mode="after")
    def _changes_something(self) -> LinkParamsIn:
        if not self.model_dump(exclude_none=True):
            raise ValueError("'set' changes nothing: give at least one link parameter")
        return self


DOES_SOMETHING = {
    "anyOf": [
        {"required": ["set"]},
        {"required": ["cut_s"]},
        {"required": ["restore"], "properties": {"restore": {"const": True}}},
    ]
}
"""A fault must change parameters, cut or restore: in the schema, so a schema-valid body is never refused."""


class FaultIn(BaseModel):
    """A fault to inject now (or at `at_s` if later): change parameters, cut for a while, or restore."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=DOES_SOMETHING)

    direction: Literal["up", "down", "both"] = "both"
    set: LinkParamsIn = Field(default=None)
    cut_s: float = Field(default=None, gt=0.0, le=86400.0, allow_inf_nan=False, description="outage length, s")
    restore: bool = False
    at_s: float = Field(default=None, ge=0.0, le=1e7, allow_inf_nan=False, description="sim time; default now")

    @model_validator(mode="after")
    def _does_something(self) -> FaultIn:
        if not (self.set or self.cut_s or self.restore):
            raise ValueError("this fault does nothing: give 'set' with at least one parameter, 'cut_s' or 'restore': true")
        return self


class FaultOut(BaseModel):
    usv: int
    at_s: float
    direction: str
    set: dict[str, float | int | bool]
    cut_s: float | None
    restore: bool


class CommandIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    command: Literal["hold", "resume", "return"]


class CommandOut(BaseModel):
    usv: int
    seq: int
    command: str
    sent_s: float = Field(description="sim time it went on the downlink (it may still be lost there)")


class HealthOut(BaseModel):
    ok: bool
    t_s: float
    n_usv: int
    frames_in: int
    zenoh: bool
    map_url: str | None = Field(description="the map's address, without its token")
    episode: int
    refused: dict[str, int] = Field(default_factory=dict, description="requests refused since start, by reason: "
                                    "host, no_token, bad_token, origin, bad_body (API and map together); clock_* and truth: sim ticks and truth snapshots that were not the sim's clock")
    errors: dict[str, int] = Field(default_factory=dict, description="unexpected errors since start, by exception type")


class ErrorOut(BaseModel):
    detail: str


class CoverageStepOut(BaseModel):
    """The shore's coverage estimate at one sim step: cells swept by the beacons that had arrived by then."""

    episode: int = Field(description="the sim's episode number")
    step: int
    t_s: float = Field(description="the step's sim time")
    cells_covered: int
    cells: int
    rate: float


class CoverageStepsOut(BaseModel):
    steps: list[CoverageStepOut] = Field(description="oldest first: the finished episodes kept, then the current one "
                                         "(its latest step may still grow as that step's beacons arrive)")


class ReplayOut(BaseModel):
    """Where a replay is (`./fleet replay`)."""

    recording: str
    t_s: float = Field(description="replay time: the recording's sim time with its episodes laid end to end")
    end_s: float
    episode: int | None = Field(description="sim episode of the last tick played")
    step: int | None = Field(description="sim step of the last tick played")
    speed: float | Literal["max"] = Field(description="sim seconds per wall second")
    paused: bool
    finished: bool
    events_fed: int
    events: int
    seeks: int


SEEK_ONE_WAY = {
    "anyOf": [
        {"required": ["t_s"], "not": {"anyOf": [{"required": ["step"]}, {"required": ["episode"]}]}},
        {"required": ["step"], "not": {"required": ["t_s"]}},
    ]
}
"""A seek names a replay time or a step (of an episode), never both: in the schema, as `DOES_SOMETHING` does for faults."""


class ReplaySeekIn(BaseModel):
    """Where to go: replay time `t_s`, or the tick of `step` in `episode` (default the recording's first)."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=SEEK_ONE_WAY)

    t_s: float = Field(default=None, ge=0.0, le=1e9, allow_inf_nan=False)
    episode: WholeNumber = Field(default=None, ge=0, le=2**31)
    step: WholeNumber = Field(default=None, ge=0, le=2**31)

    @model_validator(mode="after")
    def _somewhere(self) -> ReplaySeekIn:
        if self.t_s is None and self.step is None:
            raise ValueError("seek needs 't_s' (replay seconds) or 'step' (and 'episode')")
        if self.t_s is not None and (self.step is not None or self.episode is not None):
            raise ValueError("seek to 't_s' or to 'episode'/'step', not both")
        return self


class ReplaySpeedIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    speed: Literal["1", "10", "max"] | Annotated[float, Field(gt=0.0, le=1e6, allow_inf_nan=False)] = Field(
        description="1, 10 or max (as fast as possible), or sim seconds per wall second"
    )
