"""Admission: an input's key, payload and place in its stream checked before it changes a belief.

An input is counted (``samples``), its key parsed to a subject name (``{prefix}/{subject}/{kind}``,
memoised per key), its payload decoded (``protocol.messages``); a hand sample's position is mapped
to the workspace (``protocol.calibration``: frames, confidence). Whatever fails is refused with its
reason (``daemon.reporting``) and goes no further.

Ordering of one subject's stream (PROTOCOL.md section 7, :class:`StreamOrder`):

- sample times (the sender's clock) must increase per subject and modality: a sample not after
  the previous one is dropped (``out-of-order``) -- unless it is earlier by more than
  ``clock_jump_s``, or later by more than ``clock_jump_s``: the sender's clock jumped, so the
  subject's track and belief restart from that sample (``clock-jump``, the sample is kept);
- a sequence number above the previous one plus one counts the missing numbers as ``gaps``; a
  sequence number that goes back while the time goes forward is a sender restart (no gap); a late
  sample whose number was counted missing is not a loss (it is out-of-order instead).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from intentd.daemon.reporting import ErrorReporter
from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.protocol.calibration import AffineMap, FrameError, hand_point

__all__ = ["Admission", "MAX_KNOWN_KEYS", "ModalityClock", "StreamOrder", "OK", "Restart"]

MAX_KNOWN_KEYS = 4096  # memoised key -> subject entries per input kind


class Admission:
    """The checks every input passes, for one prefix, calibration and confidence threshold."""

    def __init__(self, prefix: str, reporter: ErrorReporter, calibration: AffineMap | None, min_confidence: float):
        self.prefix = prefix
        self.reporter = reporter
        self.calibration = calibration
        self.min_confidence = float(min_confidence)
        # key -> subject (or None) per key kind: parsing is a pure function of prefix and key
        self._subject_of_key: dict[str, dict[str, str | None]] = {}

    def subject_name(self, key: str, chunk: str) -> str | None:
        """``keys.parse_subject`` memoised per key (bounded: a flood of distinct keys clears it)."""
        known = self._subject_of_key.get(chunk)
        if known is None:
            known = self._subject_of_key[chunk] = {}
        try:
            return known[key]
        except KeyError:
            pass
        if len(known) >= MAX_KNOWN_KEYS:
            known.clear()
        name = known[key] = keys.parse_subject(self.prefix, key, chunk)
        return name

    def admit(self, key: str, data: bytes, chunk: str, decode: Callable[[bytes], object]):
        """Count the input, parse its key and decode it: ``(subject name, message)``, or None once
        the refusal is counted and reported."""
        self.reporter.counters.samples += 1
        name = self.subject_name(key, chunk)
        if name is None:
            self.reporter.refuse("invalid-key", key, None, f"not a {{prefix}}/{{subject}}/{chunk} key")
            return None
        msg = decode(data)
        if isinstance(msg, m.DecodeError):
            self.reporter.refuse(msg.reason, key, msg.field, msg.message, malformed=True)
            return None
        return name, msg

    def workspace_point(self, key: str, msg: m.HandSample) -> tuple[float, float, float] | None:
        """The sample's position in workspace metres, or None when it is refused (counted):
        low confidence and frames the daemon cannot map (PROTOCOL.md 4.1), never guessed at."""
        if msg.conf is not None and msg.conf < self.min_confidence:
            self.reporter.refuse("low-confidence", key, "conf",
                                 f"conf {msg.conf:.3g} < input.min_confidence {self.min_confidence:g}")
            return None
        try:
            return hand_point(msg, self.calibration)
        except FrameError as exc:
            self.reporter.refuse(exc.reason, key, "frame", exc.detail)
            return None

    def gaze_point(self, msg: m.GazeSample, goals: np.ndarray) -> np.ndarray:
        """The 3D gaze point in the workspace: ``p`` when sent; for a bare ray, the point of the ray
        closest to the goal set's centroid (``o + max(0, d.(c - o)) d``); NaN for an invalid sample
        (a blink). With a calibration, points map by ``A x + b`` and directions by ``A d``."""
        if not msg.valid:
            return np.full(3, np.nan)
        cal = self.calibration
        if msg.p is not None:
            p = np.asarray(msg.p, dtype=float)
            return p if cal is None else cal.apply(p)
        o, d = np.asarray(msg.origin, dtype=float), np.asarray(msg.dir, dtype=float)
        if cal is not None:
            o = cal.apply(o)
            d = cal.A @ d
            d = d / np.linalg.norm(d)
        return o + max(0.0, float(d @ (goals.mean(axis=0) - o))) * d


# -- ordering ----------------------------------------------------------------------------------

MAX_FILLED = 64  # late samples per gap that can retract it (swapped, not lost)

OK = "ok"


@dataclass(frozen=True)
class Restart:
    """The sender's clock jumped at the held sample ``held``: the stream restarts from it."""

    held: Any


@dataclass
class ModalityClock:
    """Ordering state of one input stream of one subject."""

    last_t: float | None = None
    last_seq: int | None = None
    last_arrival: float = -math.inf  # daemon clock of the last sample used (staleness)
    held: tuple | None = None  # (t, seq, message) of a sample that jumped, until the next decides
    gap: tuple | None = None  # (first, last, filled numbers) of the last gap counted

    def reset(self) -> None:
        self.last_t = None
        self.last_seq = None


class StreamOrder:
    """Applies the ordering rules to a stream's :class:`ModalityClock`, counting what they find."""

    def __init__(self, reporter: ErrorReporter, clock_jump_s: float):
        self.reporter = reporter
        self.counters = reporter.counters
        self.jump = float(clock_jump_s)

    def order(self, clock: ModalityClock, t: float, seq: int, key: str, msg: Any = None) -> str | Restart | None:
        """``None`` (refused, or held), :data:`OK`, or a :class:`Restart` when the clock jumped at
        the held sample.

        A sample more than ``clock_jump_s`` away from the stream's clock is held, not acted on:
        the next sample decides. If it follows the held one, the sender's clock jumped and the
        track restarts from the held sample; if it follows the old clock, the held one was a
        stray (a late or early packet) and is dropped as out-of-order -- one stray sample
        cannot end a reach. Gaps count across a jump as anywhere else."""
        jump, extra = self.jump, self.counters.extra
        held = clock.held
        restart = None
        if held is not None:
            clock.held = None
            extra["held"] -= 1
            held_t, held_seq, held_msg = held
            if 0.0 < t - held_t <= jump:  # the stream goes on from the held sample: a real jump
                extra["accepted"] += 1
                self.reporter.notice("clock-jump", key, "t", f"t jumped by {held_t - clock.last_t:.6g} s: track restarted")
                self._count_gap(clock, held_seq)
                clock.last_t, clock.last_seq = held_t, held_seq
                restart = Restart(held_msg)
            else:
                self.reporter.refuse("out-of-order", key, "t", f"t={held_t!r} jumped from {clock.last_t!r} and the "
                                     "stream did not follow it: a stray sample (dropped)")
        if clock.last_t is not None:
            step = t - clock.last_t
            if step > jump or step < -jump:
                clock.held = (t, seq, msg)
                extra["held"] += 1
                return restart  # a held sample after a confirmed jump cannot happen (it follows)
            if step <= 0:
                self.reporter.refuse("out-of-order", key, "t", f"t={t!r} is not after {clock.last_t!r}")
                self._fill_gap(clock, seq)
                return None
            self._count_gap(clock, seq)
        clock.last_t, clock.last_seq = t, seq
        return restart or OK

    def _count_gap(self, clock: ModalityClock, seq: int) -> None:
        """``seq > last + 1``: the missing numbers are gaps (the last gap is remembered, so a late
        sample filling it is not also a loss)."""
        last = clock.last_seq
        if last is not None and seq > last + 1:
            self.counters.gaps += seq - last - 1
            clock.gap = (last + 1, seq - 1, set())

    def _fill_gap(self, clock: ModalityClock, seq: int) -> None:
        """A late sample whose number was counted missing arrived after all: not a gap (it is
        counted out-of-order instead); each number once, at most ``MAX_FILLED`` per gap."""
        gap = clock.gap
        if gap is not None and gap[0] <= seq <= gap[1] and seq not in gap[2] and len(gap[2]) < MAX_FILLED:
            gap[2].add(seq)
            self.counters.gaps -= 1
