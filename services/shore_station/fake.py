"""A stand-in for a vessel's perception output, for tests, benchmarks and demos of the shore link."""

from __future__ import annotations

import math

import numpy as np

from protocol.beacon import Mode
from protocol.messages import GLOBAL_CHANNELS, GLOBAL_SIZE, N_KIN, N_TOKENS, Clock, EntityFrame
from services.policy.onboard import OnboardReporter
from services.shore_station.link import LinkParams
from services.shore_station.station import Station, StationConfig


def entity_frame(usv: int, t: float, x: float, y: float, vx: float = 2.0, vy: float = 0.0, flags: int = 0,
                 energy: float = 3000.0) -> EntityFrame:  # fmt: skip
    """An entity frame whose nav estimate is (x, y) moving at (vx, vy) m/s at sim time `t`; no tokens."""
    nav = np.array([x, y, math.atan2(vy, vx), math.hypot(vx, vy), vx, vy, energy], np.float32)
    return EntityFrame(
        usv=usv, seq=int(t // 2), stamp_s=t, feature_spec="fake", flags=flags, features=np.zeros(4, np.float32),
        kinematics=np.zeros((N_TOKENS, N_KIN), np.float32), mask=np.zeros(N_TOKENS, bool),
        types=np.zeros(N_TOKENS, np.uint8), nav=nav, coverage_crop=np.zeros((16, 16), np.float32),
        stream_stamps_s=np.full(4, t), coverage_global=np.zeros((GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE), np.float32),
    )  # fmt: skip


class FakeWall:
    """A wall clock a test moves by hand."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def fed_station(n_usv: int = 3, t_end: float = 30.0, cuts: dict[int, float] | None = None) -> tuple[Station, FakeWall]:
    """A station that has heard `t_end` s of beacons from every vessel (sim time = wall - 1000).

    `cuts` maps a vessel to the sim time its uplink is cut for good (to make it stale or lost).
    """
    wall = FakeWall()
    st = Station(StationConfig(n_usv=n_usv, link=LinkParams(jitter_s=0.0)))
    for usv, at_s in (cuts or {}).items():
        st.links.link(usv).up.cut(at_s, 1e6)
    reps = [OnboardReporter(i) for i in range(n_usv)]
    for k in range(int(t_end / 2) + 1):
        t = 2.0 * k
        wall.t = 1000.0 + t
        st.on_clock(Clock(step=k, stamp_s=t, episode=0, done=False), wall.t)
        for i, rep in enumerate(reps):
            frame = entity_frame(i, t, 40 + 1.5 * t, 40 + 80 * i + 0.3 * t, vx=1.5, vy=0.3)
            for o in rep.step(frame, mode=Mode.COVERAGE, coverage=0.3, bundle=f"ggt-v{i}"):
                st.on_uplink(i, o.frame, o.stamp_s, wall.t)
        st.tick(wall.t)
        wall.t += 1.0
        st.tick(wall.t)
    wall.t -= 1.0
    return st, wall
