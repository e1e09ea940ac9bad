"""Reach onset and end detection from hand speed, with hysteresis (pure, no I/O).

A goal posterior is about one reach: it starts from rest (the inverse-LQR convention ``v_0 = 0``)
and means nothing once the hand is at rest again. The detector splits a subject's hand stream
into reaches.

Speed (m/s) is the displacement over a short trailing window divided by the window's span,
``s_t = ||p_t - p_{t-w}|| / (t - t_{t-w})`` with the window ``w`` = ``speed_window_s`` seconds: over a
window, tracker jitter of amplitude ``j`` contributes at most ``2 j / w`` to the estimate, where
sample-to-sample differences would contribute ``2 j / dt``.

Hysteresis, two thresholds ``end_speed <= onset_speed``:

- at rest, a reach *starts* once ``s_t > onset_speed`` has held for ``onset_hold_s``; the onset is
  dated at the oldest sample of the window in which the speed first crossed (the last sample of
  rest, so the reach's first state is at rest as the model assumes);
- in a reach, it *ends* once ``s_t < end_speed`` has held for ``end_hold_s``, dated at the sample that
  confirms it.

Markers: a hand sample may carry ``reach = "start"`` or ``"end"`` (replayed datasets do). From the
first marker of a subject on, its stream is segmented by markers alone -- ``"start"`` is the onset
exactly at that sample, ``"end"`` ends the reach after that sample -- and speed no longer decides,
so a replayed episode is one reach from its first sample to its last.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["ReachEvent", "ReachDetector", "REST", "REACH"]

REST = "rest"
REACH = "reach"


@dataclass(frozen=True)
class ReachEvent:
    kind: str  # "start" | "end"
    t: float  # onset: the first sample of the reach; end: the last one
    forced: bool = False  # from a marker rather than from speed


class ReachDetector:
    """Onset / end of reaches of one hand. ``update(t, p, marker)`` returns a :class:`ReachEvent` or None.

    Sample times must increase (the runtime drops the others before they get here).
    Units: metres, seconds, m/s.
    """

    def __init__(self, onset_speed: float = 0.15, end_speed: float = 0.05, onset_hold_s: float = 0.05,
                 end_hold_s: float = 0.2, speed_window_s: float = 0.05):
        if not (0 < end_speed <= onset_speed):
            raise ValueError("need 0 < end_speed <= onset_speed (hysteresis)")
        if onset_hold_s < 0 or end_hold_s < 0 or not speed_window_s > 0:
            raise ValueError("holds must be >= 0 and the speed window positive")
        self.onset_speed = float(onset_speed)
        self.end_speed = float(end_speed)
        self.onset_hold_s = float(onset_hold_s)
        self.end_hold_s = float(end_hold_s)
        self.speed_window_s = float(speed_window_s)
        self.markers = False  # becomes True at the first marker and stays so until reset(markers=True)
        self.reset()

    @classmethod
    def from_settings(cls, settings) -> "ReachDetector":
        return cls(settings.onset_speed, settings.end_speed, settings.onset_hold_s,
                   settings.end_hold_s, settings.speed_window_s)

    def reset(self, forget_markers: bool = False) -> None:
        """Back to rest with no history (``forget_markers`` also returns to speed detection)."""
        self.state = REST
        self.speed = 0.0
        self._window: deque[tuple[float, tuple[float, float, float]]] = deque()
        self._crossed_at: float | None = None  # time the current above/below-threshold run began
        self._onset_candidate: float | None = None
        if forget_markers:
            self.markers = False

    def _speed(self, t: float, p: tuple[float, float, float]) -> float:
        window = self._window
        window.append((t, p))
        # keep one sample at or before t - w, so the span covers the whole window
        while len(window) > 2 and window[1][0] <= t - self.speed_window_s:
            window.popleft()
        t0, p0 = window[0]
        if t <= t0:
            return 0.0
        # scalar arithmetic on a 3-vector: a few C calls where numpy would make a dozen
        return math.dist(p, p0) / (t - t0)

    def update(self, t: float, p, marker: str | None = None) -> ReachEvent | None:
        """One hand sample: time (s) and position (3 floats, m), with the sample's reach marker."""
        t = float(t)
        if type(p) is not tuple:
            p = tuple(np.asarray(p, dtype=float).reshape(3).tolist())
        if marker is not None:
            if marker not in ("start", "end"):
                raise ValueError(f"reach marker must be 'start' or 'end', got {marker!r}")
            self.markers = True
        self.speed = self._speed(t, p)
        if self.markers:
            if marker == "start":
                self.state = REACH
                return ReachEvent("start", t, forced=True)
            if marker == "end" and self.state == REACH:
                self.state = REST
                return ReachEvent("end", t, forced=True)
            return None
        if self.state == REST:
            if self.speed > self.onset_speed:
                if self._crossed_at is None:
                    self._crossed_at = t
                    self._onset_candidate = self._window[0][0]
                if t - self._crossed_at >= self.onset_hold_s:
                    self.state = REACH
                    self._crossed_at = None
                    return ReachEvent("start", self._onset_candidate)
            else:
                self._crossed_at = None
            return None
        if self.speed < self.end_speed:
            if self._crossed_at is None:
                self._crossed_at = t
            if t - self._crossed_at >= self.end_hold_s:
                self.state = REST
                self._crossed_at = None
                return ReachEvent("end", t)
        else:
            self._crossed_at = None
        return None
