"""Transition shards: MCAP files of `protocol.messages.TransitionRecord`, and a reader that survives damage.

Layout of a shard (see docs/training.md, "Shards"):
- one channel, topic `/transitions`, schema `usv_fleet.transition` whose data is the JSON
  Schema of the record (`protocol.codec.json_schema`, encoding `jsonschema`);
- message encoding `usv-fleet-frame`: each message is one `protocol.codec` binary frame
  (12-byte header with type id, version and CRC-32, then raw little-endian arrays). The JSON
  form of the same record (`protocol.codec.to_json`, base64 arrays) is 1.35× larger (41 kB vs 55.7 kB for a complex record) and
  costs a JSON parse per record, so we keep the binary frame; channels with message encoding
  `json` (e.g. written by other tools) are read too;
- unchunked, uncompressed (no zstd/lz4 in the venv): every record is on disk as soon as it
  is written, so a killed writer loses at most the record it was writing.

The reader streams records with mcap's non-seeking `StreamReader` (no index or summary
needed). Damage is skipped with a count and one warning per kind: a truncated tail, an
unknown schema/frame version, a corrupt record (frame CRC, MCAP framing — the reader then
re-synchronises on the next intact message record), a foreign channel.
"""

from __future__ import annotations

import json
import mmap
import struct
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from protocol.codec import HEADER, MAGIC, decode, encode, from_json, json_schema, peek
from protocol.errors import ProtocolError
from protocol.messages import TransitionRecord
from services.mixer_trainer.live import is_live_recording, transitions_from_recording
from services.mixer_trainer.transitions import ShardReport

TOPIC = "/transitions"
SCHEMA_NAME = "usv_fleet.transition"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "usv-fleet-frame"
"""Message encoding of our channel: one `protocol.codec` binary frame per MCAP message."""
JSON_ENCODING = "json"
PROFILE = "usv_fleet"
MAX_RECORD_BYTES = 64 * 1024 * 1024
"""An MCAP record longer than this is a corrupt length field, not a transition."""

_MESSAGE_OPCODE = 0x05
_MSG_PREFIX = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time


class ShardWriter:
    """Write transition records into one MCAP shard; use as a context manager or call `close()`."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, compression=CompressionType.NONE, use_chunking=False)
        self._writer.start(profile=PROFILE, library="usv_fleet.mixer_trainer")
        schema_id = self._writer.register_schema(
            name=SCHEMA_NAME, encoding=SCHEMA_ENCODING, data=json.dumps(json_schema(TransitionRecord)).encode()
        )
        self._channel = self._writer.register_channel(
            topic=TOPIC,
            message_encoding=MESSAGE_ENCODING,
            schema_id=schema_id,
            metadata={"type_id": str(TransitionRecord.TYPE_ID), "version": str(TransitionRecord.VERSION)},
        )
        if metadata:
            self._writer.add_metadata("shard", {k: str(v) for k, v in metadata.items()})
        self.count = 0
        self._closed = False

    def write(self, record: TransitionRecord, log_time_ns: int | None = None) -> None:
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._writer.add_message(self._channel, log_time=now, data=encode(record), publish_time=now, sequence=self.count)
        self.count += 1

    def flush(self) -> None:
        """Push buffered records to the OS, so a reader (or a crash) sees them."""
        self._file.flush()

    def close(self) -> None:
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass
class _ChannelInfo:
    encoding: str
    readable: bool
    why: str


def _schema_version(schema: Schema) -> int | None:
    try:
        return int(json.loads(schema.data)["properties"]["_version"]["const"])
    except (ValueError, KeyError, TypeError):
        return None


def read_shard(path: str | Path, report: ShardReport | None = None) -> Iterator[TransitionRecord]:
    """Yield the good transition records of one shard in file order, skipping (and counting) the bad."""
    report = ShardReport() if report is None else report
    path = Path(path)
    report.files += 1
    size = path.stat().st_size
    schemas: dict[int, Schema] = {}
    channels: dict[int, _ChannelInfo] = {}
    with open(path, "rb") as f:
        offset, skip_magic = 0, False
        while offset is not None:
            f.seek(offset)
            reader = StreamReader(f, skip_magic=skip_magic, record_size_limit=MAX_RECORD_BYTES)
            resync_from: int | None = None
            try:
                for rec in reader.records:
                    start, offset = offset, f.tell()
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = _describe_channel(rec, schemas.get(rec.schema_id))
                    elif isinstance(rec, Message):
                        out = _decode_message(rec, channels, report, at_eof=offset >= size, path=path)
                        if out is _CORRUPT:
                            resync_from = start + 1  # the framing may be off too: find the next intact record
                            break
                        if out is not None:
                            report.records += 1
                            yield out
                    elif isinstance(rec, Footer):
                        break
            except (McapError, struct.error, UnicodeDecodeError, ValueError, KeyError) as exc:
                if f.tell() >= size:
                    report.truncated_files += 1
                    report.warn("truncated", f"shard {path} ends mid-record without its summary (killed writer?); kept the records before the cut")
                    break
                report.corrupt += 1
                report.warn("framing", f"shard {path}: damaged MCAP record at byte {offset} ({type(exc).__name__}: {exc}); re-synchronising")
                resync_from = offset + 1
            if resync_from is None:
                break
            offset, skip_magic = _next_message_record(path, resync_from, channels), True


_CORRUPT = object()


def _describe_channel(ch: Channel, schema: Schema | None) -> _ChannelInfo:
    if ch.message_encoding not in (MESSAGE_ENCODING, JSON_ENCODING):
        return _ChannelInfo(ch.message_encoding, False, f"message encoding {ch.message_encoding!r}")
    if schema is None or schema.name != SCHEMA_NAME:
        return _ChannelInfo(ch.message_encoding, False, f"schema {schema.name if schema else None!r} on topic {ch.topic!r}")
    version = _schema_version(schema)
    if version != TransitionRecord.VERSION:
        return _ChannelInfo(ch.message_encoding, False, f"schema version {version}")
    return _ChannelInfo(ch.message_encoding, True, "")


def _decode_message(
    msg: Message, channels: dict[int, _ChannelInfo], report: ShardReport, at_eof: bool, path: Path
):
    """The record, None (skipped and counted, or a cut tail), or `_CORRUPT`."""
    info = channels.get(msg.channel_id)
    if info is None or not info.readable:
        why = "no channel record" if info is None else info.why
        if info is not None and "version" in info.why:
            report.unknown_version += 1
            report.warn("version", f"shard {path}: skipping records with {why}; this build reads transition v{TransitionRecord.VERSION}")
        else:
            report.foreign += 1
            report.warn("foreign", f"shard {path}: skipping messages of channel {msg.channel_id} ({why})")
        return None
    try:
        if info.encoding == JSON_ENCODING:
            return from_json(TransitionRecord, json.loads(msg.data))
        type_id, version = peek(msg.data)
        if type_id == TransitionRecord.TYPE_ID and version != TransitionRecord.VERSION:
            report.unknown_version += 1
            report.warn("version", f"shard {path}: transition frame v{version}, this build reads v{TransitionRecord.VERSION}")
            return None
        return decode(msg.data, TransitionRecord)
    except (ProtocolError, ValueError) as exc:
        if at_eof:
            return None  # a record cut short by a killed writer; the end-of-file handler counts the file
        report.corrupt += 1
        report.warn("corrupt", f"shard {path}: skipping corrupt record ({exc})")
        return _CORRUPT


def _next_message_record(path: Path, start: int, channels: dict[int, _ChannelInfo]) -> int | None:
    """Byte offset of the next intact-looking message record at or after `start`, or None."""
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        pos = start + _MSG_PREFIX.size
        while True:
            pos = buf.find(MAGIC, pos)
            if pos < 0:
                return None
            rec = pos - _MSG_PREFIX.size
            if rec >= start and pos + HEADER.size <= len(buf):
                opcode, length, channel, _, _, _ = _MSG_PREFIX.unpack_from(buf, rec)
                body_len = HEADER.unpack_from(buf, pos)[3]
                if opcode == _MESSAGE_OPCODE and channel in channels and length == 22 + HEADER.size + body_len:
                    return rec
            pos += 1


def read_shards(paths: Iterable[str | Path], report: ShardReport | None = None, advisor=None) -> Iterator[TransitionRecord]:
    """Yield the good records of several shards (files, or folders searched for `*.mcap`) in order. `advisor`: the
    planner whose advice a live recording's records get (`live.transitions_from_recording`); a shard carries its own."""
    report = ShardReport() if report is None else report
    for p in shard_paths(paths):
        # A live `fleet up --record` recording is a valid training input too.
        yield from (transitions_from_recording(p, report, advisor=advisor) if is_live_recording(p) else read_shard(p, report))


def shard_paths(paths: Iterable[str | Path]) -> list[Path]:
    """Expand folders into their `*.mcap` files (sorted); keep files as given."""
    out: list[Path] = []
    for p in map(Path, paths):
        out.extend(sorted(p.rglob("*.mcap")) if p.is_dir() else [p])
    return out
