"""The learnt reach shape as served: its moments, the quadrature nodes they make, and one reach's
posterior evidence sample by sample.

``intentd.tools.reach_shape_predictor`` learns the moments (its docstring has the recipe); this
module is what a model file stores of them and what scores a reach with them, offline and live
alike. Each goal's evidence is the reach model's prefix log-likelihood
(:mod:`intentd.daemon.model.reach_shape`, the equation in its docstring) tempered by ``beta``:

    e_i(g) = log p(x_0:k(i) | g) / beta,     p(x_0:k | g) = sum_j w_j N(x_0:k; m_gj, Sigma_gj)

over the thinned samples ``0..k(i)`` kept up to sample ``i`` (a sample is kept when it is at
least ``sample_period`` after the last kept one: causal), started at the reach's first sample,
with the nodes ``j`` over the duration (log-spaced over ``duration_range``, equal weights), the
bump warp (``warps``) and the curvature's sign. The posterior is ``softmax(e_i + log prior)``
(Mitra eq. 2).

Pure: numpy only, no I/O; a model dict is validated field by field and nothing in it is executed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from intentd.daemon.model import reach_shape
from intentd.daemon.model.reach_shape import HabitNodes, PrefixStream, TrialSpreads

__all__ = ["LOG_DURATION_STEP", "MOTOR_SMOOTH_PERIODS", "THETA_NAMES", "WARPS", "ReachShapeModel",
           "ReachShapeScorer", "habit_model", "thinned_indices"]

WARPS = (0.8, 1.0, 1.25)
#: The spacing of the log-duration nodes (a twentieth of e, about 5% in duration).
LOG_DURATION_STEP = 0.05
#: The motor noise's smoothing in sample periods: fixed, not learnt (it trades off against the
#: gain); its covariance is computed on a grid of a third of the period.
MOTOR_SMOOTH_PERIODS = 1.0
#: Names of the learnt moments, in the order of ``theta``; all but the lift's mean are logarithms.
THETA_NAMES = ("log_aim_sd", "log_curvature_sd", "lift", "log_lift_sd", "log_motor_gain", "log_jitter", "curvature",
               "aim_short", "aim_sideways", "aim_above")
#: Clock jitter tolerated when thinning (s): a sample this much early still counts as a period on.
THIN_SLACK_S = 1e-6


def habit_model(theta: np.ndarray, duration_range: tuple[float, float], sample_period: float,
                warps: tuple[float, ...] = WARPS, log_duration_step: float = LOG_DURATION_STEP
                ) -> tuple[HabitNodes, TrialSpreads]:
    """The nodes and the trial's spreads that the moments ``theta`` (:data:`THETA_NAMES`) make:
    durations every ``log_duration_step`` in log over ``duration_range``, times ``warps``, times
    the curvature's two signs, equal weights; the start's spread is the tracker's jitter (the
    start is the first sample), the motor noise smoothed over :data:`MOTOR_SMOOTH_PERIODS`
    periods on a grid of a third of one."""
    aim_sd, curvature_sd, lift, lift_sd, motor_gain, jitter = (
        math.exp(theta[0]), math.exp(theta[1]), theta[2], math.exp(theta[3]), math.exp(theta[4]), math.exp(theta[5]))
    curvature = abs(theta[6])
    lo, hi = duration_range
    log_durations = np.arange(math.log(lo), math.log(hi) + 1e-9, log_duration_step)
    d, w, c = (a.ravel() for a in np.meshgrid(log_durations, np.asarray(warps), np.array([1.0, -1.0]), indexing="ij"))
    j = len(d)
    nodes = HabitNodes(np.full(j, -math.log(j)), np.exp(d), w, c * curvature, np.full(j, curvature_sd**2),
                       np.full(j, lift), np.full(j, lift_sd**2), np.full(j, motor_gain**2), np.full(j, jitter**2))
    return nodes, TrialSpreads(jitter, aim_sd, aim_sd, MOTOR_SMOOTH_PERIODS * sample_period, sample_period / 3.0,
                               (float(theta[7]), float(theta[8]), float(theta[9])))


def thinned_indices(t: np.ndarray, period_s: float) -> np.ndarray:
    """Indices of the samples kept at most every ``period_s``: the first, then each sample at least
    ``period_s`` after the last kept one (less :data:`THIN_SLACK_S` for clock jitter). Causal:
    whether sample i is kept depends on samples 0..i alone."""
    period = period_s - THIN_SLACK_S
    kept = [0]
    for i in range(1, len(t)):
        if t[i] - t[kept[-1]] >= period:
            kept.append(i)
    return np.asarray(kept)


@dataclass(frozen=True)
class ReachShapeModel:
    """What a model file stores of a learnt reach shape. ``theta`` (10,) the moments
    (:data:`THETA_NAMES`), ``up`` (3,) the unit up of the reach frames, ``duration_range`` (s)
    the nodes' durations, ``sample_period`` (s) the thinning, ``temperature`` the evidence's
    ``beta``; ``prune_nats`` the stream's pruning (:class:`~.reach_shape.PrefixStream`)."""

    theta: tuple[float, ...]
    up: tuple[float, float, float]
    duration_range: tuple[float, float]
    sample_period: float
    temperature: float
    warps: tuple[float, ...] = WARPS
    log_duration_step: float = LOG_DURATION_STEP
    prune_nats: float | None = reach_shape.PRUNE_NATS

    def __post_init__(self):
        def finite(name: str, values, size: int | None = None) -> None:
            values = np.asarray(values, dtype=float)
            if values.ndim != 1 or (size is not None and len(values) != size) or not np.all(np.isfinite(values)):
                raise ValueError(f"reach_shape.{name}: expected {size or 'some'} finite numbers, found {values.tolist()}")

        finite("theta", self.theta, len(THETA_NAMES))
        finite("up", self.up, 3)
        if abs(float(np.linalg.norm(self.up)) - 1.0) > 1e-9:
            raise ValueError("reach_shape.up: expected a unit vector")
        finite("duration_range", self.duration_range, 2)
        lo, hi = self.duration_range
        if not 0 < lo <= hi:
            raise ValueError(f"reach_shape.duration_range: expected 0 < shortest <= longest, found {lo}, {hi}")
        finite("warps", self.warps)
        for name in ("sample_period", "temperature", "log_duration_step"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"reach_shape.{name}: expected a finite number > 0, found {value!r}")
        if not all(w > 0 for w in self.warps):
            raise ValueError("reach_shape.warps: expected positive warps")
        if math.log(hi / lo) / self.log_duration_step > 10_000:
            raise ValueError("reach_shape: more than 10000 durations (duration_range over log_duration_step)")
        if self.prune_nats is not None and not (math.isfinite(self.prune_nats) and self.prune_nats > 0):
            raise ValueError(f"reach_shape.prune_nats: expected a finite number > 0 or null, found {self.prune_nats!r}")

    def habit(self) -> tuple[HabitNodes, TrialSpreads]:
        return habit_model(np.asarray(self.theta, dtype=float), self.duration_range, self.sample_period, self.warps,
                           self.log_duration_step)

    def new_scorer(self, goal_positions: np.ndarray) -> "ReachShapeScorer":
        return ReachShapeScorer(self, goal_positions)

    def to_dict(self) -> dict:
        return {"theta": [float(v) for v in self.theta], "up": [float(v) for v in self.up],
                "duration_range": [float(v) for v in self.duration_range], "sample_period": float(self.sample_period),
                "temperature": float(self.temperature), "warps": [float(v) for v in self.warps],
                "log_duration_step": float(self.log_duration_step),
                "prune_nats": None if self.prune_nats is None else float(self.prune_nats)}

    @classmethod
    def from_dict(cls, d: dict) -> "ReachShapeModel":
        if not isinstance(d, dict):
            raise ValueError(f"reach_shape: expected an object, found {type(d).__name__}")
        missing = [k for k in ("theta", "up", "duration_range", "sample_period", "temperature") if k not in d]
        if missing:
            raise ValueError(f"reach_shape: missing {', '.join(missing)}")
        prune = d.get("prune_nats", reach_shape.PRUNE_NATS)

        def number(name: str, value):
            if type(value) not in (int, float):
                raise ValueError(f"reach_shape.{name}: expected a number, found {value!r}")
            return float(value)

        def numbers(name: str, value) -> tuple[float, ...]:
            if not isinstance(value, list):
                raise ValueError(f"reach_shape.{name}: expected a list of numbers, found {type(value).__name__}")
            return tuple(number(name, v) for v in value)

        return cls(numbers("theta", d["theta"]), numbers("up", d["up"]), numbers("duration_range", d["duration_range"]),
                   number("sample_period", d["sample_period"]), number("temperature", d["temperature"]),
                   numbers("warps", d.get("warps", list(WARPS))),
                   number("log_duration_step", d.get("log_duration_step", LOG_DURATION_STEP)),
                   None if prune is None else number("prune_nats", prune))


class ReachShapeScorer:
    """One reach's tempered evidence ``e_i`` (module docstring) over a goal set, sample by sample:
    ``push(t, x)`` returns the (G,) evidence after that sample (the last kept sample's when it is
    thinned away). :meth:`reset` starts the next reach (at its next sample)."""

    def __init__(self, model: ReachShapeModel, goal_positions: np.ndarray):
        self.model = model
        self.nodes, self.spreads = model.habit()
        self.up = np.asarray(model.up, dtype=float)
        self.goals = np.asarray(goal_positions, dtype=float).reshape(-1, 3)
        # the stream grows by doubling: small at first, while every pair is still scored
        self.capacity = 2
        self.reset()

    def reset(self, goal_positions: np.ndarray | None = None) -> None:
        if goal_positions is not None:
            self.goals = np.asarray(goal_positions, dtype=float).reshape(-1, 3)
        self.stream: PrefixStream | None = None
        self.t0 = self.t_kept = 0.0
        self.evidence = np.zeros(len(self.goals))

    def push(self, t: float, x) -> np.ndarray:
        t = float(t)
        if self.stream is None:
            x0 = np.asarray(x[0:3], dtype=float)
            self.stream = PrefixStream(self.nodes, self.spreads, self.up, x0, self.goals, capacity=self.capacity,
                                       prune_nats=self.model.prune_nats)
            self.t0 = self.t_kept = t
        elif t - self.t_kept >= self.model.sample_period - THIN_SLACK_S:
            self.t_kept = t
        else:
            return self.evidence
        self.evidence = self.stream.push(t - self.t0, np.asarray(x[0:3], dtype=float)) / self.model.temperature
        return self.evidence

    @property
    def pairs(self) -> int:
        """(goal, node) pairs the stream still scores (0 before a reach's first sample)."""
        return 0 if self.stream is None else self.stream.pairs

    def rows(self, t: np.ndarray, hand: np.ndarray) -> np.ndarray:
        """(T, G): the evidence after every sample of a whole reach (``predict_proba``'s path)."""
        self.reset()
        return np.array([self.push(ti, xi).copy() for ti, xi in zip(t, hand)]).reshape(len(t), len(self.goals))
