"""Per-stream sync buffers: nearest sample within the window, one-cycle carry-over, flags.

Pure logic. Each stream keeps samples no older than `buffer_periods` decision periods. A
decision at time t takes, per stream, the sample nearest t within ±window; if none, it reuses
the last sample it used for up to `carry_cycles` decisions (STALE flag), else MISSING.
Duplicates (same seq or stamp), late samples (older than a decision already taken) and
samples with non-finite stamps are dropped and counted.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from protocol.keys import SENSOR_STREAMS
from protocol.messages import STREAM_MISSING_FLAG, STREAM_STALE_FLAG
from services.perception.config import SyncConfig


@dataclass
class Selection:
    """What one decision got from each stream."""

    messages: dict[str, Any]
    """stream -> message used (fresh or carried over) or None."""
    fresh: dict[str, bool]
    """stream -> True when the sample is new this decision (not carried over)."""
    flags: int
    stamps_s: tuple[float, float, float, float]
    """Sim time of the nav, camera, sonar, radar sample used (NaN when none)."""


@dataclass
class _Stream:
    samples: list[tuple[float, int, Any]] = field(default_factory=list)  # sorted by stamp
    last_used: Any = None
    last_used_stamp: float = math.nan
    cycles_since_fresh: int = 0


class SyncBuffer:
    """Buffers one vessel's sensor streams and picks the samples for each decision."""

    def __init__(self, cfg: SyncConfig | None = None) -> None:
        self.cfg = cfg or SyncConfig()
        self.streams: dict[str, _Stream] = {s: _Stream() for s in SENSOR_STREAMS}
        self.counts: Counter[str] = Counter()
        """Dropped/odd samples by kind: duplicate, late, out_of_order, bad_stamp, unknown_stream."""
        self.last_decision_s = -math.inf

    @property
    def window_s(self) -> float:
        return self.cfg.window_frac * self.cfg.period_s

    def push(self, stream: str, msg: Any) -> bool:
        """Add one sample; False (and counted) when it is dropped."""
        st = self.streams.get(stream)
        if st is None:
            self.counts["unknown_stream"] += 1
            return False
        stamp = float(getattr(msg, "stamp_s", math.nan))
        seq = int(getattr(msg, "seq", -1))
        if not math.isfinite(stamp):
            self.counts["bad_stamp"] += 1
            return False
        if stamp < self.last_decision_s - self.window_s:
            self.counts["late"] += 1
            return False
        if any(s == seq or t == stamp for t, s, _ in st.samples) or (st.last_used is not None and stamp == st.last_used_stamp):
            self.counts["duplicate"] += 1
            return False
        if st.samples and stamp < st.samples[-1][0]:
            self.counts["out_of_order"] += 1  # kept: inserted at its place
        st.samples.append((stamp, seq, msg))
        st.samples.sort(key=lambda x: x[0])
        return True

    def select(self, t_s: float) -> Selection:
        """The samples for the decision at sim time `t_s` (advances the buffers)."""
        horizon = t_s - self.cfg.buffer_periods * self.cfg.period_s
        messages: dict[str, Any] = {}
        fresh: dict[str, bool] = {}
        stamps: list[float] = []
        flags = 0
        for name, st in self.streams.items():
            st.samples = [x for x in st.samples if x[0] >= horizon]
            best = None
            for i, (stamp, _, _) in enumerate(st.samples):
                d = abs(stamp - t_s)
                if d <= self.window_s and (best is None or d < best[0]):
                    best = (d, i)
            if best is not None:
                stamp, _, msg = st.samples[best[1]]
                # The chosen sample and everything older is consumed: never reused as fresh.
                st.samples = st.samples[best[1] + 1 :]
                st.last_used, st.last_used_stamp, st.cycles_since_fresh = msg, stamp, 0
                messages[name], fresh[name] = msg, True
                stamps.append(stamp)
                continue
            st.cycles_since_fresh += 1
            if st.last_used is not None and st.cycles_since_fresh <= self.cfg.carry_cycles:
                messages[name], fresh[name] = st.last_used, False
                stamps.append(st.last_used_stamp)
                flags |= int(STREAM_STALE_FLAG[name])
            else:
                messages[name], fresh[name] = None, False
                stamps.append(math.nan)
                flags |= int(STREAM_MISSING_FLAG[name])
        self.last_decision_s = max(self.last_decision_s, t_s)
        return Selection(messages=messages, fresh=fresh, flags=flags, stamps_s=tuple(stamps))  # type: ignore[arg-type]
