"""Camera-to-workspace calibration file v1: an affine map x_w = A x_c + b, as JSON.

::

    {"format": "intentd-calibration", "version": 1,
     "A": [[a11, a12, a13], [a21, a22, a23], [a31, a32, a33]],   # 3x3, rows
     "b": [b1, b2, b3],                                          # metres
     "rms_m": 0.002, "max_m": 0.004, "n": 12,                    # fit residuals and pair count
     "intrinsics": {"fx": 0.9, "fy": 1.6, "cx": 0.5, "cy": 0.5}}  # optional: a depth camera's
                                                                 # pinhole, in normalized image units

Written by ``intentd calibrate`` (least squares over point pairs, Mitra Sec. 3: MediaPipe
coordinates regressed onto an AprilTag frame); read by the importers and the daemon, which
apply it to every position before anything else. Reading parses JSON only (never code) and
reports the file and key of the first problem. Floats are written with the shortest repr that
reads back to the same double, so a file round-trips exactly.

Frames of a hand sample (its ``frame`` field; :func:`to_workspace`, PROTOCOL.md section 4.1):

* ``workspace`` (also ``world``): metres in the workspace frame, used as they are;
* ``camera``: metres in the camera frame, mapped by ``x_w = A x_c + b``;
* ``image``: MediaPipe-style normalized image coordinates ``(u, v)`` in [0, 1] (u = pixel x /
  width, v = pixel y / height) with ``z`` the metric depth ``d`` along the optical axis (m, from a
  depth camera). Back-projected through the pinhole ``intrinsics`` (``fx = f / width``,
  ``fy = f / height``, ``cx``, ``cy`` in the same units)::

      x_c = ((u - cx) d / fx, (v - cy) d / fy, d),   then   x_w = A x_c + b

  Without intrinsics such a sample is refused (``frame-uncalibrated``): normalized coordinates are
  not metres, and read as metres they would put the hand within a metre of the origin, silently.
* no ``frame``: the daemon's input frame, ``camera`` when a calibration is configured (every
  position is the tracker's own then) and ``workspace`` otherwise.

Landmarks are mapped one by one (the back-projection is not affine), before the tracked point is
taken from them.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "intentd-calibration"
VERSION = 1


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera in normalized image units: ``u = fx x/z + cx``, ``v = fy y/z + cy``."""

    fx: float
    fy: float
    cx: float
    cy: float

    def back_project(self, uvd) -> np.ndarray:
        """Camera-frame metres (..., 3) of normalized image points with metric depth ``(u, v, d)``."""
        uvd = np.asarray(uvd, dtype=float)
        u, v, d = uvd[..., 0], uvd[..., 1], uvd[..., 2]
        return np.stack([(u - self.cx) * d / self.fx, (v - self.cy) * d / self.fy, d], axis=-1)


@dataclass(frozen=True)
class AffineMap:
    """x_w = A x_c + b (A (3, 3), b (3,) metres) with the residuals of the fit that produced it."""

    A: np.ndarray
    b: np.ndarray
    rms_m: float = 0.0
    max_m: float = 0.0
    n: int = 0
    intrinsics: Intrinsics | None = None

    def apply(self, points) -> np.ndarray:
        """Map camera points (..., 3) to the workspace; NaN rows (invalid samples) stay NaN."""
        return apply_affine(self.A, self.b, points)


def apply_affine(A, b, points) -> np.ndarray:
    """x_w = A x_c + b for points (..., 3), row-vector form x_c A^T + b."""
    return np.asarray(points, dtype=float) @ np.asarray(A, dtype=float).T + np.asarray(b, dtype=float)


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CalibrationError(f"{where}: expected a finite number, found {value!r}")
    return float(value)


def from_dict(data, source: str = "calibration") -> AffineMap:
    """Validate a decoded calibration document; ``source`` names it in errors."""
    if not isinstance(data, dict):
        raise CalibrationError(f"{source}: expected a JSON object, found {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise CalibrationError(f"{source}: key 'format': expected {FORMAT!r}, found {data.get('format')!r}")
    if data.get("version") != VERSION:
        raise CalibrationError(f"{source}: key 'version': expected {VERSION}, found {data.get('version')!r}")
    A = data.get("A")
    if not (isinstance(A, list) and len(A) == 3 and all(isinstance(row, list) and len(row) == 3 for row in A)):
        raise CalibrationError(f"{source}: key 'A': expected a 3x3 list of rows, found {A!r}")
    A = np.array([[_number(v, f"{source}: key 'A'[{i}][{j}]") for j, v in enumerate(row)] for i, row in enumerate(A)])
    b = data.get("b")
    if not (isinstance(b, list) and len(b) == 3):
        raise CalibrationError(f"{source}: key 'b': expected a list of 3 numbers, found {b!r}")
    b = np.array([_number(v, f"{source}: key 'b'[{i}]") for i, v in enumerate(b)])
    if abs(np.linalg.det(A)) < 1e-12:
        raise CalibrationError(f"{source}: key 'A': singular matrix (determinant {np.linalg.det(A):.3g})")
    residuals = {}
    for key in ("rms_m", "max_m"):
        if key not in data:
            raise CalibrationError(f"{source}: key {key!r} is missing")
        residuals[key] = _number(data[key], f"{source}: key {key!r}")
        if residuals[key] < 0:
            raise CalibrationError(f"{source}: key {key!r}: must be >= 0, found {residuals[key]!r}")
    n = data.get("n")
    if isinstance(n, bool) or not isinstance(n, int) or n < 4:
        raise CalibrationError(f"{source}: key 'n': expected an integer >= 4, found {n!r}")
    intrinsics = None
    if data.get("intrinsics") is not None:
        k = data["intrinsics"]
        if not isinstance(k, dict) or set(k) != {"fx", "fy", "cx", "cy"}:
            raise CalibrationError(f"{source}: key 'intrinsics': expected an object with fx, fy, cx, cy, found {k!r}")
        values = {name: _number(k[name], f"{source}: key 'intrinsics'.{name}") for name in ("fx", "fy", "cx", "cy")}
        if values["fx"] <= 0 or values["fy"] <= 0:
            raise CalibrationError(f"{source}: key 'intrinsics': fx and fy must be positive, found {k!r}")
        intrinsics = Intrinsics(**values)
    return AffineMap(A, b, residuals["rms_m"], residuals["max_m"], n, intrinsics)


def to_dict(calibration: AffineMap) -> dict:
    out = {
        "format": FORMAT,
        "version": VERSION,
        "A": np.asarray(calibration.A, dtype=float).tolist(),
        "b": np.asarray(calibration.b, dtype=float).tolist(),
        "rms_m": float(calibration.rms_m),
        "max_m": float(calibration.max_m),
        "n": int(calibration.n),
    }
    k = calibration.intrinsics
    if k is not None:
        out["intrinsics"] = {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx), "cy": float(k.cy)}
    return out


def read_calibration(path: str | os.PathLike) -> AffineMap:
    """Load and validate a calibration file (JSON only; raises CalibrationError naming the problem)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise CalibrationError(f"{path}: cannot read: {error.strerror or error}") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not UTF-8 text") from None
    try:
        data = json.loads(text, parse_constant=lambda name: name)  # NaN/Infinity stay strings: rejected below
    except json.JSONDecodeError as error:
        raise CalibrationError(f"{path}: line {error.lineno} column {error.colno}: invalid JSON: {error.msg}") from None
    return from_dict(data, str(path))


def write_calibration(calibration: AffineMap, path: str | os.PathLike) -> None:
    """Write a calibration file (atomically: a crash never leaves half a file)."""
    from_dict(to_dict(calibration), "calibration to write")  # refuse what the reader would reject
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(to_dict(calibration), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(partial, path)


# ---------------------------------------------------------------------- sample frames
WORKSPACE_FRAMES = ("workspace", "world")
FRAMES = (*WORKSPACE_FRAMES, "camera", "image")


class FrameError(ValueError):
    """A hand sample whose frame cannot be mapped to the workspace: a reason code and why."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def to_workspace(frame: str | None, points, calibration: AffineMap | None) -> np.ndarray:
    """Positions (..., 3) of a sample in ``frame`` as workspace metres (the rules in the module doc).

    Raises FrameError("unknown-frame" | "frame-uncalibrated" | "out-of-range", why).
    """
    pts = np.asarray(points, dtype=float)
    if frame is None:
        frame = "workspace" if calibration is None else "camera"
    if frame in WORKSPACE_FRAMES:
        return pts
    if frame not in FRAMES:
        raise FrameError("unknown-frame", f"frame {frame!r} is none of {', '.join(FRAMES)}")
    if frame == "image" and (calibration is None or calibration.intrinsics is None):
        raise FrameError("frame-uncalibrated",
                         "normalized image coordinates are not metres: they need a calibration (input.calibration) "
                         "with 'intrinsics' and a metric depth as z (PROTOCOL.md 4.1, MediaPipe)")
    if calibration is None:
        raise FrameError("frame-uncalibrated",
                         f"frame {frame!r} needs a camera-to-workspace calibration (input.calibration)")
    if frame == "image":
        if np.any(pts[..., 2] <= 0.0):
            raise FrameError("out-of-range", "an image-frame point needs a positive depth z (metres)")
        pts = calibration.intrinsics.back_project(pts)
    return calibration.apply(pts)


def hand_point(sample, calibration: AffineMap | None) -> tuple[float, float, float]:
    """The tracked point of a ``HandSample`` in workspace metres: ``p`` mapped, or else the landmarks
    mapped one by one and then combined (``messages.tracked_point``). Raises FrameError."""
    if calibration is None and (sample.frame is None or sample.frame in WORKSPACE_FRAMES):
        return sample.point  # the common case, validated by the decoder: no copies on the hot path
    from intentd.protocol.messages import tracked_point  # (messages imports nothing from here)

    if sample.p is not None:
        point = to_workspace(sample.frame, sample.p, calibration)
    else:
        point = np.asarray(tracked_point(tuple(map(tuple, to_workspace(sample.frame, sample.landmarks, calibration)))))
    x, y, z = (float(v) for v in point)
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise FrameError("out-of-range", "the sample maps to a non-finite workspace position")
    return x, y, z
