"""Reach onset/end detection: thresholds, hysteresis, holds, markers."""
from __future__ import annotations

import numpy as np
import pytest

from intentd.daemon.reach import REACH, REST, ReachDetector

DT = 1 / 120


def minimum_jerk(t, start, goal, t0, duration):
    s = np.clip((t - t0) / duration, 0.0, 1.0)[:, None]
    return start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def run(detector, t, p, markers=None):
    events = []
    for i in range(len(t)):
        e = detector.update(t[i], p[i], None if markers is None else markers[i])
        if e is not None:
            events.append((i, e))
    return events


def test_one_reach_is_detected_once_with_onset_at_rest():
    t = np.arange(0, 3.0, DT)
    p = minimum_jerk(t, np.zeros(3), np.array([0.4, 0.1, 0.0]), t0=1.0, duration=0.8)
    rng = np.random.default_rng(0)
    p = p + rng.normal(0, 0.0005, p.shape)  # 0.5 mm tracker jitter
    events = run(ReachDetector(), t, p)
    assert [e.kind for _, e in events] == ["start", "end"]
    (i_on, on), (i_end, end) = events
    assert 1.0 <= on.t < 1.15  # dated at the start of the crossing window, near the true onset
    assert on.t < t[i_on]  # confirmed after the hold
    assert 1.8 - 0.1 < end.t < 1.8 + 0.5  # the motion ends at 1.8 s
    assert not on.forced and not end.forced


def test_hysteresis_ignores_speed_between_thresholds():
    # 0.1 m/s is below onset (0.15) and above end (0.05): a drift never starts a reach ...
    t = np.arange(0, 2.0, DT)
    drift = np.c_[0.1 * t, np.zeros_like(t), np.zeros_like(t)]
    assert run(ReachDetector(), t, drift) == []
    # ... and never ends one
    det = ReachDetector()
    fast = np.c_[0.5 * t, np.zeros_like(t), np.zeros_like(t)]
    for i in range(30):
        det.update(t[i], fast[i])
    assert det.state == REACH
    for i in range(30, len(t)):
        det.update(t[i], fast[29] + drift[i] - drift[29])
    assert det.state == REACH


def test_short_spike_below_hold_does_not_start():
    det = ReachDetector(onset_hold_s=0.1)
    t = np.arange(0, 1.0, DT)
    p = np.zeros((len(t), 3))
    p[60:, 0] = 0.005  # a 5 mm jump: one window of high speed, shorter than the hold
    assert run(det, t, p) == []
    assert det.state == REST


def test_markers_force_onset_and_end_and_disable_speed():
    det = ReachDetector()
    t = np.arange(0, 1.0, DT)
    p = np.zeros((len(t), 3))
    markers = [None] * len(t)
    markers[10] = "start"
    markers[50] = "end"
    events = run(det, t, p, markers)  # the hand never moves, yet markers decide
    assert [(i, e.kind, e.t, e.forced) for i, e in events] == [(10, "start", t[10], True), (50, "end", t[50], True)]
    moving = np.c_[np.linspace(0, 1, len(t)), np.zeros(len(t)), np.zeros(len(t))]
    assert run(det, t + 2, moving) == []  # speed no longer starts reaches for this subject
    det.reset(forget_markers=True)
    assert [e.kind for _, e in run(det, t + 4, moving)] == ["start"]


def test_invalid_settings_and_markers():
    with pytest.raises(ValueError):
        ReachDetector(onset_speed=0.1, end_speed=0.2)
    with pytest.raises(ValueError):
        ReachDetector().update(0.0, [0, 0, 0], marker="begin")
