"""Baseline goal predictors every learnt model must beat, with scikit-learn's estimator contract.

Each class is a ``GoalPredictor`` (``intentd.daemon.model.predictor``): ``fit(episodes, dataset)``
returns the estimator, learnt attributes end in ``_``, and ``predict_proba(episode, goals, *,
prior=None)`` gives the (T, G) posterior after each hand sample, using samples 0..i only for row i.
Everything is computed in goal-relative, scale-free terms (distances divided by the episode's
mean start-to-goal distance), so a model fitted on one goal set transfers to moved goals, to goal
sets of another size and to data recorded in other units.

- ``NearestGoalBaseline``: the nearest goal (Gaurav section 4.6, "the simplest baseline").
- ``DirectionBaseline``: cosine between the displacement so far and each goal's direction.
- ``HeadingRayBaseline``: each goal's distance from the hand's heading ray (where it goes if it
  keeps its direction).
- ``LogisticRegressionBaseline``: a conditional logit on kinematic features (Gaurav ref. [8]).
- ``MarkovBaseline``: the goal-conditioned Markov model with pseudo-counts (Gaurav section 2.2).

A prior (None, (G,) or (T, G), e.g. the gaze prior of Mitra eq. 1) is fused by Bayes (Mitra eq. 2,
Gaurav eq. 4): log posterior = log prior + log likelihood + const. The discriminative baselines
read their softmax scores as log-likelihoods under a uniform prior, which is what makes the
product meaningful.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
from scipy.optimize import minimize_scalar
from sklearn.base import BaseEstimator
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from intentd.daemon.model.predictor import fuse_prior, normalise_log  # fuse_prior: the tools import it here
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools.metrics import fraction_rows, map_weights

#: Fractions of each training episode's time at which partial trajectories are taken for fitting.
TRAIN_FRACTIONS = np.linspace(0.1, 1.0, 10)
#: Velocity is the displacement over this trailing window (seconds): causal, and less jittery
#: than the difference of two consecutive tracker samples.
VELOCITY_WINDOW_S = 0.1
_TINY = 1e-12


# ---------------------------------------------------------------------------------------------
# Kinematics of a partial trajectory (causal: row i uses samples 0..i only)


class Kinematics:
    """Goal-relative kinematic quantities of one episode against one goal set, all (T,) or (T, G).

    ``scale`` = mean over goals of ||g - p_0||: the unit every distance is divided by.
    """

    def __init__(self, episode: Episode, goals: GoalSet, velocity_window_s: float = VELOCITY_WINDOW_S):
        t = np.asarray(episode.t, dtype=float)
        hand = np.asarray(episode.hand, dtype=float)
        targets = np.asarray(goals.positions, dtype=float)
        if hand.ndim != 2 or hand.shape != (len(t), 3) or len(t) == 0:
            raise ValueError(f"episode {episode.episode!r}: hand must be (T, 3) with T = len(t) > 0")
        if targets.ndim != 2 or targets.shape[1] != 3 or len(targets) == 0:
            raise ValueError(f"goal set {goals.name!r}: positions must be (G, 3), G > 0")
        self.t, self.elapsed = t, t - t[0]
        start = hand[0]
        start_to_goal = targets - start  # (G, 3)
        self.start_distance = np.linalg.norm(start_to_goal, axis=1)  # (G,)
        self.scale = max(float(self.start_distance.mean()), _TINY)

        displacement = hand - start  # (T, 3)
        self.displacement = np.linalg.norm(displacement, axis=1) / self.scale
        to_goal = targets[None, :, :] - hand[:, None, :]  # (T, G, 3)
        distance = np.linalg.norm(to_goal, axis=2)  # (T, G)
        self.distance = distance / self.scale
        self.progress = (self.start_distance[None, :] - distance) / self.scale
        self.remaining = distance / np.maximum(self.start_distance[None, :], _TINY)

        # cosine of the angle between the displacement so far and each goal's direction from start
        dot = displacement @ start_to_goal.T  # (T, G)
        norms = np.linalg.norm(displacement, axis=1)[:, None] * self.start_distance[None, :]
        self.cos_displacement = np.divide(dot, norms, out=np.zeros_like(dot), where=norms > _TINY)

        velocity = causal_velocity(t, hand, velocity_window_s)
        speed = np.linalg.norm(velocity, axis=1)
        self.speed = speed / self.scale  # scales per second
        vdot = np.einsum("td,tgd->tg", velocity, to_goal)
        vnorm = speed[:, None] * distance
        self.cos_velocity = np.divide(vdot, vnorm, out=np.zeros_like(vdot), where=vnorm > _TINY)
        # each goal's distance from the heading ray {p_t + s v_t, s >= 0}: the perpendicular
        # distance for a goal ahead, the distance to the hand for one behind or a still hand
        along = np.divide(vdot, speed[:, None], out=np.zeros_like(vdot), where=speed[:, None] > _TINY)
        perpendicular = np.sqrt(np.maximum(distance ** 2 - along ** 2, 0.0))
        self.ray_distance = np.where(along > 0, perpendicular, distance) / self.scale

        self.peak_speed = np.maximum.accumulate(self.speed)
        steps = np.linalg.norm(np.diff(hand, axis=0), axis=1)
        self.path_length = np.concatenate([[0.0], np.cumsum(steps)]) / self.scale
        # minimum-jerk reach (Flash & Hogan 1985): peak speed 1.875 A / D at t = D / 2, so the
        # amplitude implied by the peak so far is A = 2 v_peak t_peak / 1.875
        peak_index = _running_argmax(self.speed)
        self.amplitude_from_peak = 2.0 * self.peak_speed * self.elapsed[peak_index] / 1.875


def causal_velocity(t: np.ndarray, hand: np.ndarray, window_s: float = VELOCITY_WINDOW_S) -> np.ndarray:
    """(T, 3) velocity v_i = (p_i - p_j) / (t_i - t_j), j the earliest sample within ``window_s``
    before t_i (at least the previous sample); v_0 = 0 (a reach starts from rest)."""
    index = np.arange(len(t))
    earlier = np.searchsorted(t, t - window_s, side="left")
    earlier = np.clip(np.minimum(earlier, index - 1), 0, None)
    dt = t - t[earlier]
    velocity = np.zeros_like(hand)
    moving = dt > 0
    velocity[moving] = (hand[moving] - hand[earlier[moving]]) / dt[moving, None]
    return velocity


def _running_argmax(x: np.ndarray) -> np.ndarray:
    """Index of the maximum of x[0..i] (the latest, if tied), for every i."""
    running = np.maximum.accumulate(x)
    is_new_max = x >= running  # a sample that reaches the running maximum
    index = np.where(is_new_max, np.arange(len(x)), 0)
    return np.maximum.accumulate(index)


def _training_rows(episodes: list[Episode], fractions: np.ndarray = TRAIN_FRACTIONS):
    """Per episode: the rows (sample indices) at which a partial trajectory is taken for fitting."""
    return [np.unique(fraction_rows(e.t, fractions)) for e in episodes]


def _check_fit_input(episodes: list[Episode], dataset: Dataset) -> None:
    if len(episodes) == 0:
        raise ValueError("fit needs at least one training episode")
    for e in episodes:
        goals = dataset.goals_of(e)
        if e.goal not in goals.ids:
            raise ValueError(f"episode {e.episode!r}: goal {e.goal!r} is not in goal set {goals.name!r}")


# ---------------------------------------------------------------------------------------------
# Softmax-over-a-score baselines with a fitted temperature


class _TemperatureBaseline(BaseEstimator, ABC):
    """P(g | s_1:t) = softmax_g(score_g / tau), or tau = 0: the arg max with ties shared.

    ``temperature=None`` fits tau on the training data by minimising the mean log loss of the
    true goal over partial trajectories at ``TRAIN_FRACTIONS`` (a bounded 1-D search over log tau).
    """

    kind = ""

    def __init__(self, temperature: float | None = None):
        self.temperature = temperature

    @abstractmethod
    def _score(self, kin: Kinematics) -> np.ndarray:
        """Per-sample score of every goal (T, G), higher = more likely; each baseline defines it."""

    def fit(self, episodes: list[Episode], dataset: Dataset):
        _check_fit_input(episodes, dataset)
        if self.temperature is not None:
            if self.temperature < 0:
                raise ValueError("temperature must be >= 0 (0 = hard arg max)")
            self.temperature_ = float(self.temperature)
            return self
        scores, truth = [], []
        for e, rows in zip(episodes, _training_rows(episodes)):
            goals = dataset.goals_of(e)
            scores.append(self._score(Kinematics(e, goals))[rows])
            truth.append(np.full(len(rows), goals.index(e.goal)))
        self.temperature_ = _fit_temperature(scores, truth)
        return self

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        score = self._score(Kinematics(episode, goals))
        if self.temperature_ > 0:
            return fuse_prior(score / self.temperature_, prior)
        # tau -> 0: the arg max, ties shared; a prior only breaks ties among the tied goals
        tied = map_weights(score)
        if prior is None:
            return tied
        weighted = fuse_prior(np.log(np.maximum(tied, _TINY)), prior) * (tied > 0)
        mass = weighted.sum(axis=1, keepdims=True)
        return np.where(mass > 0, weighted / np.where(mass > 0, mass, 1.0), tied)


def _fit_temperature(scores: list[np.ndarray], truth: list[np.ndarray]) -> float:
    """tau minimising mean -log softmax(score / tau)[true] over the given rows (goal sets may
    differ in size: each block is normalised on its own)."""

    def mean_log_loss(log_tau: float) -> float:
        tau = np.exp(log_tau)
        total, count = 0.0, 0
        for s, y in zip(scores, truth):
            z = s / tau
            top = z.max(axis=1, keepdims=True)
            log_norm = top[:, 0] + np.log(np.exp(z - top).sum(axis=1))
            total += float(np.sum(log_norm - z[np.arange(len(y)), y]))
            count += len(y)
        return total / count

    result = minimize_scalar(mean_log_loss, bounds=(np.log(1e-3), np.log(1e3)), method="bounded")
    return float(np.exp(result.x))


class NearestGoalBaseline(_TemperatureBaseline):
    """The nearest goal is the predicted goal (Gaurav section 4.6).

    score_g = -||p_t - g|| / scale. The default ``temperature=0`` is the seed's hard rule (ties
    shared); ``temperature=None`` fits a softmax temperature instead.
    """

    kind = "nearest_goal"

    def __init__(self, temperature: float | None = 0.0):
        super().__init__(temperature)

    def _score(self, kin: Kinematics) -> np.ndarray:
        return -kin.distance


class DirectionBaseline(_TemperatureBaseline):
    """The goal whose direction from the start best matches the displacement so far.

    score_g = cos angle(p_t - p_0, g - p_0) (0 before the hand has moved, so the first row is
    uniform). Default: a softmax with the temperature fitted on training data (``temperature=None``);
    ``temperature=0`` gives the hard arg max with ties shared.
    """

    kind = "direction"

    def _score(self, kin: Kinematics) -> np.ndarray:
        return kin.cos_displacement


class HeadingRayBaseline(_TemperatureBaseline):
    """The goal nearest the hand's heading ray: where the hand goes if it keeps its direction.

    score_g = -d(g, ray) / scale, with ray = {p_t + s v_t, s >= 0} and v_t the causal velocity
    (:data:`VELOCITY_WINDOW_S`): the perpendicular distance of a goal ahead, the distance to the
    hand of a goal behind (so a still hand reads as ``nearest_goal``). A softmax with the
    temperature fitted on training data; ``temperature=0`` is the hard rule the forecast's
    minimum-jerk baseline aims at (``tools.forecast_eval.heading_goal``, which also requires a
    speed of 5 cm/s). Unlike ``direction`` it reads where the hand heads now, not where it has
    gone since the start, and it needs no goal to lie on the start's bearing.
    """

    kind = "heading_ray"

    def _score(self, kin: Kinematics) -> np.ndarray:
        return -kin.ray_distance


# ---------------------------------------------------------------------------------------------
# Conditional logit on kinematic features (Gaurav ref. [8])

FEATURE_NAMES = (
    "cos_displacement",  # cos angle(p_t - p_0, g - p_0)
    "cos_displacement_x_path",  # ... weighted by distance travelled (more reliable later)
    "cos_displacement_x_elapsed",  # ... weighted by elapsed time (s)
    "cos_velocity",  # cos angle(v_t, g - p_t)
    "cos_velocity_x_speed",  # ... weighted by speed relative to the peak so far
    "distance",  # ||g - p_t|| / scale
    "log_remaining",  # log(||g - p_t|| / ||g - p_0||), floored at log 0.02: sharp near the goal
    "progress",  # (||g - p_0|| - ||g - p_t||) / scale
    "amplitude_mismatch",  # | 2 v_peak t_peak / 1.875 - ||g - p_0|| | / scale  (minimum jerk)
)


def kinematic_features(kin: Kinematics) -> np.ndarray:
    """(T, G, F) goal-relative features, in the order of ``FEATURE_NAMES``.

    Goal-independent quantities (elapsed time, distance travelled, peak speed) enter only through
    products with goal-dependent ones: in a softmax over goals a goal-independent term cancels.
    """
    relative_speed = kin.speed / np.maximum(kin.peak_speed, _TINY)
    mismatch = np.abs(kin.amplitude_from_peak[:, None] - kin.start_distance[None, :] / kin.scale)
    return np.stack(
        [
            kin.cos_displacement,
            kin.cos_displacement * kin.path_length[:, None],
            kin.cos_displacement * kin.elapsed[:, None],
            kin.cos_velocity,
            kin.cos_velocity * relative_speed[:, None],
            kin.distance,
            np.log(np.maximum(kin.remaining, 0.02)),
            kin.progress,
            mismatch,
        ],
        axis=2,
    )


class LogisticRegressionBaseline(BaseEstimator):
    """Conditional logit: P(g | s_1:t) = softmax_g(w . f_g(s_1:t)), one weight vector shared by
    every goal, so it serves goal sets of any size and goals at new places (McFadden 1974).

    Fitting: scikit-learn's ``LogisticRegression`` (L2, inverse strength ``C``, no intercept) on
    differences f_true - f_other of standardised features, one pair per other goal and partial
    trajectory (taken at ``TRAIN_FRACTIONS``), each pair also mirrored with the opposite label.
    By independence of irrelevant alternatives each pair's probability is the conditional logit
    restricted to the two goals, so this "rank-breaking" likelihood estimates the same w.
    Learnt: ``model_`` (the scikit-learn pipeline), ``coef_`` (w in unscaled feature units).
    """

    kind = "logistic_regression"

    def __init__(self, C: float = 1.0, random_state: int | None = 0):
        self.C = C
        self.random_state = random_state

    def fit(self, episodes: list[Episode], dataset: Dataset):
        _check_fit_input(episodes, dataset)
        differences = []
        for e, rows in zip(episodes, _training_rows(episodes)):
            goals = dataset.goals_of(e)
            if len(goals.ids) < 2:
                continue  # a goal set of one teaches nothing about choosing
            features = kinematic_features(Kinematics(e, goals))[rows]  # (R, G, F)
            true = goals.index(e.goal)
            others = np.delete(np.arange(len(goals.ids)), true)
            differences.append((features[:, [true], :] - features[:, others, :]).reshape(-1, features.shape[2]))
        if not differences:
            raise ValueError("fit needs at least one training episode with two or more goals")
        x = np.concatenate(differences)
        x = np.concatenate([x, -x])
        y = np.concatenate([np.ones(len(x) // 2, dtype=int), np.zeros(len(x) // 2, dtype=int)])
        self.model_ = make_pipeline(
            StandardScaler(with_mean=False),  # the mirrored differences are centred already
            LogisticRegression(C=self.C, fit_intercept=False, max_iter=1000, random_state=self.random_state),
        ).fit(x, y)
        scaler, logistic = self.model_.steps[0][1], self.model_.steps[1][1]
        self.coef_ = logistic.coef_[0] / scaler.scale_
        self.feature_names_ = FEATURE_NAMES
        return self

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        features = kinematic_features(Kinematics(episode, goals))
        return fuse_prior(features @ self.coef_, prior)


# ---------------------------------------------------------------------------------------------
# Goal-conditioned Markov model with pseudo-counts (Gaurav section 2.2)

#: Bin edges of the remaining distance ||g - p_t|| / ||g - p_0|| (1 at the start, 0 at the goal).
REMAINING_EDGES = np.array([0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0, 1.15])
#: Bin edges of the heading cos angle(v_t, g - p_t) (1 = moving straight at the goal).
HEADING_EDGES = np.array([-0.5, 0.0, 0.5, 0.8, 0.95])
#: Below this speed (in scales per second) the hand is at rest and has no heading.
REST_SPEED = 0.05


class MarkovBaseline(BaseEstimator):
    """Goal-conditioned Markov model over a goal-relative discretised workspace (Gaurav 2.2).

    State space: for the hand at sample t and a candidate goal g, the state z^g_t is the pair
    (bin of the remaining distance ||g - p_t|| / ||g - p_0||, ``REMAINING_EDGES``: 9 bins;
    bin of the heading cos angle(v_t, g - p_t), ``HEADING_EDGES``: 6 bins, or a 7th "at rest" bin
    when the speed is below ``REST_SPEED``), 63 states. Because the states are relative to a goal,
    one table serves every goal, moved goals and goal sets of any size.

    Two transition models with pseudo-counts alpha (Gaurav 2.2):

        P_k(z' | z) = (count_k(z, z') + alpha) / (count_k(z) + S alpha),   k in {goal, other}

    "goal" counted on encodings relative to each training episode's true goal, "other" on
    encodings relative to its other goals; the same for the first state P_k(z_1). Treating the
    encodings relative to the G candidates as independent given the true goal, the trajectory
    likelihood of Gaurav 2.2 under hypothesis g is, up to a factor common to every g,

        log P(s_1:t | g) = log P_goal(z^g_1)/P_other(z^g_1) + sum_tau log P_goal(z^g_tau+1 | z^g_tau)
                                                                  / P_other(z^g_tau+1 | z^g_tau)

    and the posterior is Gaurav eq. 4. Transitions are counted between consecutive samples, so the
    model should be used at the sample rate it was trained at.
    Learnt: ``log_ratio_`` (S, S), ``log_initial_ratio_`` (S,), ``counts_`` (2, S, S).
    """

    kind = "markov"
    n_states = (len(REMAINING_EDGES) + 1) * (len(HEADING_EDGES) + 2)

    def __init__(self, alpha: float = 1.0):
        self.alpha = alpha

    @staticmethod
    def states(kin: Kinematics) -> np.ndarray:
        """(T, G) state index of the hand relative to each goal."""
        remaining = np.digitize(kin.remaining, REMAINING_EDGES)
        heading = np.digitize(kin.cos_velocity, HEADING_EDGES)
        heading = np.where(kin.speed[:, None] < REST_SPEED, len(HEADING_EDGES) + 1, heading)
        return remaining * (len(HEADING_EDGES) + 2) + heading

    def fit(self, episodes: list[Episode], dataset: Dataset):
        _check_fit_input(episodes, dataset)
        if self.alpha <= 0:
            raise ValueError("alpha must be positive (a zero pseudo-count gives log 0 for unseen moves)")
        n = self.n_states
        counts = np.zeros((2, n, n))
        initial = np.zeros((2, n))
        for e in episodes:
            goals = dataset.goals_of(e)
            z = self.states(Kinematics(e, goals))  # (T, G)
            is_other = np.ones(len(goals.ids), dtype=int)
            is_other[goals.index(e.goal)] = 0
            which = np.broadcast_to(is_other, z[1:].shape)
            np.add.at(counts, (which.ravel(), z[:-1].ravel(), z[1:].ravel()), 1.0)
            np.add.at(initial, (is_other, z[0]), 1.0)
        transition = (counts + self.alpha) / (counts.sum(axis=2, keepdims=True) + n * self.alpha)
        first = (initial + self.alpha) / (initial.sum(axis=1, keepdims=True) + n * self.alpha)
        self.counts_ = counts
        self.log_ratio_ = np.log(transition[0]) - np.log(transition[1])
        self.log_initial_ratio_ = np.log(first[0]) - np.log(first[1])
        return self

    def log_likelihood(self, episode: Episode, goals: GoalSet) -> np.ndarray:
        """(T, G) log P(s_1:t | g) up to a term common to every goal (class docstring)."""
        z = self.states(Kinematics(episode, goals))
        steps = self.log_ratio_[z[:-1], z[1:]]  # (T-1, G)
        return self.log_initial_ratio_[z[0]][None, :] + np.concatenate(
            [np.zeros((1, z.shape[1])), np.cumsum(steps, axis=0)]
        )

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        return fuse_prior(self.log_likelihood(episode, goals), prior)


#: Registry names of the baselines and their default construction.
BASELINES = {
    "nearest_goal": NearestGoalBaseline,
    "direction": DirectionBaseline,
    "heading_ray": HeadingRayBaseline,
    "logistic_regression": LogisticRegressionBaseline,
    "markov": MarkovBaseline,
}
