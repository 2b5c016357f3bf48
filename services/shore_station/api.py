"""FastAPI of the shore station: one router per resource, pydantic schemas, shared state by dependency.

`create_app(station, gate=...)` builds the app; `service.py` serves it with uvicorn. Bad input
is a 4xx whose `detail` says what was wrong; the OpenAPI document is at `/openapi.json`.
Access (docs/architecture.md §7): every POST needs `Authorization: Bearer <token>` (401
without one, 403 with a wrong one); GETs are open while the API binds loopback only and need
the token otherwise; a Host header off the allow-list is a 421 (DNS rebinding). Refusals and
unexpected errors are counted in `GET /health` and logged at the 1st, 10th, 100th ...
"""

from __future__ import annotations

import dataclasses
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi_offline import FastAPIOffline

from services.shore_station.access import DecadeLog, Gate
from services.shore_station.link import FaultEvent
from services.shore_station.schemas import (
    CommandIn,
    CommandOut,
    CoverageOut,
    CoverageStepsOut,
    ErrorOut,
    FaultIn,
    FaultOut,
    FleetOut,
    HealthOut,
    LinkDirectionOut,
    LinkOut,
    LinkParamsOut,
    ProcessOut,
    ReplayOut,
    ReplaySeekIn,
    ReplaySpeedIn,
    VesselLinkOut,
    VesselOut,
)
from services.shore_station.station import Station

UsvPath = Annotated[int, Path(ge=0, lt=1024, description="vessel index")]
NOT_FOUND = {404: {"model": ErrorOut, "description": "no such vessel in this fleet"}}
BAD_BODY = {400: {"model": ErrorOut, "description": "the body is not JSON"}}
NEEDS_TOKEN = {
    401: {"model": ErrorOut, "description": "no `Authorization: Bearer <token>` header"},
    403: {"model": ErrorOut, "description": "the token is not this station's"},
}
BEARER = HTTPBearer(auto_error=False, description="the station's token: FLEET_API_TOKEN, or the one it printed at start")
log = logging.getLogger("shore.api")


def get_station(request: Request) -> Station:
    return request.app.state.station


def get_wall(request: Request) -> float:
    return request.app.state.wall()


StationDep = Annotated[Station, Depends(get_station)]
WallDep = Annotated[float, Depends(get_wall)]


def require_token(request: Request, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]) -> None:
    """401 without a bearer token, 403 with a wrong one; both counted."""
    gate: Gate = request.app.state.gate
    what = f"{request.method} {request.url.path}"
    if cred is None:
        gate.refuse("no_token", f"{what} without a token")
        raise HTTPException(401, f"{what} needs the header 'Authorization: Bearer <token>' (the token "
                                 "./fleet up wrote to the run folder, or the one the station printed)",
                            headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
    if not gate.token_ok(cred.credentials):
        gate.refuse("bad_token", f"{what} with a wrong token")
        raise HTTPException(403, f"{what}: that is not this station's token")


WriteAccess = [Depends(require_token)]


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
        outages = list(station.picture.outages)
    counts = {s: sum(v.state == s for v in views) for s in ("unknown", "live", "stale", "lost")}
    return FleetOut(t_s=t, n_usv=station.n_usv, counts=counts, coverage=cov, vessels=views, fault_events=events, outages=outages)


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
    responses={**NOT_FOUND, **BAD_BODY, **NEEDS_TOKEN},
    dependencies=WriteAccess,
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
    responses={**NOT_FOUND, **BAD_BODY, **NEEDS_TOKEN},
    dependencies=WriteAccess,
    summary="Inject a fault on one vessel's link (set parameters, cut for a while, restore)",
)
def post_fault(usv: UsvPath, body: FaultIn, station: StationDep, wall: WallDep) -> FaultOut:
    _require(station, usv)
    changes = body.set.model_dump(exclude_none=True) if body.set else {}
    ev = FaultEvent(at_s=body.at_s or 0.0, usv=usv, direction=body.direction, set=changes, cut_s=body.cut_s, restore=body.restore)
    try:
        ev = station.fault(ev, wall)
    except ValueError as exc:
        raise _unprocessable(str(exc)) from exc
    return FaultOut(usv=usv, at_s=ev.at_s, direction=ev.direction, set=ev.set, cut_s=ev.cut_s, restore=ev.restore)


coverage = APIRouter(prefix="/coverage", tags=["coverage"])


@coverage.get("/steps", response_model=CoverageStepsOut, summary="The shore's coverage estimate at every sim step heard")
def get_coverage_steps(station: StationDep, episode: int | None = None) -> CoverageStepsOut:
    rows = station.coverage_steps()
    return CoverageStepsOut(steps=[r for r in rows if episode is None or r["episode"] == episode])


replay_routes = APIRouter(prefix="/replay", tags=["replay"])
"""Only in `./fleet replay`: the player (`services.shore_station.replay.ReplayPlayer`) is `app.state.replay`."""


def get_replay(request: Request):
    return request.app.state.replay


ReplayDep = Annotated[Any, Depends(get_replay)]
BAD_SEEK = {422: {"description": "outside the recording, or not a valid seek"}}


@replay_routes.get("", response_model=ReplayOut, summary="Where the replay is")
def get_replay_state(player: ReplayDep) -> ReplayOut:
    return ReplayOut(**player.state())


@replay_routes.post("/pause", response_model=ReplayOut, responses=NEEDS_TOKEN, dependencies=WriteAccess, summary="Pause the replay")
def post_pause(player: ReplayDep) -> ReplayOut:
    return ReplayOut(**player.pause())


@replay_routes.post("/resume", response_model=ReplayOut, responses=NEEDS_TOKEN, dependencies=WriteAccess, summary="Resume the replay")
def post_resume(player: ReplayDep) -> ReplayOut:
    return ReplayOut(**player.resume())


@replay_routes.post("/seek", response_model=ReplayOut, responses={**NEEDS_TOKEN, **BAD_BODY, **BAD_SEEK}, dependencies=WriteAccess,
             summary="Jump to a replay time or to an episode's step (the picture is rebuilt from the recording)")  # fmt: skip
def post_seek(body: ReplaySeekIn, player: ReplayDep) -> ReplayOut:
    try:
        return ReplayOut(**player.seek(t_s=body.t_s, episode=body.episode, step=body.step))
    except ValueError as exc:
        raise _unprocessable(str(exc)) from exc


@replay_routes.post("/speed", response_model=ReplayOut, responses={**NEEDS_TOKEN, **BAD_BODY}, dependencies=WriteAccess,
             summary="Play at 1x, 10x or as fast as possible (max)")  # fmt: skip
def post_speed(body: ReplaySpeedIn, player: ReplayDep) -> ReplayOut:
    try:
        return ReplayOut(**player.set_speed(body.speed))
    except ValueError as exc:
        raise _unprocessable(str(exc)) from exc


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
        refused={**state.gate.refused, **station.refused},
        errors=dict(state.errors.counts),
    )


def _finite(x: Any) -> Any:
    """`x` with every non-finite float replaced by its name, so a 422 that quotes it is valid JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def create_app(
    station: Station,
    *,
    gate: Gate,
    wall: Callable[[], float] = time.monotonic,
    zenoh_ok: Callable[[], bool] = lambda: False,
    map_url: str | None = None,
    replay: Any = None,
) -> FastAPI:
    """The shore API over `station`, guarded by `gate`; `wall` is the clock the station's sim clock is driven by.

    `replay`: the player of `./fleet replay`, which adds the `/replay` routes."""
    # FastAPIOffline serves the Swagger/ReDoc assets from the package: /docs works with no internet.
    app = FastAPIOffline(
        title="USV fleet shore station",
        version="1",
        description="The fleet as the shore sees it over the emulated beacon link, plus fault injection and commands. "
        "POSTs need `Authorization: Bearer <token>`; see docs/architecture.md §7.",
    )
    app.state.station = station
    app.state.gate = gate
    app.state.errors = DecadeLog(log)
    app.state.wall = wall
    app.state.zenoh_ok = zenoh_ok
    app.state.map_url = map_url
    # Reads are open while the API binds loopback only, and need the token elsewhere; the OpenAPI
    # document says which.
    reads = [] if gate.open_reads else WriteAccess
    app.include_router(fleet, dependencies=reads)
    app.include_router(vessels, dependencies=reads)
    app.include_router(link, dependencies=reads)
    app.include_router(coverage, dependencies=reads)
    app.include_router(health, dependencies=reads)
    if replay is not None:
        app.state.replay = replay
        app.include_router(replay_routes, dependencies=reads)

    @app.middleware("http")
    async def check_host(request: Request, call_next):
        host = request.headers.get("host")
        if not gate.host_ok(host):
            gate.refuse("host", f"Host header {host!r} is not one this station answers to")
            return JSONResponse({"detail": f"this station does not answer to Host {host!r}"}, status_code=421)
        return await call_next(request)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        gate.refuse("bad_body", f"{request.method} {request.url.path}: {len(exc.errors())} validation error(s)")
        errors = [{k: v for k, v in e.items() if k != "ctx"} for e in exc.errors()]
        return JSONResponse({"detail": jsonable_encoder(_finite(errors))}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        app.state.errors(type(exc).__name__, f"{request.method} {request.url.path} failed: {type(exc).__name__}: {exc}",
                         level=logging.ERROR)  # fmt: skip
        return JSONResponse({"detail": f"internal error ({type(exc).__name__}); counted in GET /health"}, status_code=500)

    return _Contained(app)


def serve_in_thread(app: Any, host: str, port: int) -> tuple[Any, threading.Thread, str]:
    """Serve `app` with uvicorn on (host, port) from a daemon thread: (server, thread, URL); OSError if the port is taken.

    Set `server.should_exit = True` and join the thread to stop it."""
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    bound, bound_port = sock.getsockname()[:2]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.01)
    return server, thread, f"http://{bound}:{bound_port}"


class _Contained:
    """The app, minus the traceback Starlette re-raises after its 500 (already counted and logged once per decade)."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app
        self.state = app.state

    def __getattr__(self, name: str) -> Any:
        return getattr(self.app, name)

    async def __call__(self, scope, receive, send) -> None:
        started = False

        async def tracking_send(message) -> None:
            nonlocal started
            started |= message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception:
            if scope["type"] == "http" and not started:
                await JSONResponse({"detail": "internal error"}, status_code=500)(scope, receive, send)
