"""A live fleet recording (`./fleet up --record run.mcap`) as training input.

The sim's recording holds, per step, every vessel's entity frame (`fleet/<run>/usv/<i>/entities`),
the commands the vessels actually got with the step's shared reward (`sim/applied`), and the
mixer's global state (`sim/state`). Those are exactly a transition's parts, so the trainer
reads a recording like a shard: `transitions_from_recording` builds the `TransitionRecord`s.
A step where some vessel has no entity frame (a blind vessel, a dead perception process) is
skipped and counted as incomplete; a killed recorder's file is read up to the cut.

Only what the right service published is training input: the recorder names every channel's
publisher (`services.sim.recording.SOURCE_KEY`), and an entity frame on vessel i's key counts
only from `perception-i`, an action only from `policy-i`, `sim/state` and `sim/applied` only
from `sim`. Anything else (forged, or from a process that is not the fleet's) is refused and
counted in `ShardReport.foreign_source`. A recording made before the recorder named publishers
is refused the same way unless the caller passes `allow_unattributed=True` (only for a
recording you trust: nothing in it says who sent what).
"""

from __future__ import annotations

import json
import logging
import re
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from protocol import ProtocolError, from_json
from protocol.messages import EntityFrame, TransitionRecord
from services.mixer_trainer.transitions import ShardReport, record_from_frames
from services.sim.recording import SIM_SOURCE, SOURCE_KEY

log = logging.getLogger("trainer")
APPLIED_TOPIC = "sim/applied"
STATE_TOPIC = "sim/state"
_ENTITIES = re.compile(r"^fleet/[^/]+/usv/(\d+)/entities$")
_ACTION = re.compile(r"^fleet/[^/]+/usv/(\d+)/action$")


def is_live_recording(path: str | Path) -> bool:
    """True for an MCAP file with the sim's `sim/applied` channel (a fleet recording, not a shard)."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None:
                return any(c.topic == APPLIED_TOPIC for c in summary.channels.values())
    except (McapError, OSError, ValueError, EOFError):
        pass
    return _scan_topics(path)


def _scan_topics(path: str | Path) -> bool:
    from mcap.records import Channel
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel) and rec.topic == APPLIED_TOPIC:
                    return True
    except (McapError, OSError, ValueError, EOFError):
        pass
    return False


def expected_source(topic: str) -> str | None:
    """The service whose messages on `topic` are training input (`perception-3` for usv 3's entities), None = unused."""
    if topic in (STATE_TOPIC, APPLIED_TOPIC):
        return SIM_SOURCE
    if (m := _ENTITIES.match(topic)) is not None:
        return f"perception-{int(m.group(1))}"
    if (m := _ACTION.match(topic)) is not None:
        return f"policy-{int(m.group(1))}"
    return None


def _messages(path: Path, report: ShardReport, allow_unattributed: bool = False) -> Iterator[tuple[str, dict]]:
    """(topic, JSON message) of the channels a transition is built from, from the publisher that owns each."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or ch.message_encoding != "json" or not _trusted(ch, path, report, allow_unattributed):
                        continue
                    try:
                        yield ch.topic, json.loads(rec.data)
                    except ValueError:
                        report.corrupt += 1
        except (McapError, EOFError, ValueError) as exc:
            report.truncated_files += 1
            log.warning("live recording %s ends early (%s); keeping what came before", path, exc)


def _trusted(ch, path: Path, report: ShardReport, allow_unattributed: bool) -> bool:
    """Whether a message of channel `ch` may be used (refusals of used topics are counted)."""
    want = expected_source(ch.topic)
    if want is None:
        return True  # not training input: nothing to check
    got = (ch.metadata or {}).get(SOURCE_KEY)
    if got == want:
        return True
    if got is None:
        if allow_unattributed:
            return True
        report.foreign_source += 1
        report.warn(
            "unattributed",
            f"live recording {path} does not say who published {ch.topic} (recorded before the recorder named publishers); "
            "refused: re-record it, or read it with allow_unattributed=True if you trust every process that was on the bus",
        )
        return False
    report.foreign_source += 1
    report.warn("forged", f"live recording {path}: {ch.topic} published by {got!r} (zid {(ch.metadata or {}).get('zid')}), not {want!r}; refused")
    return False


def transitions_from_recording(
    path: str | Path, report: ShardReport | None = None, allow_unattributed: bool = False, advisor=None
) -> Iterator[TransitionRecord]:
    """Yield one `TransitionRecord` per complete step of a live recording, in order.

    `allow_unattributed`: also use channels recorded without their publisher's name (old recordings).
    `advisor`: the planner of an agent that reads one's advice (`AgentConfig.advice`; `baselines.make_advisor`). The
    recording does not carry the advice, so it is computed again here as the vessels' policy processes did: the planner
    reads every step's frames in order and starts afresh with each episode (a step where some vessel's frame is missing
    is not fed to it). None: the advice columns read `NO_ACTION`.
    """
    report = ShardReport() if report is None else report
    path = Path(path)
    report.files += 1
    frames: dict[tuple[int, int], dict[int, EntityFrame]] = defaultdict(dict)
    states: dict[tuple[int, int], np.ndarray] = {}
    applied: dict[tuple[int, int], dict] = {}
    bundles: dict[tuple[int, int], str] = {}
    episode = 0
    for topic, msg in _messages(path, report, allow_unattributed):
        if topic == STATE_TOPIC:
            episode = int(msg["episode"])
            states[(episode, int(msg["step"]))] = np.asarray(msg["state"], np.float32)
        elif topic == APPLIED_TOPIC:
            applied[(int(msg["episode"]), int(msg["step"]))] = msg
        elif (m := _ENTITIES.match(topic)) is not None:
            try:
                ef = from_json(EntityFrame, msg)
            except ProtocolError:
                report.corrupt += 1
                continue
            frames[(episode, int(ef.seq))][int(m.group(1))] = ef
        elif _ACTION.match(topic) is not None and "bundle" in msg:
            bundles.setdefault((episode, int(msg["seq"])), str(msg["bundle"]))
    advice = _advice(frames, advisor) if advisor is not None else {}
    incomplete = 0
    for (ep, step), app in sorted(applied.items()):
        n = len(app["actions"])
        now, nxt = frames.get((ep, step), {}), frames.get((ep, step + 1), {})
        terminal = bool(app["done"] or app["truncated"])
        if len(nxt) < n and terminal:
            nxt = now  # the last step's bootstrap is masked by done / taken from the same frames
        state, next_state = states.get((ep, step)), states.get((ep, step + 1), states.get((ep, step)))
        if len(now) < n or len(nxt) < n or state is None or next_state is None:
            incomplete += 1
            continue
        before = applied.get((ep, step - 1))  # what the vessels applied on the step before (none: the episode's first)
        yield record_from_frames(
            [now[i] for i in range(n)], [nxt[i] for i in range(n)], state, next_state,
            np.asarray(app["actions"], np.int64), float(app["reward"]), bool(app["done"]), bool(app["truncated"]),
            episode=ep, step=step, bundle=bundles.get((ep, step), "live"),
            last_N=None if before is None or len(before["actions"]) != n else np.asarray(before["actions"], np.int64),
            advice_N=advice.get((ep, step)), next_advice_N=advice.get((ep, step + 1), advice.get((ep, step))),
        )
        report.records += 1
    if incomplete:
        report.incomplete += incomplete
        log.warning("live recording %s: %d step(s) lacked a vessel's entity frame or the state; skipped", path, incomplete)


def _advice(frames: dict[tuple[int, int], dict[int, EntityFrame]], advisor) -> dict[tuple[int, int], np.ndarray]:
    """(episode, step) -> (N,) the advisor's actions on that step's frames, fed in order, reset at every episode."""
    out: dict[tuple[int, int], np.ndarray] = {}
    episode = None
    for (ep, step), by_usv in sorted(frames.items()):
        if ep != episode:
            advisor.reset()
            episode = ep
        usvs = sorted(by_usv)
        if usvs != list(range(len(usvs))) or len(usvs) != advisor.cfg.n_usv:
            continue  # a vessel's frame is missing: the planner does not see this step
        out[(ep, step)] = np.asarray(advisor.decide([by_usv[i] for i in usvs]), np.int64)
    return out
