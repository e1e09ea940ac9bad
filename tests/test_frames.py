"""Hand-sample frames and confidence: workspace, camera and MediaPipe image coordinates + depth.

The mapping rules are pure (``protocol.calibration.to_workspace``); the daemon's runtime drops
and counts what it cannot map (an uncalibrated frame, an unknown one, a low confidence) and keeps
serving.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from intentd.daemon.inbox import HAND, InboxItem
from intentd.protocol import messages as m
from intentd.protocol.calibration import (
    AffineMap,
    CalibrationError,
    FrameError,
    Intrinsics,
    hand_point,
    read_calibration,
    to_workspace,
    write_calibration,
)
from tests.test_runtime import GOALS3, random_model, reach_episode, runtime

# A camera 1.2 m above the table looking down at the workspace: x_w = A x_c + b.
A = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
B = np.array([0.0, 0.6, 1.2])
K = Intrinsics(fx=0.9, fy=1.6, cx=0.5, cy=0.5)  # 1280 x 720, f = 1152 px
CAL = AffineMap(A, B, 0.001, 0.002, 12, K)


def project(x_c: np.ndarray) -> np.ndarray:
    """What a depth camera reports: normalized (u, v) and the depth d = z_c."""
    return np.stack([K.fx * x_c[..., 0] / x_c[..., 2] + K.cx, K.fy * x_c[..., 1] / x_c[..., 2] + K.cy, x_c[..., 2]], -1)


def test_workspace_frame_is_used_as_is_and_camera_is_mapped() -> None:
    p = np.array([0.1, 0.2, 0.3])
    assert np.array_equal(to_workspace("workspace", p, CAL), p)
    assert np.array_equal(to_workspace("world", p, None), p)
    np.testing.assert_allclose(to_workspace("camera", p, CAL), A @ p + B, atol=1e-15)
    # no frame: the daemon's input frame, camera when a calibration is configured
    np.testing.assert_allclose(to_workspace(None, p, CAL), A @ p + B, atol=1e-15)
    assert np.array_equal(to_workspace(None, p, None), p)


def test_image_frame_back_projects_through_the_intrinsics() -> None:
    rng = np.random.default_rng(3)
    workspace = rng.uniform([-0.3, 0.3, 0.0], [0.3, 1.0, 0.3], (21, 3))
    camera = (workspace - B) @ A  # A is orthogonal here: x_c = A^T (x_w - b)
    uvd = project(camera)
    assert np.all((uvd[:, :2] > 0) & (uvd[:, :2] < 1))  # in the image: MediaPipe's normalized range
    np.testing.assert_allclose(to_workspace("image", uvd, CAL), workspace, atol=1e-12)


@pytest.mark.parametrize("frame, calibration, reason", [
    ("image", None, "frame-uncalibrated"),
    ("image", AffineMap(A, B, 0.0, 0.0, 4), "frame-uncalibrated"),  # no intrinsics: no depth model
    ("camera", None, "frame-uncalibrated"),
    ("pixels", CAL, "unknown-frame"),
])
def test_unmappable_frames_are_refused_with_a_reason(frame, calibration, reason) -> None:
    with pytest.raises(FrameError) as info:
        to_workspace(frame, [0.5, 0.5, 0.8], calibration)
    assert info.value.reason == reason


def test_image_frame_needs_a_positive_depth() -> None:
    with pytest.raises(FrameError, match="positive depth") as info:
        to_workspace("image", [0.5, 0.5, 0.0], CAL)
    assert info.value.reason == "out-of-range"


def test_landmarks_are_mapped_one_by_one_before_the_tracked_point() -> None:
    rng = np.random.default_rng(5)
    workspace = rng.uniform([-0.1, 0.5, 0.05], [0.1, 0.7, 0.2], (21, 3))
    uvd = project((workspace - B) @ A)
    sample = m.HandSample(t=1.0, seq=0, landmarks=tuple(map(tuple, uvd)), frame="image")
    want = m.tracked_point(tuple(map(tuple, workspace)))
    np.testing.assert_allclose(hand_point(sample, CAL), want, atol=1e-12)


def test_calibration_file_keeps_the_intrinsics(tmp_path) -> None:
    path = tmp_path / "cal.json"
    write_calibration(CAL, path)
    back = read_calibration(path)
    assert back.intrinsics == K and np.array_equal(back.A, A)
    text = path.read_text().replace('"fx": 0.9', '"fx": -0.9')
    path.write_text(text)
    with pytest.raises(CalibrationError, match="fx and fy must be positive"):
        read_calibration(path)


def _samples(t, p, frame=None, conf=None, calibration_to=None):
    """Hand payloads of one reach; positions given in the workspace, sent in ``frame``."""
    out = []
    for i in range(len(t)):
        q = p[i]
        if frame == "image":
            q = project((q - B) @ A)
        out.append(m.encode_hand(m.HandSample(t=float(t[i]), seq=i, p=tuple(map(float, q)), frame=frame,
                                              conf=conf, reach="start" if i == 0 else None)))
    return out


def _run(rt, payloads, subject="alice"):
    for payload in payloads:
        rt.handle(InboxItem(HAND, f"intentd/{subject}/hand", payload, time.perf_counter()))


@pytest.fixture(scope="module")
def model():
    return random_model()


def test_daemon_maps_image_samples_like_workspace_ones(model, tmp_path) -> None:
    path = tmp_path / "cal.json"
    write_calibration(CAL, path)
    t, p = reach_episode(GOALS3[0])
    rt_ws, out_ws = runtime(model)
    _run(rt_ws, _samples(t, p))
    rt_img, out_img = runtime(model, input={"calibration": str(path)})
    _run(rt_img, _samples(t, p, frame="image"))
    np.testing.assert_allclose(out_img.probs("alice"), out_ws.probs("alice"), atol=1e-9)
    assert len(out_img.probs("alice")) == len(t)


def test_daemon_refuses_image_samples_without_a_calibration_and_keeps_serving(model) -> None:
    t, p = reach_episode(GOALS3[1])
    rt, out = runtime(model)
    _run(rt, _samples(t, p, frame="image"))
    assert rt.errors["frame-uncalibrated"] == len(t) and not out.predictions
    assert out.errors and out.errors[0].reason == "frame-uncalibrated" and "intrinsics" in out.errors[0].detail
    _run(rt, _samples(t + 5.0, p))  # the same person in metres: served
    assert len(out.probs("alice")) == len(t)


def test_low_confidence_samples_are_dropped_and_counted(model) -> None:
    t, p = reach_episode(GOALS3[2])
    rt, out = runtime(model)
    payloads = _samples(t, p, conf=0.9)
    low = set(range(5, len(t), 4))
    for i in low:
        payloads[i] = m.encode_hand(m.HandSample(t=float(t[i]), seq=i, p=tuple(map(float, p[i])), conf=0.2))
    _run(rt, payloads)
    assert rt.errors["low-confidence"] == len(low)
    answered = {pred.seq for _, pred in out.predictions if pred.state == "reaching"}
    assert answered.isdisjoint(low) and len(answered) == len(t) - len(low)
    assert rt.gaps == 0 and rt.out_of_order == 0  # a dropped sample is neither a gap nor out of order
    assert math.isclose(rt.cfg.input.min_confidence, 0.5)
