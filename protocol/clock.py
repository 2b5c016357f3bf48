"""Which sim clock ticks (and truth snapshots) a consumer may believe: one rule for every consumer.

The sim's `Clock` moves one step per tick; a new episode restarts at step 0 with the next
episode number, right after a tick with `done` set. A consumer can miss ticks (a loaded
machine, a transport cut, a restart that joins mid-episode), but a legitimate clock never runs
backwards within an episode, never leaps far ahead, and its stamp is always `step·dt`. A tick
that breaks this is refused, so one forged `Clock(step=10**9)` cannot move a consumer's "last
decided step" past every real step of the episode. A big jump, an unannounced episode change or
a step back is taken only when the next tick continues from it: a consumer back from a cut
resynchronises one tick later, and one that was made to believe forged ticks comes back to the
real clock two ticks later. Pure: no I/O, no wall clock. Used by perception and the shore station.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum


class Tick(StrEnum):
    """What a consumer should do with one clock tick."""

    FIRST = "first"
    """Accepted: the first tick this consumer has seen (it may join mid-episode)."""
    NEXT = "next"
    """Accepted: the episode goes on at a later step."""
    NEW_EPISODE = "new_episode"
    """Accepted: a new episode began; forget the old one's state."""
    RESYNC = "resync"
    """Accepted: the clock goes on below the step believed so far (two ticks in a row say so): what was
    believed came from forged ticks; forget the state built on them."""
    REPEAT = "repeat"
    """The current step again: nothing to do."""
    BACKWARDS = "backwards"
    """Refused: an earlier step of the current episode, or an episode left behind."""
    JUMP = "jump"
    """Refused for now: too far ahead, or an unannounced episode; taken if the next tick continues it."""
    ABSURD = "absurd"
    """Refused: beyond any episode's length, a stamp that is not step·dt, or not a number."""

    @property
    def accepted(self) -> bool:
        return self in (Tick.FIRST, Tick.NEXT, Tick.NEW_EPISODE, Tick.RESYNC)


@dataclass(frozen=True)
class ClockRules:
    """Bounds of a legitimate clock."""

    dt_s: float | None = 2.0
    """Sim seconds per step (`ScenarioConfig.dt`): a tick's stamp must be step·dt. None = not checked."""
    max_step_jump: int = 3
    """Steps a tick may advance at once: one per tick, plus ticks a loaded consumer may miss."""
    max_episode_steps: int = 100_000
    """Longer than any episode (`ScenarioConfig.episode_steps`, 400 in complex); give the real one when known."""
    stamp_tol_s: float = 1e-3
    """The sim sends stamp = step·dt exactly (f64); this only absorbs float rounding."""


class ClockGuard:
    """Follows one consumer's view of the sim clock and judges each tick (`check`) and truth snapshot (`truth_ok`).

    `episode` / `step`: the last accepted tick (None before the first).
    """

    def __init__(self, rules: ClockRules | None = None) -> None:
        self.rules = rules or ClockRules()
        self.episode: int | None = None
        self.step: int | None = None
        self.done = False
        self._candidate: tuple[int, int] | None = None  # (episode, step) of a refused jump, taken if the next tick continues it

    def check(self, episode: int, step: int, stamp_s: float, done: bool = False) -> Tick:
        """Judge one tick and, if it is accepted, make it the current one."""
        r = self.rules
        episode, step = int(episode), int(step)
        if not self._plausible(step, stamp_s) or episode < 0:
            return Tick.ABSURD
        if self.episode is None:
            return self._take(Tick.FIRST, episode, step, done)
        if episode == self.episode:
            if step == self.step:
                self.done = self.done or bool(done)
                return Tick.REPEAT
            if step < self.step:
                if self._continues(episode, step):
                    return self._take(Tick.RESYNC, episode, step, done)
                self._candidate = (episode, step)
                return Tick.BACKWARDS
            if step - self.step <= r.max_step_jump or self._continues(episode, step):
                return self._take(Tick.NEXT, episode, step, done)
            self._candidate = (episode, step)
            return Tick.JUMP
        announced = self.done and episode == self.episode + 1 and step <= r.max_step_jump
        if announced or self._continues(episode, step):
            return self._take(Tick.NEW_EPISODE if episode > self.episode else Tick.RESYNC, episode, step, done)
        self._candidate = (episode, step)
        return Tick.BACKWARDS if episode < self.episode else Tick.JUMP

    def truth_ok(self, step: int, stamp_s: float) -> bool:
        """A truth snapshot (which carries no episode) fits the current tick: the same step give or take one
        (truth and clock travel on different keys), or the first steps of the episode a `done` tick announced."""
        step = int(step)
        if self.step is None or not self._plausible(step, stamp_s):
            return False
        return abs(step - self.step) <= 1 or (self.done and step <= self.rules.max_step_jump)

    def _plausible(self, step: int, stamp_s: float) -> bool:
        r = self.rules
        if not (0 <= step <= r.max_episode_steps) or not math.isfinite(float(stamp_s)):
            return False
        return r.dt_s is None or abs(float(stamp_s) - step * r.dt_s) <= r.stamp_tol_s

    def _continues(self, episode: int, step: int) -> bool:
        c = self._candidate
        return c is not None and c[0] == episode and 0 < step - c[1] <= self.rules.max_step_jump

    def _take(self, verdict: Tick, episode: int, step: int, done: bool) -> Tick:
        self.episode, self.step, self.done, self._candidate = episode, step, bool(done), None
        return verdict
