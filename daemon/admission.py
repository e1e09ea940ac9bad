"""Admission: an input's key and payload checked before any subject state is touched.

An input is counted (``samples``), its key parsed to a subject name (``{prefix}/{subject}/{kind}``,
memoised per key), its payload decoded (``protocol.messages``); a hand sample's position is mapped
to the workspace (``protocol.calibration``: frames, confidence). Whatever fails is refused with its
reason (``daemon.reporting``) and goes no further.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from intentd.daemon.reporting import ErrorReporter
from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.protocol.calibration import AffineMap, FrameError, hand_point

__all__ = ["Admission", "MAX_KNOWN_KEYS"]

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
