"""A goal predictor from the shape of the whole reach: a minimum-jerk Gaussian process per goal,
its population moments learnt from training people, the duration not learnt at all.

Each goal's likelihood of the prefix ``x_0:i`` is the reach model of
``intentd.daemon.model.reach_shape`` (the equation is in its docstring), started at the reach's
first sample:

    p(x_0:i | g) = sum_j w_j N(x_0:i; m_gj, Sigma_gj)

over nodes ``j`` of the duration ``T`` (log-spaced, equal weights: a flat prior on log T from half
the shortest training reach to twice the longest, so a person twice as fast or twice as slow as
anyone in training is inside it), the bump warp ``w`` (``WARPS``) and the curvature's sign. What
is learnt (:meth:`ReachShapePredictor.fit`) are up to ten population moments (``THETA_NAMES`` of
``intentd.daemon.model.reach_shape_model``, which stores and serves them):
the aim's spread and, when asked for, its mean offset from the goal (where the hand stops
relative to a goal's point: short of it, beside it, above it), the curvature's magnitude and spread, the
lift's mean and spread, the motor-noise gain and the tracker's jitter (also the start's spread
around the first sample), by maximum marginal
likelihood of whole training reaches under their own goal (Nelder-Mead on their logarithms,
``fit_evaluations`` evaluations on ``fit_reaches`` reaches), and one temperature ``beta`` on the
log-likelihood (``log p / beta``), by log loss at 20-80% of the reach. Given validation people,
the fit stops early on them: every ``check_every`` evaluations the best moments so far are scored
on their reaches at the temperature best for them, and the best-scoring moments and temperature
are kept (how long to fit, chosen on held-out people). Without validation people, the temperature comes from the training reaches. The aim's
offset (``aim_offset=True``) is off by default: it is where one person's hand stops, and on the
JoV participants it transferred worse than none. The posterior is the normalised product with the prior
(Mitra eq. 2), in log space.

The frame's up is the normal of the plane through the training goals (their least-variance
direction), turned the way the training reaches rise mid-reach on average (the lift's sign is
learnt, but the fit's path depends on it, and this way a rotated recording learns the same
model). Samples are
thinned causally to at most one per period (a sample is kept when it is at least a period
after the last kept one; a row between kept samples repeats the last kept one), both because the
jitter is modelled as white and for cost, ``O(J n^2)`` per goal and reach; the period is the
median training reach's duration over ``samples_per_reach``, so a slow task is thinned more, and
the motor noise's smoothing is one period.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.optimize import minimize, minimize_scalar
from scipy.special import log_softmax

from intentd.daemon.model import reach_shape
from intentd.daemon.model.reach_shape import HabitNodes, TrialSpreads
from intentd.daemon.model.reach_shape_model import (LOG_DURATION_STEP, WARPS, ReachShapeModel, habit_model,
                                                    thinned_indices)
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools.baselines import fuse_prior
from intentd.tools.metrics import fraction_rows

TEMPER_FRACTIONS = np.array([0.2, 0.4, 0.6, 0.8])


class ReachShapePredictor:
    """scikit-learn's estimator contract: ``fit(episodes, dataset)``, learnt attributes end in
    ``_``, ``predict_proba(episode, goals, *, prior=None)`` the (T, G) causal posterior."""

    kind = "reach_shape"

    def __init__(self, samples_per_reach: float = 30.0, fit_reaches: int = 20, fit_evaluations: int = 300,
                 log_duration_step: float = LOG_DURATION_STEP, warps: tuple[float, ...] = WARPS,
                 aim_offset: bool = False, temper: bool = True, valid_reaches: int = 10, check_every: int = 30,
                 seed: int = 0, progress=None):
        self.samples_per_reach = samples_per_reach
        self.fit_reaches = fit_reaches
        self.fit_evaluations = fit_evaluations
        self.log_duration_step = log_duration_step
        self.warps = tuple(warps)
        self.aim_offset = aim_offset
        self.temper = temper
        self.valid_reaches = valid_reaches
        self.check_every = check_every
        self.seed = seed
        self.progress = progress

    # ------------------------------------------------------------------------------------ fit

    def fit(self, episodes: list[Episode], dataset: Dataset,
            valid_episodes: list[Episode] | None = None) -> "ReachShapePredictor":
        """Learn the moments on ``episodes``; with ``valid_episodes`` (other people), stop early:
        every ``check_every`` likelihood evaluations the best moments so far are scored on up to
        ``valid_reaches`` of them (the log loss of the goal posterior at 20-80% of the reach, at its
        best temperature), and the moments and temperature that score best there are kept."""
        if not episodes:
            raise ValueError("a reach-shape model needs training reaches")
        started = time.monotonic()
        self.up_ = goal_plane_normal([dataset.goals_of(e).positions for e in episodes])
        durations = np.array([float(e.t[-1] - e.t[0]) for e in episodes])
        if not np.all(durations > 0):
            raise ValueError("every training reach needs at least two samples in time order")
        self.duration_range_ = (0.5 * float(durations.min()), 2.0 * float(durations.max()))
        self.sample_period_ = float(np.median(durations)) / self.samples_per_reach
        rng = np.random.default_rng(self.seed)
        fit_set = self._labelled(episodes, self.fit_reaches, dataset, rng)
        valid_set = self._labelled(valid_episodes or [], self.valid_reaches, dataset, rng)
        scale = float(np.median([np.linalg.norm(g[true] - x[0]) for _, x, g, true in fit_set]))
        # the normal's sign: the way the training reaches rise on average (a convention that turns
        # with the data, so a rotated recording learns the same model)
        rise = np.mean([(x[len(x) // 2] - 0.5 * (x[0] + g[true])) @ self.up_ for _, x, g, true in fit_set])
        if rise < 0:
            self.up_ = -self.up_
        # where the hands stop short of the goals' points: the offset's start
        short = float(np.median([(g[true] - x[-1]) @ (g[true] - x[0]) / np.linalg.norm(g[true] - x[0]) for _, x, g, true in fit_set]))
        theta0 = np.array([math.log(0.02 * scale), math.log(0.05), 0.0, math.log(0.05 * scale),
                           math.log(0.05), math.log(0.005 * scale), 0.05, short if self.aim_offset else 0.0, 0.0, 0.0])
        # the first simplex's steps: a factor of e^0.5 for a spread, a twentieth of the reach for
        # a distance (scipy's default of 0.00025 would leave a zero start where it is)
        steps = np.array([0.5, 0.5, 0.05 * scale, 0.5, 0.5, 0.5, 0.05, 0.05 * scale, 0.05 * scale, 0.05 * scale])
        free = np.arange(len(theta0) if self.aim_offset else 7)  # without the offset, it stays zero
        calls = [0]
        best = {"value": math.inf, "theta": theta0.copy()}
        checked: list[tuple[float, float, np.ndarray]] = []  # (validation log loss, temperature, theta)

        def check() -> None:
            if not checked or not np.array_equal(checked[-1][2], best["theta"]):
                checked.append((*self._tempered_log_loss(best["theta"], valid_set), best["theta"].copy()))

        def mean_negative_log_likelihood(free_theta: np.ndarray) -> float:
            """The marginal likelihood of whole reaches under their own goal, per reach."""
            theta = theta0.copy()
            theta[free] = free_theta
            calls[0] += 1
            value = -float(np.mean([self._goal_log_likelihood(theta, t, x, g[true])[-1] for t, x, g, true in fit_set]))
            value = value if math.isfinite(value) else 1e12
            if value < best["value"]:
                best.update(value=value, theta=theta)
            if valid_set and calls[0] % self.check_every == 0:
                check()
            if self.progress is not None and calls[0] % 10 == 0:
                self.progress(f"reach shape: {calls[0]} likelihood evaluations, {time.monotonic() - started:.0f} s")
            return value

        start = theta0[free]
        minimize(mean_negative_log_likelihood, start, method="Nelder-Mead",
                 options={"maxfev": self.fit_evaluations, "xatol": 0.05, "fatol": 0.5,
                          "initial_simplex": np.vstack([start, start + np.diag(steps[free])])})
        if valid_set:
            check()
            self.valid_log_loss_, self.temperature_, self.theta_ = min(checked, key=lambda c: c[0])
            if not self.temper:
                self.temperature_ = 1.0
        else:
            self.theta_ = best["theta"]
            self.temperature_ = self._tempered_log_loss(self.theta_, fit_set)[1] if self.temper else 1.0
        self._prefix_rows = reach_shape.PrefixRows()  # rows of the moments just learnt only
        self.fit_seconds_ = time.monotonic() - started
        return self

    def _labelled(self, episodes: list[Episode], count: int, dataset: Dataset, rng: np.random.Generator) -> list:
        """(t, x, goal positions, the true goal's index) of up to ``count`` thinned reaches."""
        if not episodes:
            return []
        picked = [episodes[i] for i in sorted(rng.choice(len(episodes), min(count, len(episodes)), replace=False))]
        out = []
        for e in picked:
            goals = dataset.goals_of(e)
            out.append((*self._thin(e), np.asarray(goals.positions, dtype=float), goals.index(e.goal)))
        return out

    def _tempered_log_loss(self, theta: np.ndarray, labelled: list) -> tuple[float, float]:
        """(log loss, temperature): the goal posterior's mean log loss on ``labelled`` at 20-80% of
        each reach, at the temperature ``beta`` that minimises it."""
        rows = []
        for t, x, g, true in labelled:
            cut = fraction_rows(t, TEMPER_FRACTIONS)
            n = int(cut.max()) + 1  # causal: the rows up to 80% need the samples up to it alone
            rows.append((self._log_likelihood_rows(theta, t[:n], x[:n], g)[cut], true))

        def log_loss(log_beta: float) -> float:
            return float(np.mean(np.concatenate([-log_softmax(log_lik / math.exp(log_beta), axis=1)[:, true]
                                                 for log_lik, true in rows])))

        result = minimize_scalar(log_loss, bounds=(-3.0, 5.0), method="bounded")
        return float(result.fun), float(math.exp(result.x))

    # -------------------------------------------------------------------------------- predict

    def log_likelihood(self, episode: Episode, goals: GoalSet) -> np.ndarray:
        """(T, G): the tempered ``log p(x_0:i | g) / beta`` after every sample (causal), as the
        daemon serves it (:class:`~intentd.daemon.model.reach_shape_model.ReachShapeScorer`). A
        prefix of the reach scored last is read from its rows (an evaluation cuts each reach after
        scoring it whole)."""
        positions = np.asarray(goals.positions, dtype=float)

        def score(t_all: np.ndarray, hand: np.ndarray) -> np.ndarray:
            return self.to_model().new_scorer(positions).rows(t_all, hand)

        return self._prefix_rows.rows((episode.episode, goals.name, positions.tobytes()),
                                      np.asarray(episode.t, dtype=float), np.asarray(episode.hand, dtype=float), score)

    def to_model(self) -> ReachShapeModel:
        """The learnt reach shape as a model file stores and the daemon serves it."""
        return ReachShapeModel(tuple(float(v) for v in self.theta_), tuple(float(v) for v in self.up_),
                               tuple(float(v) for v in self.duration_range_), float(self.sample_period_),
                               float(self.temperature_), self.warps, float(self.log_duration_step))

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        """(T, G): row i is P(g | hand samples 0..i)."""
        return fuse_prior(self.log_likelihood(episode, goals), prior)

    # ---------------------------------------------------------------------------------------

    def _thin(self, episode: Episode) -> tuple[np.ndarray, np.ndarray]:
        kept = thinned_indices(np.asarray(episode.t, dtype=float), self.sample_period_)
        return np.asarray(episode.t, dtype=float)[kept], np.asarray(episode.hand, dtype=float)[kept]

    def _log_likelihood_rows(self, theta: np.ndarray, t: np.ndarray, x: np.ndarray,
                             goal_positions: np.ndarray) -> np.ndarray:
        """(n, G): every goal's prefix log-likelihood under the moments ``theta``, untempered."""
        return np.stack([self._goal_log_likelihood(theta, t, x, g) for g in goal_positions], axis=1)

    def _goal_log_likelihood(self, theta: np.ndarray, t: np.ndarray, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        nodes, spreads = self._model(theta)
        return reach_shape.prefix_log_likelihood(nodes, t - t[0], x, x[0], np.asarray(goal, dtype=float), spreads,
                                                 self.up_)

    def _model(self, theta: np.ndarray) -> tuple[HabitNodes, TrialSpreads]:
        return habit_model(theta, self.duration_range_, self.sample_period_, self.warps, self.log_duration_step)


def goal_plane_normal(goal_positions: list[np.ndarray]) -> np.ndarray:
    """(3,): the unit normal of the least-squares plane through the goals of every listed goal set
    (each set centred on its own mean), its least-variance direction."""
    centred = np.concatenate([np.asarray(p, dtype=float) - np.asarray(p, dtype=float).mean(axis=0) for p in goal_positions])
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return vectors[:, 0]
