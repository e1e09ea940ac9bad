"""The daemon's counters and latency ring: what the status reports, in one typed place.

Every part of the runtime counts into one :class:`Counters`; the status (``daemon.status``)
reads it. A count is never lost and never makes the status unencodable: :func:`saturated` clips
each one to the encoding's bound.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from intentd.protocol import messages as m

__all__ = ["Counters", "LatencyRing", "saturated", "EXTRA_COUNTS"]

# runtime extras beside the Status fields, reported as model["runtime.NAME"]
EXTRA_COUNTS = (
    "accepted", "refused", "forecasts", "forecasts_reused", "forecasts_skipped", "answers_reused",
    "reaches", "rest_resets", "stale_gaze", "goal_set_changes", "queries", "ticks", "late_ticks",
    "reloads", "forgotten_subjects", "held", "reach_splits", "goal_set_restarts", "direct", "queued",
)


@dataclass
class Counters:
    """The Status message's counters (same names) and the runtime's extras."""

    samples: int = 0  # inputs received (hand, gaze, goal sets), whatever became of them
    predictions: int = 0
    malformed: int = 0
    overruns: int = 0
    gaps: int = 0
    out_of_order: int = 0
    errors: dict[str, int] = field(default_factory=dict)  # reason -> count
    extra: dict[str, int] = field(default_factory=lambda: dict.fromkeys(EXTRA_COUNTS, 0))

    def count(self, reason: str) -> None:
        self.errors[reason] = self.errors.get(reason, 0) + 1


class LatencyRing:
    """The last ``size`` latencies (us) in a fixed-size ring; percentiles over what it holds.

    A plain list: ``add`` runs once per sample and is one list store, the conversion to an array
    is paid by ``percentiles``, once per status."""

    def __init__(self, size: int):
        self.size = int(size)
        self._values = [0.0] * self.size
        self._n = 0

    def add(self, value_us: float) -> None:
        self._values[self._n % self.size] = value_us
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self.size)

    def percentiles(self) -> dict[str, float]:
        held = np.array(self._values[: len(self)])
        if not len(held):
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        p50, p99 = np.percentile(held, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(held.max())}


def saturated(count) -> int:
    """A counter as the status encodes it: saturating at ``MAX_SEQ`` (2^64 - 1) instead of
    overflowing the encoding."""
    return count if type(count) is not int else min(max(count, 0), m.MAX_SEQ)
