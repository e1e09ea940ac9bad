"""From tracked hand positions to model states on the model's time grid.

One causal pipeline serves the daemon (sample by sample) and the offline tools (which simply push an
episode's samples through it), so a live prediction equals the offline one:

1. **Resample** onto the grid ``t_k = t_0 + k dt`` (``t_0`` = the first sample of the reach) by linear
   interpolation between consecutive samples; a grid point is due once a sample at or after it has
   arrived. Trackers deliver jittered, occasionally dropped samples; the model needs a fixed ``dt``.
2. **Smooth** with a One Euro filter (Casiez, Roussel & Vogel 2012; the filter MediaPipe uses for its
   landmarks): an exponential low-pass whose cutoff rises with speed, ``f_c = min_cutoff + beta |v|``,
   so the hand at rest is steady (jitter removed) and a fast reach lags little. Differencing raw
   tracker positions twice makes the acceleration pure noise. ``filter = "none"`` turns it off.
3. **Differentiate** (the project's inverse-LQR conventions): ``v_k = (p_k - p_{k-1}) / dt``,
   ``a_k = (v_k - v_{k-1}) / dt``, with ``v_0 = a_0 = 0`` (a reach starts from rest), and the state
   ``x_k = [p_k, v_k, a_k, 1]``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from intentd.daemon.model.lqr import N_STATE


@dataclass(frozen=True)
class Smoothing:
    """Settings of step 2. Units: cutoffs in Hz, ``beta`` in Hz per (m/s)."""

    filter: str = "one-euro"  # "one-euro" | "none"
    min_cutoff_hz: float = 3.0
    beta: float = 6.0
    d_cutoff_hz: float = 5.0

    def __post_init__(self):
        if self.filter not in ("one-euro", "none"):
            raise ValueError(f"smoothing filter must be 'one-euro' or 'none', got {self.filter!r}")
        for name in ("min_cutoff_hz", "d_cutoff_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"smoothing {name} must be positive")
        if not self.beta >= 0:
            raise ValueError("smoothing beta must be >= 0")

    @classmethod
    def from_dict(cls, d: dict | None) -> "Smoothing":
        if not d:
            return cls()
        allowed = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - allowed
        if unknown:
            raise ValueError(f"unknown smoothing settings: {sorted(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


NO_SMOOTHING = Smoothing(filter="none")


def _alpha(cutoff_hz: float, dt: float) -> float:
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt)


Vec3 = tuple[float, float, float]


def _as_vec3(p) -> Vec3:
    """A point as three Python floats (the daemon passes tuples already; tools pass array rows)."""
    if type(p) is tuple and len(p) == 3:
        return p
    return tuple(np.asarray(p, dtype=float).reshape(3).tolist())


# Steps 1-3 run once per hand sample on 3-vectors: scalar float arithmetic, where numpy would
# spend a microsecond of call overhead on each of some twenty tiny operations.


class OneEuroFilter:
    """Causal One Euro filter on 3D points sampled every ``dt`` (shared cutoff from the speed)."""

    def __init__(self, settings: Smoothing, dt: float):
        self.settings = settings
        self.dt = dt
        self._alpha_d = _alpha(settings.d_cutoff_hz, dt)
        self.reset()

    def reset(self) -> None:
        self._x: Vec3 | None = None
        self._dx: Vec3 = (0.0, 0.0, 0.0)

    def step(self, p: Vec3) -> Vec3:
        """``dx = (p - x) / dt`` low-passed at ``d_cutoff``; ``x <- a p + (1 - a) x`` with the
        cutoff ``min_cutoff + beta |dx|`` (Casiez et al. 2012)."""
        if self._x is None:
            self._x = p
            return p
        s, dt, ad = self.settings, self.dt, self._alpha_d
        x0, x1, x2 = self._x
        p0, p1, p2 = p
        e0, e1, e2 = self._dx
        e0 = ad * ((p0 - x0) / dt) + (1.0 - ad) * e0
        e1 = ad * ((p1 - x1) / dt) + (1.0 - ad) * e1
        e2 = ad * ((p2 - x2) / dt) + (1.0 - ad) * e2
        self._dx = (e0, e1, e2)
        a = _alpha(s.min_cutoff_hz + s.beta * math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), dt)
        b = 1.0 - a
        self._x = x = (a * p0 + b * x0, a * p1 + b * x1, a * p2 + b * x2)
        return x


class HandTrack:
    """Steps 1-3 for one person's hand, one sample at a time.

    ``push(t, p)`` returns the grid states that became due, as a list of ``(t_k, x_k)``; the first
    sample after ``reset()`` starts the grid (and the reach) at its own time.
    """

    def __init__(self, dt: float, smoothing: Smoothing = Smoothing()):
        if not dt > 0:
            raise ValueError("dt must be positive")
        self.dt = float(dt)
        self.smoothing = smoothing
        self._filter = OneEuroFilter(smoothing, self.dt) if smoothing.filter == "one-euro" else None
        self.reset()

    def reset(self) -> None:
        self._t0 = None
        self._k = 0  # next grid index due
        self._last_t = None
        self._last_p: Vec3 | None = None
        self._p_prev: Vec3 | None = None
        self._v_prev: Vec3 = (0.0, 0.0, 0.0)
        if self._filter is not None:
            self._filter.reset()

    @property
    def started(self) -> bool:
        return self._t0 is not None

    @property
    def steps(self) -> int:
        """Grid states emitted since the reach started."""
        return self._k

    @property
    def last_time(self) -> float | None:
        return self._last_t

    def _state(self, p_raw: Vec3) -> np.ndarray:
        """``x_k = [p_k, v_k, a_k, 1]`` with ``v_k = (p_k - p_{k-1}) / dt``, ``a_k = (v_k - v_{k-1}) / dt``
        and ``v_0 = a_0 = 0``."""
        p = self._filter.step(p_raw) if self._filter is not None else p_raw
        if self._p_prev is None:
            v = a = (0.0, 0.0, 0.0)
        else:
            dt = self.dt
            q, w = self._p_prev, self._v_prev
            v = ((p[0] - q[0]) / dt, (p[1] - q[1]) / dt, (p[2] - q[2]) / dt)
            a = ((v[0] - w[0]) / dt, (v[1] - w[1]) / dt, (v[2] - w[2]) / dt)
        self._p_prev = p
        self._v_prev = v
        return np.array((*p, *v, *a, 1.0))

    def push(self, t: float, p) -> list[tuple[float, np.ndarray]]:
        """Add a sample; samples must come in increasing time (the caller drops the others)."""
        p = _as_vec3(p)
        out: list[tuple[float, np.ndarray]] = []
        if self._t0 is None:
            self._t0 = float(t)
            self._last_t, self._last_p = float(t), p
            self._k = 1
            out.append((self._t0, self._state(p)))
            return out
        if not t > self._last_t:
            raise ValueError(f"sample time {t} is not after the previous one {self._last_t}")
        t_prev, (q0, q1, q2) = self._last_t, self._last_p
        p0, p1, p2 = p
        span = t - t_prev
        while True:
            tk = self._t0 + self._k * self.dt
            if tk > t:
                break
            w = (tk - t_prev) / span
            out.append((tk, self._state((q0 + w * (p0 - q0), q1 + w * (p1 - q1), q2 + w * (p2 - q2)))))
            self._k += 1
        self._last_t, self._last_p = float(t), p
        return out


def track_episode(t: np.ndarray, hand: np.ndarray, dt: float, smoothing: Smoothing = Smoothing()):
    """Run an episode through ``HandTrack``.

    Returns ``(grid_t (K,), states (K, 10), due (T,))`` where ``due[i]`` is the number of grid states
    available once hand sample ``i`` has arrived (so the posterior answering sample i has seen
    ``states[:due[i]]``).
    """
    track = HandTrack(dt, smoothing)
    times: list[float] = []
    states: list[np.ndarray] = []
    due = np.empty(len(t), dtype=int)
    for i in range(len(t)):
        for tk, x in track.push(float(t[i]), hand[i]):
            times.append(tk)
            states.append(x)
        due[i] = len(states)
    return np.asarray(times), np.asarray(states).reshape(-1, N_STATE), due


def states_from_positions(p: np.ndarray, dt: float) -> np.ndarray:
    """States of positions already on the grid, no smoothing (step 3 alone), vectorised: (K,3) -> (K,10)."""
    p = np.asarray(p, dtype=float)
    v = np.zeros_like(p)
    v[1:] = np.diff(p, axis=0) / dt
    a = np.zeros_like(p)
    a[1:] = np.diff(v, axis=0) / dt
    return np.concatenate([p, v, a, np.ones((len(p), 1))], axis=1)
