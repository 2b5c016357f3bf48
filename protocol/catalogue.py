"""The key catalogue: every key, who publishes it, who subscribes, its rate, message and size.

`python -m protocol.catalogue` prints the Markdown table that `docs/protocol.md` embeds
(a test keeps the two identical). Sizes are measured by encoding a typical message.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.codec import encode
from protocol.messages import (
    GLOBAL_CHANNELS,
    GLOBAL_SIZE,
    N_KIN,
    N_TOKENS,
    NAV_COLUMNS,
    Action,
    Camera,
    Clock,
    EntityFrame,
    Nav,
    Radar,
    ShoreCommand,
    Sonar,
    TransitionRecord,
    Truth,
)

TYPICAL_SONAR_POINTS = 600
"""Points in a typical complex-scenario sonar sweep (obstacle returns, clutter, ghosts)."""
TYPICAL_RADAR_CONTACTS = 8
TYPICAL_FEATURE_DIM = 288
"""Self feature [vision 128 | sonar 128 | state 32]; the feature spec gives the real split."""
TYPICAL_CROP = 16
COMPLEX = {"n_usv": 8, "obstacles": 50, "grid": 60}


def _z(*shape, dtype=np.float32):
    return np.zeros(shape, dtype)


def typical_messages() -> dict[str, object]:
    n, f = COMPLEX["n_usv"], TYPICAL_FEATURE_DIM
    ef = dict(
        features=_z(f), kinematics=_z(N_TOKENS, N_KIN), mask=_z(N_TOKENS, dtype=bool),
        types=_z(N_TOKENS, dtype=np.uint8), nav=_z(len(NAV_COLUMNS)), coverage_crop=_z(TYPICAL_CROP, TYPICAL_CROP),
        stream_stamps_s=_z(4, dtype=np.float64), coverage_global=_z(GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE),
    )
    return {
        "nav": Nav(usv=0, seq=0, stamp_s=0.0, x=0, y=0, heading=0, speed=0, vx=0, vy=0, energy=0, gps_valid=True),
        "camera": Camera(usv=0, seq=0, stamp_s=0.0, image=_z(64, 64, 3, dtype=np.uint8)),
        "sonar": Sonar(usv=0, seq=0, stamp_s=0.0, points=_z(TYPICAL_SONAR_POINTS, 3)),
        "radar": Radar(usv=0, seq=0, stamp_s=0.0, contacts=_z(TYPICAL_RADAR_CONTACTS, 3)),
        "truth": Truth(
            step=0, stamp_s=0.0, scenario="complex", seed=0, usv=_z(n, 7), obstacles=_z(COMPLEX["obstacles"], 6),
            coverage=_z(COMPLEX["grid"], COMPLEX["grid"], dtype=np.uint8), collisions=_z(n, dtype=np.uint32), coverage_rate=0.0,
        ),
        "clock": Clock(step=0, stamp_s=0.0, episode=0, done=False),
        "entity_frame": EntityFrame(usv=0, seq=0, stamp_s=0.0, feature_spec="fs-0123456789ab", flags=0, **ef),
        "action": Action(usv=0, seq=0, stamp_s=0.0, action=0, flags=0, latency_ms=0.0, bundle="ggt-qmix-complex@1", q_values=_z(9)),
        "shore_command": ShoreCommand(usv=0, seq=0, stamp_s=0.0, command=1),
        "transition": TransitionRecord(
            episode=0, step=0, bundle="ggt-qmix-complex@1", feature_spec="fs-0123456789ab", reward=0.0, done=False, truncated=False,
            actions=_z(n, dtype=np.uint8), obs_features=_z(n, f), obs_kinematics=_z(n, N_TOKENS, N_KIN),
            obs_mask=_z(n, N_TOKENS, dtype=bool), obs_flags=_z(n, dtype=np.uint16), obs_crop=_z(n, TYPICAL_CROP, TYPICAL_CROP),
            state=_z(200), next_features=_z(n, f), next_kinematics=_z(n, N_TOKENS, N_KIN), next_mask=_z(n, N_TOKENS, dtype=bool),
            next_flags=_z(n, dtype=np.uint16), next_crop=_z(n, TYPICAL_CROP, TYPICAL_CROP), next_state=_z(200),
            obs_global=_z(n, GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE), next_global=_z(n, GLOBAL_CHANNELS, GLOBAL_SIZE, GLOBAL_SIZE),
            obs_last=_z(n, dtype=np.uint8), next_last=_z(n, dtype=np.uint8),
            obs_advice=_z(n, dtype=np.uint8), next_advice=_z(n, dtype=np.uint8),
        ),
    }


@dataclass(frozen=True)
class KeyEntry:
    key: str
    publisher: str
    subscribers: str
    rate: str
    message: str


CATALOGUE: tuple[KeyEntry, ...] = (
    KeyEntry("fleet/<run>/sim/usv/<i>/nav", "sim", "perception-i, recorder", "every decision step (2 s sim)", "nav"),
    KeyEntry("fleet/<run>/sim/usv/<i>/camera", "sim", "perception-i, recorder", "every decision step", "camera"),
    KeyEntry("fleet/<run>/sim/usv/<i>/sonar", "sim", "perception-i, recorder", "every second decision step", "sonar"),
    KeyEntry("fleet/<run>/sim/usv/<i>/radar", "sim", "perception-i, recorder", "every decision step", "radar"),
    KeyEntry("fleet/<run>/sim/truth", "sim", "recorder, shore (overlay only)", "every decision step", "truth"),
    KeyEntry("fleet/<run>/sim/clock", "sim", "perception-i, shore, recorder", "every decision step", "clock"),
    KeyEntry("fleet/<run>/sim/control", "fault injector (`fleet up --faults`)", "sim", "on demand", "JSON sensor fault"),
    KeyEntry("fleet/<run>/faults", "fault injector", "recorder, shore", "on demand", "JSON fault event"),
    KeyEntry("fleet/<run>/usv/<i>/entities", "perception-i", "policy-i, recorder", "every decision step", "entity_frame"),
    KeyEntry("fleet/<run>/usv/<i>/action", "policy-i", "sim, recorder", "every decision step", "action"),
    KeyEntry("fleet/<run>/usv/<i>/beacon", "policy-i", "shore (through the uplink emulator)", "1 Hz sim time", "beacon"),
    KeyEntry("fleet/<run>/usv/<i>/status", "policy-i", "shore (through the uplink emulator)", "0.1 Hz sim time", "status"),
    KeyEntry("fleet/<run>/usv/<i>/policy/control", "operator (`fleet policy`)", "policy-i (queryable)", "on demand", "JSON swap/rollback request"),
    KeyEntry("fleet/<run>/shore/cmd/<i>", "shore (after the downlink emulator)", "policy-i", "on demand", "shore_command"),
    KeyEntry("fleet/<run>/alive/<service>/<i>", "every process (liveliness token)", "sim, shore, health checks", "while alive", "liveliness"),
)

_FIXED_SIZES = {"beacon": "10 B (bit layout, see below)", "status": "<= 100 B (bit layout, see below)", "liveliness": "token, no payload"}


def size_of(message: str) -> str:
    if message in _FIXED_SIZES:
        return _FIXED_SIZES[message]
    msgs = typical_messages()
    if message not in msgs:
        return "small JSON"
    return f"{len(encode(msgs[message])):,} B"


def markdown_table() -> str:
    rows = ["| key | publisher | subscribers | rate | message | typical size |", "|---|---|---|---|---|---|"]
    for e in CATALOGUE:
        rows.append(f"| `{e.key}` | {e.publisher} | {e.subscribers} | {e.rate} | {e.message} | {size_of(e.message)} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())
