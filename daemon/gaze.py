"""Gaze: streaming fixation detection, target assignment and the average-fixation-duration prior.

Pure computation, no I/O; the daemon and the offline evaluation share it.

Pipeline (Mitra et al., "Multimodal target prediction", Sec. 2 and 4)::

    gaze samples (t, 3D point, optional eye origin)
      -> [downsample_average: 120 Hz -> 30 Hz by averaging four frames]
      -> FixationDetector (I-VT or I-DT)  -> Fixation events
      -> assign_targets (nearest target within a radius, or smallest angle from the eye)
      -> afd_prior (Mitra eq. 1 with a uniform floor)   = the gaze prior p(g)

Units: times in seconds, positions in metres, angles in degrees, velocities in deg/s (angular,
when an eye origin is given) or m/s (linear speed of the 3D gaze point, when it is not).

Thresholds (defaults, all overridable):

* ``velocity_threshold_deg_s = 30`` deg/s: I-VT angular velocity threshold between consecutive
  gaze directions (used when every sample carries an eye origin).
* ``speed_threshold_m_s = 0.5`` m/s: I-VT linear speed of the 3D gaze point (no eye origin);
  30 deg/s at a viewing distance of 1 m sweeps 1 m * 30 * pi/180 = 0.52 m/s.
* ``max_dispersion_deg = 1.5`` deg / ``max_dispersion_m = 0.03`` m: I-DT dispersion, defined as
  the largest angle between a sample's gaze direction and the window's mean direction (angular)
  or the largest distance of a sample from the window's centroid (linear), i.e. a radius
  (1.5 deg at 1 m is 0.026 m).
* ``min_duration_s = 0.1`` s: shortest fixation emitted, duration = last - first sample time
  (a 1e-9 s tolerance absorbs rounding of sample clocks, e.g. 3/30 s).
* ``max_gap_s = 0.075`` s: two consecutive *valid* samples further apart than this end a
  fixation (invalid samples, blinks or dropped frames in between); shorter gaps are bridged.
  It must exceed the sample interval (rates above 13.3 Hz for the default).

Depth noise. A 3D gaze point from binocular vergence jitters along the eye ray by centimetres per
sample, and that jitter alone exceeds the linear speed threshold, so without an eye origin no
fixation would ever be found. Velocity and dispersion are therefore measured on gaze *directions*
whenever an origin is known: the sample's own eye origin, else a ``viewpoint`` (a configured head
position, or one estimated from recorded gaze by ``estimate_viewpoint``: the point where the
principal axes of the gaze clouds around the targets meet, since depth noise stretches each
cloud along its ray). Only with neither does the detector fall back to the linear speed.

The linear thresholds assume a viewing distance near 1 m (Mitra's targets at 0.95-1.15 m). For
raw 90-120 Hz 3D gaze hit points at 1-3 m, as in VR, average to about 30 Hz first
(``average_frames=3`` or ``4``) and scale the speed threshold with distance (30 deg/s at 2 m is
1.05 m/s); frame-to-frame noise of raw hit points alone can exceed 0.5 m/s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_DURATION_TOL_S = 1e-9  # rounding of sample clocks, e.g. 0.1 - 3/30 < 0


@dataclass(frozen=True)
class Fixation:
    """One fixation: first and last sample times, their difference, mean gaze point (and eye origin)."""

    start: float
    end: float
    duration: float
    centroid: np.ndarray  # (3,) metres
    n_samples: int
    origin: np.ndarray | None = None  # (3,) mean eye origin, when samples carried one


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between direction vectors (broadcast over leading axes), stable near 0 (atan2 form)."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


class _Buffer:
    """Growable (n, width) float buffer with O(1) append and pop-front (the I-DT window)."""

    def __init__(self, width: int, capacity: int = 64):
        self._data = np.empty((capacity, width))
        self._lo = 0
        self._hi = 0

    def __len__(self) -> int:
        return self._hi - self._lo

    def append(self, row: np.ndarray) -> None:
        if self._hi == len(self._data):
            n = len(self)
            if 2 * n > len(self._data):  # more than half full: grow, else compact in place
                grown = np.empty((2 * len(self._data), self._data.shape[1]))
                grown[:n] = self._data[self._lo : self._hi]
                self._data = grown
            else:
                self._data[:n] = self._data[self._lo : self._hi]
            self._lo, self._hi = 0, n
        self._data[self._hi] = row
        self._hi += 1

    def pop_front(self) -> None:
        self._lo += 1

    def clear(self) -> None:
        self._lo = self._hi = 0

    def view(self) -> np.ndarray:
        return self._data[self._lo : self._hi]


class FixationDetector:
    """Streaming fixation detector, one gaze sample at a time.

    ``method="ivt"`` (velocity threshold, Salvucci & Goldberg 2000): a fixation is a maximal run of
    valid samples in which every consecutive pair moves slower than the threshold, angular
    velocity ``angle(d_{i-1}, d_i) / (t_i - t_{i-1})`` with ``d = (point - origin) / |point - origin|``
    when eye origins are given, else the speed ``|p_i - p_{i-1}| / (t_i - t_{i-1})``.

    ``method="idt"`` (dispersion threshold): a window spanning at least ``min_duration_s`` whose
    dispersion (radius, see module docstring) is within the maximum starts a fixation; it grows
    while the dispersion of window + new sample stays within the maximum. A window that is too
    dispersed drops its oldest sample.

    Both: a run ends at a gap of more than ``max_gap_s`` between valid samples, and only runs of
    at least ``min_duration_s`` are emitted. Whether eye origins are used is fixed by the first
    valid sample (after construction or ``reset``); mixing samples with and without origin raises.
    Times must be finite and strictly increasing across all pushes, valid or not.
    """

    def __init__(
        self,
        method: str = "ivt",
        *,
        velocity_threshold_deg_s: float = 30.0,
        speed_threshold_m_s: float = 0.5,
        max_dispersion_deg: float = 1.5,
        max_dispersion_m: float = 0.03,
        min_duration_s: float = 0.1,
        max_gap_s: float = 0.075,
    ):
        if method not in ("ivt", "idt"):
            raise ValueError(f"method must be 'ivt' or 'idt', got {method!r}")
        for name, value in [
            ("velocity_threshold_deg_s", velocity_threshold_deg_s),
            ("speed_threshold_m_s", speed_threshold_m_s),
            ("max_dispersion_deg", max_dispersion_deg),
            ("max_dispersion_m", max_dispersion_m),
            ("max_gap_s", max_gap_s),
        ]:
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not (np.isfinite(min_duration_s) and min_duration_s >= 0):
            raise ValueError(f"min_duration_s must be >= 0, got {min_duration_s!r}")
        self.method = method
        self.velocity_threshold_deg_s = float(velocity_threshold_deg_s)
        self.speed_threshold_m_s = float(speed_threshold_m_s)
        self.max_dispersion_deg = float(max_dispersion_deg)
        self.max_dispersion_m = float(max_dispersion_m)
        self.min_duration_s = float(min_duration_s)
        self.max_gap_s = float(max_gap_s)
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every sample and the origin mode."""
        self._last_t: float | None = None  # last pushed sample time (valid or not)
        self._last_valid_t: float | None = None
        self._angular: bool | None = None  # fixed by the first valid sample
        # window rows: t, x, y, z (, ox, oy, oz); I-VT keeps only the running sums below
        self._window = _Buffer(7)
        self._confirmed = False  # I-DT: window is a fixation
        # I-VT run: first time, last time, sums of points and origins, count, last point/origin
        self._run_start = 0.0
        self._run_end = 0.0
        self._run_sum = np.zeros(3)
        self._run_origin_sum = np.zeros(3)
        self._run_n = 0
        self._prev_point = np.zeros(3)
        self._prev_origin = np.zeros(3)

    @property
    def last_valid_t(self) -> float | None:
        """Time of the latest valid sample pushed, None if none yet."""
        return self._last_valid_t

    # -- input ---------------------------------------------------------------------------------
    def push(self, t: float, point, origin=None) -> list[Fixation]:
        """Consume one sample; return the fixations it completed (zero or one, two never).

        ``point`` is the 3D gaze point (NaN or inf anywhere = invalid sample, e.g. a blink),
        ``origin`` the eye position for angular velocity / dispersion (None: linear).
        """
        t = float(t)
        point = np.array(point, dtype=float)  # a copy: the caller may reuse its buffer
        if point.shape != (3,):
            raise ValueError(f"gaze point must have shape (3,), got {point.shape}")
        if origin is not None:
            origin = np.array(origin, dtype=float)
            if origin.shape != (3,):
                raise ValueError(f"eye origin must have shape (3,), got {origin.shape}")
        if not np.isfinite(t):
            raise ValueError(f"sample time must be finite, got {t!r}")
        if self._last_t is not None and t <= self._last_t:
            raise ValueError(f"sample times must increase strictly: {t!r} after {self._last_t!r}")
        valid = bool(np.all(np.isfinite(point))) and (origin is None or bool(np.all(np.isfinite(origin))))
        if valid:
            angular = origin is not None
            if self._angular is not None and angular != self._angular:
                raise ValueError(
                    "gaze samples must all carry an eye origin or none do "
                    f"(first valid sample {'had' if self._angular else 'had no'} origin)"
                )
            if angular and np.linalg.norm(point - origin) == 0.0:
                raise ValueError("gaze point coincides with the eye origin: no gaze direction")
            self._angular = angular
        self._last_t = t

        out: list[Fixation] = []
        gap = self._last_valid_t is not None and t - self._last_valid_t > self.max_gap_s
        if gap:  # a blink or dropout longer than max_gap ends whatever was running
            self._close(out)
        if not valid:
            return out
        if self.method == "ivt":
            self._push_ivt(t, point, origin, out)
        else:
            self._push_idt(t, point, origin, out)
        self._last_valid_t = t
        return out

    def flush(self) -> list[Fixation]:
        """End of stream: emit the fixation in progress (if long enough) and clear the run."""
        out: list[Fixation] = []
        self._close(out)
        return out

    def current(self) -> Fixation | None:
        """The fixation in progress if it already lasts ``min_duration_s`` (else None)."""
        if self.method == "ivt":
            return self._run_fixation() if self._run_n else None
        return self._window_fixation() if self._confirmed else None

    # -- I-VT ----------------------------------------------------------------------------------
    def _velocity(self, t: float, point: np.ndarray, origin) -> tuple[float, float]:
        """(velocity, threshold) between the previous valid sample and this one."""
        dt = t - self._run_end
        if self._angular:
            a = _angle_deg(_unit(self._prev_point - self._prev_origin), _unit(point - origin))
            return float(a) / dt, self.velocity_threshold_deg_s
        return float(np.linalg.norm(point - self._prev_point)) / dt, self.speed_threshold_m_s

    def _push_ivt(self, t, point, origin, out) -> None:
        if self._run_n:
            velocity, threshold = self._velocity(t, point, origin)
            if velocity >= threshold:  # a saccade: the run ends before this sample
                self._close(out)
        if not self._run_n:
            self._run_start = t
            self._run_sum[:] = 0.0
            self._run_origin_sum[:] = 0.0
        self._run_end = t
        self._run_sum += point
        if origin is not None:
            self._run_origin_sum += origin
            self._prev_origin = origin
        self._prev_point = point
        self._run_n += 1

    def _run_fixation(self) -> Fixation | None:
        duration = self._run_end - self._run_start
        if duration < self.min_duration_s - _DURATION_TOL_S:
            return None
        n = self._run_n
        origin = self._run_origin_sum / n if self._angular else None
        return Fixation(self._run_start, self._run_end, duration, self._run_sum / n, n, origin)

    # -- I-DT ----------------------------------------------------------------------------------
    def _dispersion(self, rows: np.ndarray) -> tuple[float, float]:
        """(dispersion, maximum) of window rows [t, p(3), o(3)]: a radius in degrees or metres."""
        points = rows[:, 1:4]
        if self._angular:
            dirs = _unit(points - rows[:, 4:7])
            mean_dir = _unit(dirs.mean(axis=0))
            return float(np.max(_angle_deg(dirs, mean_dir))), self.max_dispersion_deg
        centroid = points.mean(axis=0)
        return float(np.max(np.linalg.norm(points - centroid, axis=1))), self.max_dispersion_m

    def _push_idt(self, t, point, origin, out) -> None:
        row = np.empty(7)
        row[0] = t
        row[1:4] = point
        row[4:7] = origin if origin is not None else 0.0
        if self._confirmed:
            rows = np.vstack([self._window.view(), row])
            dispersion, maximum = self._dispersion(rows)
            if dispersion <= maximum:
                self._window.append(row)
                return
            self._close(out)  # the new sample starts the next window
        self._window.append(row)
        while len(self._window) and self._span() >= self.min_duration_s - _DURATION_TOL_S:
            dispersion, maximum = self._dispersion(self._window.view())
            if dispersion <= maximum:
                self._confirmed = True
                return
            self._window.pop_front()

    def _span(self) -> float:
        rows = self._window.view()
        return float(rows[-1, 0] - rows[0, 0])

    def _window_fixation(self) -> Fixation:
        rows = self._window.view()
        origin = rows[:, 4:7].mean(axis=0) if self._angular else None
        start, end = float(rows[0, 0]), float(rows[-1, 0])
        return Fixation(start, end, end - start, rows[:, 1:4].mean(axis=0), len(rows), origin)

    # -- both ----------------------------------------------------------------------------------
    def _close(self, out: list[Fixation]) -> None:
        fixation = self.current()
        if fixation is not None:
            out.append(fixation)
        self._run_n = 0
        self._window.clear()
        self._confirmed = False


def _as_points(name: str, a, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {a.shape}")
    return a


def detect_fixations(t, points, origins=None, *, method: str = "ivt", **thresholds) -> list[Fixation]:
    """All fixations of a recorded trace: the streaming detector run over the arrays, then flushed.

    ``t`` (N,) seconds strictly increasing, ``points`` (N, 3) metres with NaN rows invalid,
    ``origins`` (N, 3) eye positions or None; ``thresholds`` as for ``FixationDetector``.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t must be one-dimensional, got shape {t.shape}")
    points = _as_points("points", points, len(t))
    origins = None if origins is None else _as_points("origins", origins, len(t))
    detector = FixationDetector(method, **thresholds)
    fixations: list[Fixation] = []
    for i in range(len(t)):  # the stream itself: sequential by definition
        fixations += detector.push(t[i], points[i], None if origins is None else origins[i])
    return fixations + detector.flush()


def downsample_average(t, points, factor: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Average blocks of ``factor`` consecutive frames (Mitra Sec. 4: 120 Hz gaze -> 30 Hz, 4 frames).

    ``points`` is (N, D) (stack eye origins as extra columns to average them alongside). Within a
    block, rows with any non-finite value are excluded from the mean; a block with no valid row is
    a NaN row. The block's time is its *last* frame's time, when its mean first becomes known, so
    that a causal consumer never sees a value before its samples exist. A trailing incomplete
    block is dropped. Returns (t_blocks (N // factor,), points_blocks (N // factor, D)).
    """
    if int(factor) != factor or factor < 1:
        raise ValueError(f"factor must be a positive integer, got {factor!r}")
    factor = int(factor)
    t = np.asarray(t, dtype=float)
    points = np.asarray(points, dtype=float)
    if t.ndim != 1 or points.ndim != 2 or len(points) != len(t):
        raise ValueError(f"need t (N,) and points (N, D), got {t.shape} and {points.shape}")
    n_blocks = len(t) // factor
    blocks = points[: n_blocks * factor].reshape(n_blocks, factor, points.shape[1])
    valid = np.all(np.isfinite(blocks), axis=2)  # (B, factor)
    count = valid.sum(axis=1)
    total = np.where(valid[..., None], blocks, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count[:, None]
    mean[count == 0] = np.nan
    return t[factor - 1 : n_blocks * factor : factor].copy(), mean


def assign_targets(
    centroids,
    targets,
    *,
    origins=None,
    radius_m: float = 0.15,
    max_angle_deg: float = 10.0,
) -> np.ndarray:
    """Target index of each fixation, -1 for none.

    Without origins: the nearest target by Euclidean distance, if within ``radius_m`` metres.
    With origins (F, 3): the target whose direction from the eye makes the smallest angle with the
    gaze ray ``centroid - origin``, if within ``max_angle_deg`` degrees (robust to depth error of
    the 3D gaze point). Ties go to the lower index.
    """
    centroids = np.atleast_2d(np.asarray(centroids, dtype=float))
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    if centroids.size == 0:
        return np.zeros(0, dtype=int)
    if centroids.shape[1] != 3 or targets.shape[1] != 3:
        raise ValueError("centroids and targets must be (N, 3) arrays")
    if origins is None:
        dist = np.linalg.norm(centroids[:, None, :] - targets[None, :, :], axis=2)  # (F, G)
        best = np.argmin(dist, axis=1)
        ok = dist[np.arange(len(best)), best] <= radius_m
    else:
        origins = np.atleast_2d(np.asarray(origins, dtype=float))
        if origins.shape != centroids.shape:
            raise ValueError(f"origins must match centroids {centroids.shape}, got {origins.shape}")
        rays = _unit(centroids - origins)[:, None, :]
        to_target = _unit(targets[None, :, :] - origins[:, None, :])
        angle = _angle_deg(rays, to_target)  # (F, G)
        best = np.argmin(angle, axis=1)
        ok = angle[np.arange(len(best)), best] <= max_angle_deg
    return np.where(ok, best, -1)


def estimate_viewpoint(points, targets, *, radius_m: float = 0.3, min_elongation: float = 2.0,
                       min_points: int = 30) -> np.ndarray | None:
    """Where the gaze rays come from, from 3D gaze points alone (N, 3); None when the data cannot tell.

    Each valid point joins the nearest of ``targets`` (G, 3) within ``radius_m``. Depth noise
    stretches each target's cloud along the ray from the eye, so its principal axis (SVD of the
    centred cloud) is that ray when the cloud is elongated: first singular value at least
    ``min_elongation`` times the second. The viewpoint is the least-squares meeting point of those
    lines, ``argmin_x sum_k |(I - d_k d_k^T)(x - c_k)|^2``, solved as
    ``(sum_k P_k) x = sum_k P_k c_k`` with ``P_k = I - d_k d_k^T`` (c_k the cloud's centroid, d_k its
    axis). Needs two elongated clouds whose axes are not parallel (condition number below 1e6);
    without depth noise the clouds are round and no viewpoint is needed (the linear speed works)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    targets = np.asarray(targets, dtype=float).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0 or len(targets) < 2:
        return None
    dist = np.linalg.norm(points[:, None, :] - targets[None, :, :], axis=2)
    nearest = np.argmin(dist, axis=1)
    near = dist[np.arange(len(points)), nearest] <= radius_m
    A = np.zeros((3, 3))
    b = np.zeros(3)
    lines = 0
    for k in range(len(targets)):
        cloud = points[near & (nearest == k)]
        if len(cloud) < min_points:
            continue
        centroid = cloud.mean(axis=0)
        _, sv, vt = np.linalg.svd(cloud - centroid, full_matrices=False)
        if sv[1] <= 0 or sv[0] / sv[1] < min_elongation:
            continue
        P = np.eye(3) - np.outer(vt[0], vt[0])
        A += P
        b += P @ centroid
        lines += 1
    if lines < 2 or np.linalg.cond(A) > 1e6:
        return None
    return np.linalg.solve(A, b)


def afd_prior(durations, target_index, n_targets: int, *, eps: float = 0.1) -> np.ndarray:
    """The gaze prior of Mitra eq. 1 with a uniform floor.

    AFD_g = (total duration of fixations on g) / (number of fixations on g), 0 if none;
    p_afd(g) = AFD_g / sum_g' AFD_g'  (Mitra eq. 1);
    p(g) = (1 - eps) p_afd(g) + eps / G, so that an unfixated target keeps eps / G and can still win
    once the hand likelihood is fused (Mitra eq. 2). Uniform when no assigned fixation has a
    positive duration. Fixations with index -1 (no target) are ignored.
    """
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"eps must lie in [0, 1], got {eps!r}")
    if n_targets < 1:
        raise ValueError("need at least one target")
    durations = np.asarray(durations, dtype=float).reshape(-1)
    target_index = np.asarray(target_index, dtype=int).reshape(-1)
    keep = target_index >= 0
    total = np.bincount(target_index[keep], weights=durations[keep], minlength=n_targets)
    count = np.bincount(target_index[keep], minlength=n_targets)
    afd = np.divide(total, count, out=np.zeros(n_targets), where=count > 0)
    uniform = np.full(n_targets, 1.0 / n_targets)
    if not afd.sum() > 0:
        return uniform
    p = (1.0 - eps) * afd / afd.sum() + eps * uniform
    assert abs(p.sum() - 1.0) < 1e-9
    return p


class GazePrior:
    """Streaming gaze prior over a fixed goal set: fixations -> targets -> Mitra eq. 1.

    ``push(t, point, origin=None)`` feeds one gaze sample; ``prior(now)`` gives (G,) probabilities.

    * Fixations count once complete; with ``include_current=True`` (default) the fixation in
      progress counts too as soon as it lasts ``min_duration_s`` (its duration so far and its
      centroid so far), so a long first fixation informs the prior before the eye moves on.
    * Horizon: only fixations that ended within ``horizon_s`` seconds before ``now`` count (older
      ones are forgotten: intent changes, and a stream runs for hours).
    * Staleness: with no valid gaze sample in the last ``stale_after_s`` seconds (tracking lost,
      eyes closed, or no sample yet) the prior is uniform: an old gaze must not steer the robot.
    * ``eps`` is the uniform floor of ``afd_prior``. ``radius_m`` / ``max_angle_deg`` as for
      ``assign_targets`` (angle when the samples carry eye origins).
    * ``viewpoint`` (3,): the head position used as the eye origin of samples that carry none, so
      that fixations are found on gaze directions, robust to depth noise (module docstring).
    * ``average_frames`` (default 1, off): average each block of that many consecutive raw samples
      first, as ``downsample_average`` does (Mitra Sec. 4: 120 Hz -> 30 Hz with 4); the block
      enters the detector at its last frame's time. Raw 90-120 Hz 3D gaze points are noisy enough
      that their frame-to-frame speed alone can exceed an I-VT threshold.

    ``now`` should be at or after the last pushed sample; ``gaze_prior_at`` is the batch form.
    """

    def __init__(
        self,
        targets,
        *,
        method: str = "ivt",
        eps: float = 0.1,
        radius_m: float = 0.15,
        max_angle_deg: float = 10.0,
        horizon_s: float = 5.0,
        stale_after_s: float = 1.0,
        include_current: bool = True,
        average_frames: int = 1,
        viewpoint=None,
        **thresholds,
    ):
        targets = np.asarray(targets, dtype=float)
        if viewpoint is not None:
            viewpoint = np.array(viewpoint, dtype=float)
            if viewpoint.shape != (3,) or not np.all(np.isfinite(viewpoint)):
                raise ValueError(f"viewpoint must be a finite 3-vector, got {viewpoint!r}")
        self.viewpoint = viewpoint
        if targets.ndim != 2 or targets.shape[1] != 3 or len(targets) < 1 or not np.all(np.isfinite(targets)):
            raise ValueError(f"targets must be a finite (G, 3) array with G >= 1, got shape {targets.shape}")
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"eps must lie in [0, 1], got {eps!r}")
        if not (horizon_s > 0 and stale_after_s > 0):
            raise ValueError("horizon_s and stale_after_s must be positive")
        self.targets = targets
        self.eps = float(eps)
        self.radius_m = float(radius_m)
        self.max_angle_deg = float(max_angle_deg)
        self.horizon_s = float(horizon_s)
        self.stale_after_s = float(stale_after_s)
        self.include_current = bool(include_current)
        if int(average_frames) != average_frames or average_frames < 1:
            raise ValueError(f"average_frames must be a positive integer, got {average_frames!r}")
        self.average_frames = int(average_frames)
        self.detector = FixationDetector(method, **thresholds)
        self.reset()

    def reset(self) -> None:
        """Forget all gaze (a new person, or a new task)."""
        self.detector.reset()
        self._block: list[np.ndarray] = []  # raw rows [t, point, origin] awaiting averaging
        self._block_has_origin: bool | None = None
        self._last_raw_t: float | None = None
        self._ends = np.zeros(0)
        self._durations = np.zeros(0)
        self._target = np.zeros(0, dtype=int)

    def _assign(self, fixations: list[Fixation]) -> np.ndarray:
        centroids = np.array([f.centroid for f in fixations])
        origins = None if fixations[0].origin is None else np.array([f.origin for f in fixations])
        return assign_targets(
            centroids, self.targets, origins=origins, radius_m=self.radius_m, max_angle_deg=self.max_angle_deg
        )

    def push(self, t: float, point, origin=None) -> list[Fixation]:
        """Feed one gaze sample; returns the fixations it completed."""
        if origin is None and self.viewpoint is not None:
            origin = self.viewpoint
        if self.average_frames > 1:
            block = self._average(t, point, origin)
            if block is None:
                return []
            t, point, origin = block
        fixations = self.detector.push(t, point, origin)
        if fixations:
            keep = self._ends >= float(t) - self.horizon_s  # forget what can never count again
            self._ends = np.concatenate([self._ends[keep], [f.end for f in fixations]])
            self._durations = np.concatenate([self._durations[keep], [f.duration for f in fixations]])
            self._target = np.concatenate([self._target[keep], self._assign(fixations)])
        return fixations

    def _average(self, t, point, origin):
        """Collect raw samples; every ``average_frames`` of them, their block as (t, point, origin)."""
        t = float(t)
        point = np.asarray(point, dtype=float)
        if point.shape != (3,):
            raise ValueError(f"gaze point must have shape (3,), got {point.shape}")
        if not np.isfinite(t) or (self._last_raw_t is not None and t <= self._last_raw_t):
            raise ValueError(f"sample times must be finite and increase strictly: {t!r} after {self._last_raw_t!r}")
        has_origin = origin is not None
        if self._block_has_origin is not None and has_origin != self._block_has_origin:
            raise ValueError("gaze samples must all carry an eye origin or none do")
        if has_origin:
            origin = np.asarray(origin, dtype=float)
            if origin.shape != (3,):
                raise ValueError(f"eye origin must have shape (3,), got {origin.shape}")
        self._block_has_origin = has_origin
        self._last_raw_t = t
        self._block.append(np.concatenate([[t], point, origin if has_origin else []]))
        if len(self._block) < self.average_frames:
            return None
        rows = np.array(self._block)
        self._block = []
        # the batch function itself, so that streaming and batch average bit for bit
        block_t, block_mean = downsample_average(rows[:, 0], rows[:, 1:], self.average_frames)
        return block_t[0], block_mean[0, :3], block_mean[0, 3:] if has_origin else None

    def prior(self, now: float) -> np.ndarray:
        """p(g) at time ``now`` (G,), sums to one."""
        n_targets = len(self.targets)
        last = self.detector.last_valid_t
        if last is None or now - last > self.stale_after_s:
            return np.full(n_targets, 1.0 / n_targets)
        recent = self._ends >= now - self.horizon_s
        durations, index = self._durations[recent], self._target[recent]
        current = self.detector.current() if self.include_current else None
        if current is not None and current.end >= now - self.horizon_s:
            durations = np.append(durations, current.duration)
            index = np.append(index, self._assign([current]))
        return afd_prior(durations, index, n_targets, eps=self.eps)


def gaze_prior_at(times, gaze_t, gaze, targets, *, gaze_origin=None, **options) -> np.ndarray:
    """Gaze prior available at each of ``times`` (e.g. hand-sample times): (len(times), G).

    Row i uses only the gaze samples with ``gaze_t <= times[i]``: the value a ``GazePrior`` fed
    the gaze stream in time order gives for ``prior(times[i])`` once every sample up to that time
    is in, which is what the daemon computes live. ``options`` go to ``GazePrior``. ``times`` may
    come in any order; ``gaze_t`` must increase strictly.

    I-VT is computed in closed form over the arrays (``_ivt_prior_batch``: runs from vectorised
    velocities, per-run cumulative sums, per-query ranges), equal to the streaming accumulator up to
    rounding of sums; I-DT, whose window history is inherently sequential, replays the accumulator.
    """
    times = np.asarray(times, dtype=float)
    gaze_t = np.asarray(gaze_t, dtype=float)
    if times.ndim != 1 or gaze_t.ndim != 1:
        raise ValueError("times and gaze_t must be one-dimensional")
    if not np.all(np.isfinite(gaze_t)) or np.any(np.diff(gaze_t) <= 0):
        raise ValueError("gaze sample times must be finite and increase strictly")
    if not np.all(np.isfinite(times)):
        raise ValueError("query times must be finite")
    gaze = _as_points("gaze", gaze, len(gaze_t))
    origins = None if gaze_origin is None else _as_points("gaze_origin", gaze_origin, len(gaze_t))
    accumulator = GazePrior(targets, **options)  # validates every option
    if origins is None and accumulator.viewpoint is not None:  # as GazePrior.push does per sample
        origins = np.broadcast_to(accumulator.viewpoint, gaze.shape)
    if accumulator.average_frames > 1:  # blocks of raw frames, exactly as GazePrior.push forms them
        stacked = gaze if origins is None else np.hstack([gaze, origins])
        gaze_t, stacked = downsample_average(gaze_t, stacked, accumulator.average_frames)
        gaze, origins = stacked[:, :3], (None if origins is None else stacked[:, 3:])
        accumulator.average_frames = 1
    if accumulator.detector.method == "ivt":
        return _ivt_prior_batch(times, gaze_t, gaze, origins, accumulator)
    return _replay_prior(times, gaze_t, gaze, origins, accumulator)


def _replay_prior(times, gaze_t, gaze, origins, accumulator: GazePrior) -> np.ndarray:
    """The streaming accumulator over the gaze stream, asked at each query time in time order."""
    out = np.empty((len(times), len(accumulator.targets)))
    order = np.argsort(times, kind="stable")
    available = np.searchsorted(gaze_t, times[order], side="right")  # samples with t <= query
    pushed = 0
    for query, n_available in zip(order, available):
        for j in range(pushed, n_available):  # each gaze sample is pushed once, in time order
            accumulator.push(gaze_t[j], gaze[j], None if origins is None else origins[j])
        pushed = max(pushed, n_available)
        out[query] = accumulator.prior(times[query])
    return out


def _ivt_prior_batch(times, gaze_t, gaze, origins, accumulator: GazePrior) -> np.ndarray:
    """I-VT gaze prior at every query, vectorised; the same rules as the streaming path.

    Valid samples k-1, k belong to one run unless t_k - t_{k-1} > max_gap or their velocity
    reaches the threshold (``FixationDetector``). At query time tau with m valid samples so far,
    the run holding valid sample m-1 is the one in progress (truncated at m-1); earlier runs of at
    least ``min_duration_s`` are the completed fixations, those ending at or after tau - horizon
    count; the run in progress counts if ``include_current`` or if the stream already closed it
    (a later sample, invalid, more than max_gap after it). Then Mitra eq. 1 with the floor.
    """
    detector = accumulator.detector
    n_targets = len(accumulator.targets)
    uniform = np.full(n_targets, 1.0 / n_targets)
    out = np.tile(uniform, (len(times), 1))
    valid = np.all(np.isfinite(gaze), axis=1)
    if origins is not None:
        valid &= np.all(np.isfinite(origins), axis=1)
        if np.any(np.linalg.norm(gaze - origins, axis=1)[valid] == 0.0):
            raise ValueError("gaze point coincides with the eye origin: no gaze direction")
    tv, pv = gaze_t[valid], gaze[valid]
    ov = origins[valid] if origins is not None else None
    m_valid = len(tv)
    if m_valid == 0:
        return out
    # run boundaries between consecutive valid samples
    dt = np.diff(tv)
    if ov is not None:
        dirs = _unit(pv - ov)
        velocity = _angle_deg(dirs[:-1], dirs[1:]) / dt
        threshold = detector.velocity_threshold_deg_s
    else:
        velocity = np.linalg.norm(np.diff(pv, axis=0), axis=1) / dt
        threshold = detector.speed_threshold_m_s
    starts = np.concatenate([[True], (dt > detector.max_gap_s) | (velocity >= threshold)])
    run_of = np.cumsum(starts) - 1  # run index of each valid sample
    run_start = np.flatnonzero(starts)  # first valid index of each run
    run_last = np.append(run_start[1:] - 1, m_valid - 1)
    zero = np.zeros((1, 3))
    point_sum = np.concatenate([zero, np.cumsum(pv, axis=0)])  # point_sum[k] = sum of pv[:k]
    origin_sum = np.concatenate([zero, np.cumsum(ov, axis=0)]) if ov is not None else None

    def stats(first: np.ndarray, last: np.ndarray):
        """Duration, centroid and mean origin of valid samples first..last (inclusive)."""
        count = (last - first + 1)[:, None]
        centroid = (point_sum[last + 1] - point_sum[first]) / count
        origin = (origin_sum[last + 1] - origin_sum[first]) / count if origin_sum is not None else None
        return tv[last] - tv[first], centroid, origin

    def assign(centroid, origin):
        return assign_targets(centroid, accumulator.targets, origins=origin,
                              radius_m=accumulator.radius_m, max_angle_deg=accumulator.max_angle_deg)

    min_duration = detector.min_duration_s - _DURATION_TOL_S
    run_duration, run_centroid, run_origin = stats(run_start, run_last)
    is_fixation = run_duration >= min_duration
    fixation_runs = np.flatnonzero(is_fixation)
    fixation_end = tv[run_last[fixation_runs]]
    fixation_target = assign(run_centroid[fixation_runs], None if run_origin is None else run_origin[fixation_runs])
    one_hot = (fixation_target[:, None] == np.arange(n_targets)) & (fixation_target[:, None] >= 0)
    zero_row = np.zeros((1, n_targets))
    duration_cum = np.concatenate([zero_row, np.cumsum(one_hot * run_duration[fixation_runs, None], axis=0)])
    count_cum = np.concatenate([zero_row, np.cumsum(one_hot, axis=0)])

    # per query: valid samples so far, staleness, the run in progress
    m = np.searchsorted(tv, times, side="right")
    live = m > 0
    last = np.maximum(m - 1, 0)
    live &= times - tv[last] <= accumulator.stale_after_s
    q = np.flatnonzero(live)
    if len(q) == 0:
        return out
    tau, last = times[q], last[q]
    current_run = run_of[last]
    # completed fixations: runs before the current one, ending within the horizon
    hi = np.searchsorted(fixation_runs, current_run, side="left")
    lo = np.minimum(np.searchsorted(fixation_end, tau - accumulator.horizon_s, side="left"), hi)
    total = duration_cum[hi] - duration_cum[lo]
    count = count_cum[hi] - count_cum[lo]
    # the run in progress, truncated at the last valid sample so far
    current_duration, current_centroid, current_origin = stats(run_start[current_run], last)
    if accumulator.include_current:
        counted = np.ones(len(q), dtype=bool)
    else:  # closed by a later (invalid) sample more than max_gap after it, all samples <= tau
        latest_any = gaze_t[np.searchsorted(gaze_t, tau, side="right") - 1]
        counted = latest_any - tv[last] > detector.max_gap_s
    counted &= (current_duration >= min_duration) & (tv[last] >= tau - accumulator.horizon_s)
    current_target = assign(current_centroid, current_origin)
    counted &= current_target >= 0
    rows = np.flatnonzero(counted)
    total[rows, current_target[rows]] += current_duration[rows]
    count[rows, current_target[rows]] += 1
    # Mitra eq. 1: AFD_g = total duration on g / number of fixations on g; p = AFD / sum AFD, floored
    afd = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    afd_sum = afd.sum(axis=1, keepdims=True)
    informed = afd_sum[:, 0] > 0
    eps = accumulator.eps
    prior = np.tile(uniform, (len(q), 1))
    prior[informed] = (1.0 - eps) * afd[informed] / afd_sum[informed] + eps * uniform
    assert np.allclose(prior.sum(axis=1), 1.0)
    out[q] = prior
    return out
