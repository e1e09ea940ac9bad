"""Refusals and notices: every input not used is counted by reason and reported on the errors key.

A flood of bad input is counted in full but reported sparsely (at most
``MAX_ERROR_REPORTS_PER_S`` reports a second, each carrying the running count of its reason and
key), and no report that cannot be built ever loses the count.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, Protocol

from intentd.daemon.counters import Counters
from intentd.protocol import messages as m

__all__ = ["ErrorReporter", "ErrorSink", "REFUSALS", "NOTICES", "safe_text"]

log = logging.getLogger("intentd.runtime")

# runtime refusal reasons (besides the decoder's REASONS); all are reason codes [a-z0-9-]
REFUSALS = {
    "invalid-key": "the key is not {prefix}/{subject}/{kind} with a valid subject",
    "out-of-order": "sample time not after the subject's previous one (dropped)",
    "too-many-subjects": "daemon.max_subjects subjects are tracked already",
    "no-goal-set": "the subject has no goal set yet (no default, none received)",
    "goal-set-name": "the goal set's name differs from the one in its key",
    "gaze-invalid": "the gaze sample cannot be used (see detail)",
    "label-unused": "the label names no goal of the subject's goal set, labels no reach, or adaptation is off",
}
# not refusals, reported in the errors map too: the input was used, but something was off
NOTICES = ("clock-jump", "forecast-invalid")

MAX_ERROR_REPORTS_PER_S = 100
MAX_TEXT = 1000
MAX_COUNTED_KEYS = 4096  # (reason, key) pairs counted for the reports; a flood of keys clears them


class ErrorSink(Protocol):
    def publish_error(self, payload: bytes) -> None: ...


class ErrorReporter:
    """Counts refusals into ``counters`` and publishes rate-limited error reports to ``sink``."""

    def __init__(self, counters: Counters, sink: ErrorSink, clock: Callable[[], float] = time.perf_counter,
                 wall: Callable[[], float] = time.time):
        self.counters = counters
        self.sink = sink
        self.clock = clock
        self.wall = wall
        self._seq = 0
        self._counts: dict[tuple[str, str], int] = {}
        self._window = (0.0, 0)  # (start of the current second, reports sent in it)

    def wall_time(self) -> float:
        """The wall clock as the messages bound it."""
        return min(max(self.wall(), 0.0), m.MAX_TIME_S)

    def refuse(self, reason: str, key: str, field_name: str | None, detail: str, *, malformed: bool = False) -> None:
        """An input not used: counted by reason and reported (rate-limited) on the errors key."""
        c = self.counters
        c.count(reason)
        c.extra["refused"] += 1
        if malformed:
            c.malformed += 1
        elif reason == "out-of-order":
            c.out_of_order += 1
        self.report(reason, key, field_name, detail)

    def notice(self, reason: str, key: str, field_name: str | None, detail: str) -> None:
        """An input used although something was off (``NOTICES``): counted and reported."""
        self.counters.count(reason)
        self.report(reason, key, field_name, detail)

    def report(self, reason: str, key: str, field_name: str | None, detail: str) -> None:
        counted = (reason, key[:200])
        if counted not in self._counts and len(self._counts) > MAX_COUNTED_KEYS:
            self._counts.clear()  # bounded memory under a flood of distinct keys
        self._counts[counted] = self._counts.get(counted, 0) + 1
        now = self.clock()
        window_start, sent = self._window
        if now - window_start >= 1.0:
            window_start, sent = now, 0
        if sent >= MAX_ERROR_REPORTS_PER_S:
            self._window = (window_start, sent)
            return
        self._window = (window_start, sent + 1)
        self._seq += 1
        try:
            report = m.ErrorReport(t=self.wall_time(), seq=self._seq, reason=reason,
                                   field=_short_ident(field_name), key=safe_text(key),
                                   detail=safe_text(detail), count=self._counts[counted])
            self.sink.publish_error(m.encode_error(report))
        except m.MessageError as exc:  # never lose the count over a report that cannot be built
            log.debug("error report not sent: %s", exc)


def safe_text(text: str) -> str:
    """Text as a message field holds it: valid UTF-8, at most ``MAX_TEXT`` bytes."""
    text = str(text)
    if len(text.encode("utf-8", "replace")) > MAX_TEXT:
        text = text.encode("utf-8", "replace")[:MAX_TEXT].decode("utf-8", "ignore")
    return text.encode("utf-8", "replace").decode("utf-8")


def _short_ident(name: str | None) -> str | None:
    if not name:
        return None
    name = "".join(c for c in name if c.isprintable())[:60]
    return name or None
