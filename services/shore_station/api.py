"""FastAPI of the shore station: one router per resource, pydantic schemas, shared state by dependency.

`create_app(station)` builds the app; `service.py` serves it with uvicorn. Bad input is a
4xx whose `detail` says what was wrong; the OpenAPI document is at `/openapi.json`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Request

from services.shore_station.link import FaultEvent
from services.shore_station.schemas import (
    CommandIn,
    CommandOut,
    CoverageOut,
    ErrorOut,
    FaultIn,
    FaultOut,
    FleetOut,
    HealthOut,
    LinkDirectionOut,
    LinkOut,
    LinkParamsOut,
    ProcessOut,
    VesselLinkOut,
    VesselOut,
)
from services.shore_station.station import Station

UsvPath = Annotated[int, Path(ge=0, lt=1024, description="vessel index")]
NOT_FOUND = {404: {"model": ErrorOut, "description": "no such vessel in this fleet"}}
BAD_BODY = {400: {"model": ErrorOut, "description": "the body is not JSON"}}


def get_station(request: Request) -> Station:
    return request.app.state.station


def get_wall(request: Request) -> float:
    return request.app.state.wall()


StationDep = Annotated[Station, Depends(get_station)]
WallDep = Annotated[float, Depends(get_wall)]


def _require(station: Station, usv: int) -> None:
    if not station.known(usv):
        raise HTTPException(404, f"usv {usv} is not in this fleet (0..{station.n_usv - 1})")


def _unprocessable(reason: str) -> HTTPException:
    """A 422 in FastAPI's own validation-error shape, so every 422 reads the same."""
    return HTTPException(422, [{"loc": ["body"], "msg": reason, "type": "value_error"}])


# ----------------------------------------------------------------------------- routers

fleet = APIRouter(prefix="/fleet", tags=["fleet"])


@fleet.get("", response_model=FleetOut, summary="The whole fleet picture")
def get_fleet(station: StationDep, wall: WallDep) -> FleetOut:
    with station.lock:
        t = station.clock.now(wall)
        views = [_with_processes(VesselOut.of(v), station) for v in station.picture.vessels(t)]
        cov = CoverageOut.of(station.picture.coverage())
        events = list(station.fault_events)
    counts = {s: sum(v.state == s for v in views) for s in ("unknown", "live", "stale", "lost")}
    return FleetOut(t_s=t, n_usv=station.n_usv, counts=counts, coverage=cov, vessels=views, fault_events=events)


def _with_processes(out: VesselOut, station) -> VesselOut:
    out.processes = {name: ProcessOut(**rec) for name, rec in station.processes_of(out.usv).items()}
    return out


vessels = APIRouter(prefix="/vessels", tags=["vessels"])


@vessels.get("/{usv}", response_model=VesselOut, responses=NOT_FOUND, summary="One vessel as the shore sees it")
def get_vessel(usv: UsvPath, station: StationDep, wall: WallDep) -> VesselOut:
    _require(station, usv)
    with station.lock:
        return _with_processes(VesselOut.of(station.picture.vessel(usv, station.clock.now(wall))), station)


@vessels.post(
    "/{usv}/command",
    response_model=CommandOut,
    status_code=202,
    responses={**NOT_FOUND, **BAD_BODY},
    summary="Send hold / resume / return over the vessel's downlink",
)
def post_command(usv: UsvPath, body: CommandIn, station: StationDep, wall: WallDep) -> CommandOut:
    _require(station, usv)
    return CommandOut(**station.command(usv, body.command, wall))


link = APIRouter(prefix="/link", tags=["link"])


def _direction_out(lk) -> LinkDirectionOut:
    return LinkDirectionOut(
        params=LinkParamsOut(**dataclasses.asdict(lk.params)), in_outage=lk.in_outage(lk.now_s), stats=lk.stats.as_dict()
    )


@link.get("", response_model=LinkOut, summary="Every vessel's emulated link: parameters and counters")
def get_link(station: StationDep, wall: WallDep) -> LinkOut:
    with station.lock:
        t = station.clock.now(wall)
        out = [
            VesselLinkOut(usv=u, up=_direction_out(vl.up), down=_direction_out(vl.down))
            for u, vl in sorted(station.links.links.items())
        ]
    return LinkOut(t_s=t, links=out)


@link.post(
    "/{usv}/faults",
    response_model=FaultOut,
    responses={**NOT_FOUND, **BAD_BODY},
    summary="Inject a fault on one vessel's link (set parameters, cut for a while, restore)",
)
def post_fault(usv: UsvPath, body: FaultIn, station: StationDep, wall: WallDep) -> FaultOut:
    _require(station, usv)
    changes = body.set.model_dump(exclude_none=True) if body.set else {}
    if not (changes or body.cut_s or body.restore):
        raise _unprocessable("this fault does nothing: give 'set' with at least one parameter, 'cut_s' or 'restore'")
    ev = FaultEvent(at_s=body.at_s or 0.0, usv=usv, direction=body.direction, set=changes, cut_s=body.cut_s, restore=body.restore)
    try:
        ev = station.fault(ev, wall)
    except ValueError as exc:
        raise _unprocessable(str(exc)) from exc
    return FaultOut(usv=usv, at_s=ev.at_s, direction=ev.direction, set=ev.set, cut_s=ev.cut_s, restore=ev.restore)


health = APIRouter(prefix="/health", tags=["health"])


@health.get("", response_model=HealthOut, summary="Is the station up, and what has it heard")
def get_health(station: StationDep, wall: WallDep, request: Request) -> HealthOut:
    state = request.app.state
    return HealthOut(
        ok=True,
        t_s=station.now(wall),
        n_usv=station.n_usv,
        frames_in=station.frames_in,
        zenoh=bool(state.zenoh_ok()),
        map_url=state.map_url,
        episode=station.episode,
    )


def create_app(
    station: Station,
    wall: Callable[[], float] = time.monotonic,
    zenoh_ok: Callable[[], bool] = lambda: False,
    map_url: str | None = None,
) -> FastAPI:
    """The shore API over `station`; `wall` is the clock the station's sim clock is driven by."""
    app = FastAPI(
        title="USV fleet shore station",
        version="1",
        description="The fleet as the shore sees it over the emulated beacon link, plus fault injection and commands.",
    )
    app.state.station = station
    app.state.wall = wall
    app.state.zenoh_ok = zenoh_ok
    app.state.map_url = map_url
    for router in (fleet, vessels, link, health):
        app.include_router(router)
    return app
