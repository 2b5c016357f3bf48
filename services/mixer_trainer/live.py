"""A live fleet recording (`./fleet up --record run.mcap`) as training input.

The sim's recording holds, per step, every vessel's entity frame (`fleet/<run>/usv/<i>/entities`),
the commands the vessels actually got with the step's shared reward (`sim/applied`), and the
mixer's global state (`sim/state`). Those are exactly a transition's parts, so the trainer
reads a recording like a shard: `transitions_from_recording` builds the `TransitionRecord`s.
A step where some vessel has no entity frame (a blind vessel, a dead perception process) is
skipped and counted as incomplete; a killed recorder's file is read up to the cut.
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


def _messages(path: Path, report: ShardReport) -> Iterator[tuple[str, dict]]:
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
                    if ch is None or ch.message_encoding != "json":
                        continue
                    try:
                        yield ch.topic, json.loads(rec.data)
                    except ValueError:
                        report.corrupt += 1
        except (McapError, EOFError, ValueError) as exc:
            report.truncated_files += 1
            log.warning("live recording %s ends early (%s); keeping what came before", path, exc)


def transitions_from_recording(path: str | Path, report: ShardReport | None = None) -> Iterator[TransitionRecord]:
    """Yield one `TransitionRecord` per complete step of a live recording, in order."""
    report = ShardReport() if report is None else report
    path = Path(path)
    report.files += 1
    frames: dict[tuple[int, int], dict[int, EntityFrame]] = defaultdict(dict)
    states: dict[tuple[int, int], np.ndarray] = {}
    applied: dict[tuple[int, int], dict] = {}
    bundles: dict[tuple[int, int], str] = {}
    episode = 0
    for topic, msg in _messages(path, report):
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
        yield record_from_frames(
            [now[i] for i in range(n)], [nxt[i] for i in range(n)], state, next_state,
            np.asarray(app["actions"], np.int64), float(app["reward"]), bool(app["done"]), bool(app["truncated"]),
            episode=ep, step=step, bundle=bundles.get((ep, step), "live"),
        )
        report.records += 1
    if incomplete:
        report.incomplete += incomplete
        log.warning("live recording %s: %d step(s) lacked a vessel's entity frame or the state; skipped", path, incomplete)
