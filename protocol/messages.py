"""Typed wire messages of the fleet (docs/architecture.md §2). Binary via `protocol.codec`, JSON for MCAP.

Frames: the mission's local ENU frame, metres, x east, y north, headings in radians
counter-clockwise from east (math convention), times in sim seconds. Each message carries a
version through its registration; bumping a layout means bumping that number.
Beacon and status frames have their own bit-packed layouts in `protocol.beacon`.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

import numpy as np

from protocol.codec import Array, message, wire

# ----------------------------------------------------------------------------- constants

N_TOKENS = 16
"""Entity tokens per frame: Self + up to 5 teammates + up to 10 obstacles, padded."""
MAX_TEAMMATES = 5
MAX_OBSTACLES = 10
ENTITY_RANGE_M = 30.0
GLOBAL_SIZE = 24
"""Blocks per side of an entity frame's `coverage_global` (the whole harbour in view from anywhere in it)."""
GLOBAL_CHANNELS = 3
"""Channels of `coverage_global`: believed-uncovered share, in-harbour share, home-region share of each block
(a frame from before the home region has the first two; a bundle reads the channels it was trained on)."""

KINEMATICS_COLUMNS: tuple[str, ...] = ("rel_x", "rel_y", "rel_vx", "rel_vy", "radius", "type", "confidence")
"""Raw per-token kinematics the policy's graph needs: relative to Self, metres and m/s."""
N_KIN = len(KINEMATICS_COLUMNS)

NAV_COLUMNS: tuple[str, ...] = ("x", "y", "heading", "speed", "vx", "vy", "energy")
"""Self nav estimate carried in an entity frame (the vessel's own noisy estimate)."""


class TokenType(IntEnum):
    SELF = 0
    TEAMMATE = 1
    OBSTACLE_SURFACE = 2
    OBSTACLE_SUBMERGED = 3
    PAD = 255


class StreamFlag(IntFlag):
    """Bits of `EntityFrame.flags`: a stream is missing (no sample at all) or stale (carried over)."""

    NAV_MISSING = 1 << 0
    CAMERA_MISSING = 1 << 1
    SONAR_MISSING = 1 << 2
    RADAR_MISSING = 1 << 3
    NAV_STALE = 1 << 4
    CAMERA_STALE = 1 << 5
    SONAR_STALE = 1 << 6
    RADAR_STALE = 1 << 7


STREAM_MISSING_FLAG = {
    "nav": StreamFlag.NAV_MISSING,
    "camera": StreamFlag.CAMERA_MISSING,
    "sonar": StreamFlag.SONAR_MISSING,
    "radar": StreamFlag.RADAR_MISSING,
}
STREAM_STALE_FLAG = {
    "nav": StreamFlag.NAV_STALE,
    "camera": StreamFlag.CAMERA_STALE,
    "sonar": StreamFlag.SONAR_STALE,
    "radar": StreamFlag.RADAR_STALE,
}


class ActionFlag(IntFlag):
    """Bits of `Action.flags`: why the action is what it is."""

    FAILSAFE = 1 << 0  # missing streams / mismatched feature spec / no decision: hold
    SHIELD_VETO = 1 << 1  # the safety shield replaced the greedy action
    HOLD_COMMANDED = 1 << 2  # shore said hold
    RETURNING = 1 << 3  # shore said return-to-start
    SWAPPED = 1 << 4  # first decision after a live bundle swap
    SHIELD_QUAY = 1 << 5  # the greedy action was clear of contacts but ran at a quay
    SHIELD_ESCAPE = 1 << 6  # in contact: leaving along the outward normal
    SHIELD_NO_SAFE = 1 << 7  # no action was safe: the one with most slack (hold when nothing beats it)


class Command(IntEnum):
    HOLD = 1
    RESUME = 2
    RETURN_TO_START = 3


# ----------------------------------------------------------------------------- sensors


@message(type_id=1, version=1, name="nav")
class Nav:
    """Noisy navigation fix of one vessel: GPS position, velocity, heading, remaining energy."""

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    x: float = wire("f32")
    y: float = wire("f32")
    heading: float = wire("f32")
    speed: float = wire("f32")
    vx: float = wire("f32")
    vy: float = wire("f32")
    energy: float = wire("f32")
    gps_valid: bool = wire("bool")


@message(type_id=2, version=1, name="camera")
class Camera:
    """Forward 64×64 RGB frame (uint8, row 0 at the top)."""

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    image: np.ndarray = wire(Array("uint8", (64, 64, 3)))


@message(type_id=3, version=1, name="sonar")
class Sonar:
    """Forward sonar point cloud in the sensor frame (x forward, y left, z up; metres)."""

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    points: np.ndarray = wire(Array("float32", (None, 3)))


@message(type_id=4, version=1, name="radar")
class Radar:
    """360° short-range surface contacts: rows of (range m, bearing rad rel. to heading, size m)."""

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    contacts: np.ndarray = wire(Array("float32", (None, 3)))


@message(type_id=5, version=1, name="truth")
class Truth:
    """Ground truth of the world at one step (sim only; recorder and twin view).

    `usv` rows: x, y, heading, speed, vx, vy, energy_used. `obstacles` rows: x, y, radius,
    vx, vy, submerged. `coverage`: covered cells (row = y index, col = x index).
    """

    step: int = wire("u32")
    stamp_s: float = wire("f64")
    scenario: str = wire("str")
    seed: int = wire("u64")
    usv: np.ndarray = wire(Array("float32", (None, 7)))
    obstacles: np.ndarray = wire(Array("float32", (None, 6)))
    coverage: np.ndarray = wire(Array("uint8", (None, None)))
    collisions: np.ndarray = wire(Array("uint32", (None,)))
    coverage_rate: float = wire("f32")


@message(type_id=6, version=1, name="clock")
class Clock:
    """The sim's tick: decision step index and the sim time it stands for."""

    step: int = wire("u32")
    stamp_s: float = wire("f64")
    episode: int = wire("u32")
    done: bool = wire("bool")


# ----------------------------------------------------------------------------- decisions


@message(type_id=10, version=2, name="action")
class Action:
    """One vessel's decision for step `seq`: a motion primitive and where it came from."""

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    action: int = wire("u8")
    flags: int = wire("u16")
    latency_ms: float = wire("f32")
    bundle: str = wire("str")
    q_values: np.ndarray = wire(Array("float32", (None,)))
    vetoed: int = wire("u16", 0)
    """Bit k set: the safety shield found action k unsafe (v2)."""


@message(type_id=11, version=2, name="entity_frame")
class EntityFrame:
    """Perception's output for one vessel and decision: 16 tokens, features, kinematics, mask.

    `features` (F,) is the Self feature from the frozen encoders, laid out by the feature
    spec as [vision | sonar | state]; teammates and obstacles are described by `kinematics`;
    `kinematics` (16, 7) per `KINEMATICS_COLUMNS`; `mask` True for valid tokens;
    `types` per `TokenType`; `nav` per `NAV_COLUMNS`; `coverage_crop` the egocentric crop of
    the vessel's own coverage belief (1 = believed covered); `coverage_global` (v2) the same
    belief over the whole harbour, coarse and centred on the vessel (`GLOBAL_CHANNELS` ×
    `GLOBAL_SIZE`², `services.perception.entities.global_views`); `stream_stamps_s` the sim time
    of the nav, camera, sonar, radar sample used (NaN when none).
    """

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    feature_spec: str = wire("str")
    flags: int = wire("u16")
    features: np.ndarray = wire(Array("float32", (None,)))
    kinematics: np.ndarray = wire(Array("float32", (N_TOKENS, N_KIN)))
    mask: np.ndarray = wire(Array("bool", (N_TOKENS,)))
    types: np.ndarray = wire(Array("uint8", (N_TOKENS,)))
    nav: np.ndarray = wire(Array("float32", (len(NAV_COLUMNS),)))
    coverage_crop: np.ndarray = wire(Array("float32", (None, None)))
    stream_stamps_s: np.ndarray = wire(Array("float64", (4,)))
    coverage_global: np.ndarray = wire(Array("float32", (None, None, None)))


@message(type_id=12, version=1, name="shore_command")
class ShoreCommand:
    """Supervisory command from the shore station to one vessel (per `Command`)."""

    usv: int = wire("u16")
    seq: int = wire("u32")
    stamp_s: float = wire("f64")
    command: int = wire("u8")


@message(type_id=13, version=3, name="transition")
class TransitionRecord:
    """One multi-agent transition for the centralised trainer (N agents, stacked entity frames).

    `obs_*` and `next_*` stack the agents' entity frames; `state` is the global state for the
    mixer; `reward` is the shared reward of the step.
    """

    episode: int = wire("u64")
    step: int = wire("u32")
    bundle: str = wire("str")
    feature_spec: str = wire("str")
    reward: float = wire("f32")
    done: bool = wire("bool")
    truncated: bool = wire("bool")
    actions: np.ndarray = wire(Array("uint8", (None,)))
    obs_features: np.ndarray = wire(Array("float32", (None, None)))
    obs_kinematics: np.ndarray = wire(Array("float32", (None, N_TOKENS, N_KIN)))
    obs_mask: np.ndarray = wire(Array("bool", (None, N_TOKENS)))
    obs_flags: np.ndarray = wire(Array("uint16", (None,)))
    obs_crop: np.ndarray = wire(Array("float32", (None, None, None)))
    state: np.ndarray = wire(Array("float32", (None,)))
    next_features: np.ndarray = wire(Array("float32", (None, None)))
    next_kinematics: np.ndarray = wire(Array("float32", (None, N_TOKENS, N_KIN)))
    next_mask: np.ndarray = wire(Array("bool", (None, N_TOKENS)))
    next_flags: np.ndarray = wire(Array("uint16", (None,)))
    next_crop: np.ndarray = wire(Array("float32", (None, None, None)))
    next_state: np.ndarray = wire(Array("float32", (None,)))
    obs_global: np.ndarray = wire(Array("float32", (None, None, None, None)))
    next_global: np.ndarray = wire(Array("float32", (None, None, None, None)))
    obs_last: np.ndarray = wire(Array("uint8", (None,)))
    next_last: np.ndarray = wire(Array("uint8", (None,)))
    obs_advice: np.ndarray = wire(Array("uint8", (None,)))
    next_advice: np.ndarray = wire(Array("uint8", (None,)))


ALL_MESSAGES: tuple[type, ...] = (Nav, Camera, Sonar, Radar, Truth, Clock, Action, EntityFrame, ShoreCommand, TransitionRecord)
