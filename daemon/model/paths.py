"""The forecast's mean path to each goal, and the time it is given.

Two kinds of path (``ForecastPath.kind``), both from the newest grid state ``x = [p, v, a, 1]``
to each goal's expected end point ``x_g`` (``GoalPosterior.goal_targets``), weighed by the
posterior into the mixture:

- ``closed_loop`` (the model's own): the soft-LQR closed loop ``z <- (A - B K_k) z`` down the
  time-to-go of the goal's most probable horizon hypothesis; once that hypothesis' time is up,
  under the stationary tail (``Evidence.tail``), the DARE policy's closed loop, as the evidence
  scores those steps.
- ``minimum_jerk`` (our extension): the quintic from ``(p, v, a)`` to ``(x_g, 0, 0)`` in the
  remaining time ``T_r`` (Flash & Hogan 1985, the path of least squared jerk),

      p(t) = c0 + c1 t + c2 t^2 + c3 t^3 + c4 t^4 + c5 t^5,   c0 = p, c1 = v, c2 = a / 2,

  ``c3..c5`` solving the end conditions at ``T_r``, held at ``x_g`` after it. ``T_r`` comes from the
  training people's durations, not from the within-reach evidence: the median length given the
  ``n`` states seen, ``T | T >= n`` under the horizon's duration model ``log T ~ N(a + b log D,
  sigma^2)`` (D the reach's first position to the goal; the time-scale hypotheses are not used:
  mid-reach their evidence favours the fast scale on people of the training population's own
  tempo, README "The hand-path forecast"), or under the lengths' prior without one, less
  the ``n`` states seen (``remaining_states``). The covariance is the closed loop's at that
  time-to-go, calibrated like the other's (``daemon.model.spread``).

Why two: the closed loop's time-to-go is the hypothesis that best explains the hand's motion so
far, and on people it is systematically short mid-reach (a hand still decelerating reads as a
reach about to end), so its paths arrive early and stop; the quintic, timed by the durations, is
the better path on held-out people of the synthetic handover and JoV. Training chooses between
them on its validation person (``tools.train``); a model file without the field is served with
the closed loop, as it was trained.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

PATH_KINDS = ("closed_loop", "minimum_jerk")


@dataclass(frozen=True)
class ForecastPath:
    """Which mean path the forecast serves (module docstring)."""

    kind: str = "closed_loop"

    def __post_init__(self):
        if self.kind not in PATH_KINDS:
            raise ValueError(f"forecast path must be one of {PATH_KINDS}, got {self.kind!r}")

    def check_horizon(self, mode: str) -> None:
        """A minimum-jerk path needs a reach duration: not with the horizon-free ``stationary`` mode."""
        if self.kind == "minimum_jerk" and mode == "stationary":
            raise ValueError("a minimum_jerk forecast path needs horizon lengths (mode 'known' or 'hypotheses')")

    def to_dict(self) -> dict:
        return {"kind": self.kind}

    @classmethod
    def from_dict(cls, d: dict | None) -> "ForecastPath":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ValueError("forecast_path must be a table with a 'kind'")
        return cls(kind=str(d.get("kind", "closed_loop")))


# the end conditions' residuals [h; T dv; T^2 da] -> c_k T^k for k = 3, 4, 5 (minimum_jerk)
_END_CONDITIONS = np.array([[20.0, -8.0, 1.0], [-30.0, 14.0, -2.0], [12.0, -6.0, 1.0]]) / 2.0


def minimum_jerk(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, targets: np.ndarray, T: np.ndarray,
                 taus: np.ndarray) -> np.ndarray:
    """Positions (G, J, 3), C-contiguous, at times ``taus`` (J,) of the quintic from ``(p0, v0, a0)``
    (3,) each to ``(targets[g], 0, 0)`` (G, 3) in time ``T[g] > 0`` (G,), held at the target after it.

    With ``h = x_g - (c0 + c1 T + c2 T^2)``, ``dv = -(c1 + 2 c2 T)`` and ``da = -2 c2`` the end
    conditions' residuals, the solution of ``[T^3 T^4 T^5; 3T^2 4T^3 5T^4; 6T 12T^2 20T^3] c = [h; dv; da]``
    is ``c3 = (20 h - 8 T dv + T^2 da) / (2 T^3)``, ``c4 = (-30 h + 14 T dv - 2 T^2 da) / (2 T^4)``,
    ``c5 = (12 h - 6 T dv + T^2 da) / (2 T^5)``. In the goal's normalised time ``u = tau / T`` the
    path is ``p(u) = p0 + sum_{k=1..5} C_k u^k`` with ``C_k = c_k T^k`` (``C1 = v0 T``, ``C2 = a0 T^2 / 2``),
    and ``p(1) = x_g`` by the end conditions, so the hold after ``T`` is ``u`` clipped at 1: no mask.
    The cost is one (G, J, 5) x (G, 5, 3) batched product after a few (G, 3) operations."""
    p0, v0, a0 = (np.asarray(x, dtype=float) for x in (p0, v0, a0))
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    G = len(targets)
    T = np.broadcast_to(np.asarray(T, dtype=float), (G,))[:, None]  # (G, 1)
    if not np.all(T > 0):
        raise ValueError("minimum-jerk times must be positive")
    taus = np.asarray(taus, dtype=float)
    vT = v0 * T  # (G, 3): C1
    aT2 = a0 * (T * T)  # 2 C2
    C = np.empty((5, G, 3))
    C[0] = vT
    C[1] = 0.5 * aT2
    residuals = np.stack([targets - p0 - vT - 0.5 * aT2, -(vT + aT2), -aT2])  # h, T dv, T^2 da: (3, G, 3)
    C[2:] = (_END_CONDITIONS @ residuals.reshape(3, G * 3)).reshape(3, G, 3)
    u = np.minimum(taus[None, :] / T, 1.0)  # (G, J)
    powers = np.empty(u.shape + (5,))  # u, u^2, ..., u^5
    powers[..., 0] = u
    for k in range(1, 5):
        np.multiply(powers[..., k - 1], u, out=powers[..., k])
    path = np.matmul(powers, C.transpose(1, 0, 2))  # (G, J, 3), a new array
    path += p0
    return path


def remaining_states(lengths: np.ndarray, log_prior: np.ndarray | None, duration_model, distances: np.ndarray,
                     seen: int) -> np.ndarray:
    """Per goal, the median number of states still to come (G,) given ``seen`` states of the reach
    so far (at least 1): under the duration model ``(a, b, sigma)`` (log T ~ N(a + b log D,
    sigma^2), D = ``distances``), the median of ``T | T >= seen``,
    ``exp(mu + sigma Phi^-1(1 - S / 2))`` with ``S = 1 - Phi((log seen - mu) / sigma)``; without
    one, the median of the lengths' prior (``lengths``, ``log_prior``) among lengths above
    ``seen``, or the longest length when the reach has outlasted them all. Less ``seen``."""
    distances = np.asarray(distances, dtype=float)
    if duration_model is not None:
        a, b, sigma = duration_model
        mu = a + b * np.log(np.maximum(distances, 1e-3))
        survive = 1.0 - ndtr((np.log(max(seen, 1)) - mu) / sigma)
        total = np.exp(mu + sigma * ndtri(np.clip(1.0 - 0.5 * survive, 1e-12, 1.0 - 1e-12)))
    else:
        order = np.argsort(lengths)
        lengths = np.asarray(lengths, dtype=float)[order]
        log_prior = np.asarray(log_prior, dtype=float)[order]
        w = np.exp(log_prior - np.max(log_prior))
        w = np.where(lengths > seen, w, 0.0)
        if w.sum() == 0:
            total = np.full(len(distances), lengths.max())
        else:
            cdf = np.cumsum(w) / w.sum()
            total = np.full(len(distances), lengths[np.searchsorted(cdf, 0.5)])
    return np.maximum(np.rint(total - seen).astype(int), 1)
