"""How good is the hand-path forecast: displacement errors, likelihood and calibration of the
spread, against the predictors anyone would try first.

Protocol (the same cut as ``intentd eval``'s goal scores): at fraction f of an episode's time a
method sees the hand samples with t <= t_first + f (t_last - t_first). Its forecast starts at the
newest model-grid state of that cut, at grid time ``t_0``; step j of the forecast is the hand
position predicted for ``t_0 + j dt``. The truth there is the recorded hand, linearly
interpolated. A look-ahead h covers the steps ``j = 1 .. round(h / dt)`` that lie before the
reach's last sample ("cut at the reach's end"); a query with no such step is left out at that
look-ahead (late in a short reach the 1 s look-ahead covers what is left of it).

Per query and look-ahead (``e_j = ||prediction_j - truth_j||``, metres):

- **ADE / FDE** of the mixture mean ``sum_g P(g) m_g`` (Trajectron++'s most-likely-free measure):
  mean of ``e_j`` over the covered steps / ``e_j`` at the last covered step;
- **minADE / minFDE**: the goal whose mean path has the smallest ADE (best of G, an oracle choice);
- **MAP ADE / FDE**: the most probable goal's mean path (what the robot plans on today);
- **NLL**: ``-log sum_g P(g) N(truth_j; m_gj, Sigma_gj)`` averaged over the covered steps (nats,
  density in m^-3, so negative values are good);
- **coverage 50 / 90**: the share of (query, step) points whose truth lies inside the mixture's
  highest-density region of that probability (for a single Gaussian exactly the chi-square
  ellipsoid; for a mixture the union the density's level set encloses, found by Monte Carlo with
  a fixed seed). Calibrated means 0.5 and 0.9.

Spread calibration. The inverse-LQR covariance is the maximum-entropy policy's action noise
propagated through the closed loop (``S <- Acl S Acl^T + B Su B^T``, posterior.py); nothing
trains it to match people's deviations from the mean path. So the forecast code (not the model)
fits scales on the calibration episodes (the ``valid`` split, other people than the test split
where the split is by person; else the training episodes, in-sample): one per look-ahead step and
per quartile of the model's own reach progress (:class:`SpreadCalibration`, known live, so the
robot can use it), ``Sigma_gj <- s_{b,j}^2 (Sigma_gj + eps^2 I)``, ``eps = 1 mm`` keeping a zero
covariance (time-to-go 0) a proper density. Each ``s`` is the smallest scale at which the
mixture's 90% highest-density region holds 90% of the calibration truths of its bin and step
(:func:`fit_spread_coverage`, the evaluation's own coverage measure); the earlier fit, each ``s``
maximising the calibration truths' mixture likelihood (:func:`fit_spread_scale`), under-covers
the 90% region because people's deviations are heavier-tailed than a Gaussian. A model trained
on one person and calibrated on that person's own reaches has its inverse-LQR scales inflated by
:data:`ONE_PERSON_SPREAD_INFLATION` (:func:`spread_inflation`): the next person deviates from the
mean path more than the one it learnt from. Both raw and calibrated figures are reported.

Baselines, from the same smoothed track (``HandTrack`` with the first forecasting method's ``dt``
and smoothing, so the same ``x = [p, v, a]``):

- **constant velocity** ``p + v tau``; **constant acceleration** ``p + v tau + a tau^2 / 2``;
- **minimum jerk** to the goal nearest the heading ray (the smallest perpendicular distance among
  goals ahead; the nearest goal when none is ahead or the hand is still), the quintic from the
  current ``(p, v, a)`` to ``(g, 0, 0)`` (Flash & Hogan 1985), over the remaining time of a
  Fitts-like duration ``log T = a + b log D`` fitted on the calibration episodes;
- each with an isotropic spread ``sigma_j^2 I`` per step, ``sigma_j^2 = mean e_j^2 / 3`` on the
  calibration episodes (the Gaussian maximum-likelihood fit).

And a reference no forecaster can be (``references``): **oracle minimum jerk**, the same quintic
from the same state to the reach's own last hand position over its true remaining time. It knows
where and when the hand will stop, so it shows how far below extrapolation a goal-directed smooth
path can get on a set at all (with the same isotropic spread fit).

The ``forecast`` block of ``intentd eval --json`` (:func:`evaluate_forecasts`)::

    {"fractions": [0.2, ...], "horizons_s": [0.25, 0.5, 1.0], "dt_s": ..., "coverage_levels": [0.5, 0.9],
     "calibration": {"source": "valid" | "train", "episodes": N, "queries": Q},
     "methods":   {name: {MEASURE: {"0.25": [one value per fraction], "0.5": [...], "1": [...]}, ...,
                          "n_queries": [per fraction], "ade_by_lookahead": {"lookahead_s": [...],
                          "ade_m": [[per step] per fraction]},
                          "spread_calibration": {... SpreadCalibration.to_dict(), "inflation": k}}},
     "baselines": {"constant_velocity" | "constant_acceleration" | "minimum_jerk": {... the same,
                   without min/MAP and raw measures, with "spread_sigma_m": [per step]}},
     "references": {"oracle_minimum_jerk": {... as a baseline}},
     "goals": {"horizon_s": 0.5, ..., "methods": {name: {"ade" | "proposed" | "coverage" | "nll":
               [met (bool) or null per fraction], "ade_vs_constant_velocity": [...], ...}}}}

MEASURE: ``ade_m``, ``fde_m``, ``min_ade_m``, ``min_fde_m``, ``map_ade_m``, ``map_fde_m`` (m),
``nll_nats``, ``coverage_50``, ``coverage_90`` (shares in [0, 1]) with the calibrated spread, and
``nll_raw_nats``, ``coverage_50_raw``, ``coverage_90_raw`` with the model's own, and
``nll_served_nats``, ``coverage_50_served``, ``coverage_90_served`` with the calibration the model
file carries (the spread the daemon serves; only when it carries one); null where no query
reaches that far.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import logsumexp
from scipy.stats import chi2

from intentd.daemon.estimation import Smoothing, track_episode
from intentd.daemon.model import paths
from intentd.daemon.model.spread import COVARIANCE_FLOOR_M, SpreadCalibration, calibrated, reach_progress
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools import metrics

HORIZONS_S = (0.25, 0.5, 1.0)
FORECAST_FRACTIONS = (0.2, 0.4, 0.6, 0.8)
COVERAGE_LEVELS = (0.5, 0.9)
#: Floor added to every model covariance before scaling (m): a zero covariance is no density.

#: Monte Carlo draws per (query, step) for the mixture's highest-density region.
HPD_SAMPLES = 400
HPD_SEED = 20190507
BASELINES = ("constant_velocity", "constant_acceleration", "minimum_jerk")
#: Paths that know the reach's future (module docstring): scored beside, never a forecaster.
REFERENCES = ("oracle_minimum_jerk",)
DEFAULT_DT = 1.0 / 30.0
MIN_REMAINING_S = 0.2  # a minimum-jerk path never gets less time than this to reach its goal


# ---------------------------------------------------------------------------------------------
# Queries: the cut episodes and the truth after them


@dataclass
class Query:
    """One forecast to score: an episode cut at a fraction, the truth after it."""

    episode: Episode
    goal_positions: np.ndarray  # (G, 3)
    fraction: int  # index into the fractions scored
    cut: Episode
    states: np.ndarray  # (K, 10) grid states of the cut (the same track as the model's)
    t0: float  # grid time of the newest state, where the forecast starts
    truth: np.ndarray  # (J, 3) hand at t0 + j dt, j = 1..J
    covered: np.ndarray  # (J,) bool: step j lies within the reach
    goalset: GoalSet | None = None


def make_queries(dataset: Dataset, episodes: list[Episode], fractions, dt: float, smoothing: Smoothing,
                 steps: int) -> list[Query]:
    """The cut of each episode at each fraction (``intentd eval``'s cut) and its future truth."""
    from intentd.tools.evaluate import cut_episode

    fractions = np.asarray(fractions, dtype=float)
    out = []
    for e in episodes:
        goals = dataset.goals_of(e)
        rows = metrics.fraction_rows(e.t, fractions)
        for f, (frac, row) in enumerate(zip(fractions, rows)):
            t_end = e.t[0] + frac * (e.t[-1] - e.t[0])
            cut = cut_episode(e, max(t_end, e.t[row]))
            grid_t, states, _ = track_episode(cut.t, cut.hand, dt, smoothing)
            if len(states) < 2:
                continue
            t0 = float(grid_t[-1])
            times = t0 + dt * np.arange(1, steps + 1)
            covered = times <= e.t[-1] + 1e-9
            truth = np.column_stack([np.interp(times, e.t, e.hand[:, i]) for i in range(3)])
            out.append(Query(e, goals.positions, f, cut, states, t0, truth, covered, goals))
    return out


@dataclass
class Prediction:
    """A forecast: a Gaussian mixture per step. ``weights`` (G,), ``means`` (G, J, 3) at steps
    1..J, ``cov`` (G, J, 3, 3); ``progress`` the model's own estimate of the share of the reach
    done (:func:`reach_progress`; NaN when it has none)."""

    weights: np.ndarray
    means: np.ndarray
    cov: np.ndarray
    progress: float = math.nan


# ---------------------------------------------------------------------------------------------
# The model's forecast


def _inner_model(predictor, is_it):
    """The model inside a predictor for which ``is_it`` holds (the predictor itself, the hand
    model a gaze fusion wraps, or the base whose paths a pooled model serves), or None."""
    from intentd.daemon.model.pooled import PooledGoalModel

    for _ in range(3):
        if predictor is None or is_it(predictor):
            return predictor
        predictor = predictor.base if isinstance(predictor, PooledGoalModel) else getattr(predictor, "hand_model", None)
    return None


def forecaster_of(predictor):
    """The inverse-LQR model inside a predictor, or None when the predictor makes no forecast."""
    return _inner_model(predictor, lambda p: hasattr(p, "new_posterior") and hasattr(p, "lqr"))


def served_spread(predictor):
    """The forecast spread calibration a predictor's model file serves: a pooled model's own when
    it carries one, else its forecasting model's (None: the raw covariance)."""
    from intentd.daemon.model.pooled import PooledGoalModel

    pool = _inner_model(predictor, lambda p: isinstance(p, PooledGoalModel))
    if pool is not None and pool.spread is not None:
        return pool.spread
    model = forecaster_of(predictor)
    return None if model is None else model.spread


def grid_forecaster_of(predictor):
    """The grid or MEDIRL model inside a predictor, or None."""
    from intentd.daemon.model.grid_predictor import GridGoalModel

    return _inner_model(predictor, lambda p: isinstance(p, GridGoalModel))


def grid_prediction(predictor, query: Query, steps: int, dt: float) -> Prediction:
    """A grid or MEDIRL model's forecast as the daemon serves it (``ServedGridModel`` at step
    ``dt``) after the cut's samples, weighted by the predictor's own posterior there. Its rows
    are at ``t_s + k dt`` from the cut's last sample ``t_s``, the query's steps at ``t0 + j dt``
    with the track's ``t0 <= t_s``, so the rows are linearly interpolated onto the query's times
    (row 0 before ``t_s``). Progress: the walk's steps over the model's horizon."""
    from intentd.daemon.model.grid_predictor import ServedGridModel, walk_progress

    model = grid_forecaster_of(predictor)
    post = ServedGridModel(model, forecast_step_s=dt).new_posterior(query.goal_positions)
    for t, p in zip(query.cut.t, np.asarray(query.cut.hand, dtype=float)):
        post.update((float(t), p))
    weights = np.asarray(query_weights(predictor, query), dtype=float)
    fc = post.forecast(steps=steps + 1, with_cov=True, weights=weights)
    tau = np.clip(np.arange(1, steps + 1) - (float(query.cut.t[-1]) - query.t0) / dt, 0.0, steps)
    lo = np.minimum(np.floor(tau).astype(int), steps - 1)
    w = (tau - lo)[None, :]
    means = (1.0 - w)[..., None] * fc.means[:, lo] + w[..., None] * fc.means[:, lo + 1]
    cov = (1.0 - w)[..., None, None] * fc.cov[:, lo] + w[..., None, None] * fc.cov[:, lo + 1]
    return Prediction(weights, means, cov, walk_progress(post.steps, model.horizon))


def model_prediction(predictor, query: Query, steps: int) -> Prediction:
    """The forecast ``GoalPosterior.forecast`` serves at the cut, weighted by the predictor's own
    posterior there (which includes a gaze prior when the predictor fuses one)."""
    model = forecaster_of(predictor)
    goals_positions = query.goal_positions
    length = max(2, len(query.states)) if model.horizon.mode == "known" else None
    post = model.new_posterior(goals_positions, length=length)
    for x in query.states:
        post.update(x)
    weights = np.asarray(query_weights(predictor, query), dtype=float)
    fc = post.forecast(steps=steps, with_cov=True, weights=weights)
    return Prediction(weights, fc.means[:, 1:], fc.cov[:, 1:], reach_progress(post.steps, fc.steps_to_go, weights))


def query_weights(predictor, query: Query) -> np.ndarray:
    """The posterior row answering the cut's last sample (the goal score of ``intentd eval``)."""
    return predictor.predict_proba(query.cut, query.goalset)[-1]


# ---------------------------------------------------------------------------------------------
# Baselines


def duration_model(dataset: Dataset, episodes: list[Episode]) -> tuple[float, float]:
    """``log T = a + b log D`` (T the reach's duration in s, D start-to-goal distance in m) by
    least squares on ``episodes``; (a, b)."""
    logT, logD = [], []
    for e in episodes:
        g = dataset.goals_of(e).positions[dataset.goals_of(e).index(e.goal)]
        logT.append(math.log(max(float(e.t[-1] - e.t[0]), 1e-3)))
        logD.append(math.log(max(float(np.linalg.norm(g - e.hand[0])), 1e-3)))
    if len(logT) < 2 or np.ptp(logD) < 1e-9:
        return float(np.mean(logT)) if logT else 0.0, 0.0
    X = np.column_stack([np.ones(len(logD)), logD])
    (a, b), *_ = np.linalg.lstsq(X, np.asarray(logT), rcond=None)
    return float(a), float(b)


def heading_goal(p: np.ndarray, v: np.ndarray, goals: np.ndarray, min_speed: float = 0.05) -> int:
    """The goal nearest the heading ray ``p + s v, s > 0`` (perpendicular distance, goals ahead
    only); the nearest goal when none is ahead or the hand moves slower than ``min_speed``."""
    rel = goals - p
    speed = float(np.linalg.norm(v))
    if speed >= min_speed:
        u = v / speed
        along = rel @ u
        ahead = along > 0
        if ahead.any():
            perp = np.linalg.norm(rel - along[:, None] * u, axis=1)
            return int(np.flatnonzero(ahead)[np.argmin(perp[ahead])])
    return int(np.argmin(np.linalg.norm(rel, axis=1)))


def minimum_jerk(p0, v0, a0, goal, T: float, taus: np.ndarray) -> np.ndarray:
    """Positions at ``taus`` (J,) of the quintic from ``(p0, v0, a0)`` to ``(goal, 0, 0)`` in time
    ``T`` (the minimum-jerk path with these boundary conditions; Flash & Hogan 1985), held at the
    goal after T. Returns (J, 3). The model's own ``daemon.model.paths.minimum_jerk`` for one goal."""
    return paths.minimum_jerk(p0, v0, a0, np.asarray(goal, dtype=float)[None], np.array([float(T)]), taus)[0]


def baseline_paths(query: Query, dt: float, steps: int, duration: tuple[float, float]) -> dict[str, np.ndarray]:
    """(J, 3) mean path of each baseline from the cut's newest state."""
    x = query.states[-1]
    p, v, a = x[0:3], x[3:6], x[6:9]
    taus = dt * np.arange(1, steps + 1)[:, None]
    g = heading_goal(p, v, query.goal_positions)
    e = query.episode
    start = query.states[0][0:3]
    total = math.exp(duration[0] + duration[1] * math.log(max(float(np.linalg.norm(query.goal_positions[g] - start)), 1e-3)))
    remaining = max(total - (query.t0 - float(e.t[0])), MIN_REMAINING_S)
    return {
        "constant_velocity": p + v * taus,
        "constant_acceleration": p + v * taus + 0.5 * a * taus ** 2,
        "minimum_jerk": minimum_jerk(p, v, a, query.goal_positions[g], remaining, taus[:, 0]),
    }


def reference_paths(query: Query, dt: float, steps: int) -> dict[str, np.ndarray]:
    """(J, 3) mean path of each reference from the cut's newest state: the quintic to the
    episode's last hand position over its true remaining time."""
    x = query.states[-1]
    taus = dt * np.arange(1, steps + 1)
    e = query.episode
    remaining = max(float(e.t[-1]) - query.t0, dt)  # the true time, however short
    return {"oracle_minimum_jerk": minimum_jerk(x[0:3], x[3:6], x[6:9], np.asarray(e.hand[-1], dtype=float),
                                                remaining, taus)}


# ---------------------------------------------------------------------------------------------
# Scores


def mixture_logpdf(y: np.ndarray, weights: np.ndarray, means: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``log sum_g w_g N(y_j; m_gj, C_gj)`` per step: y (J, 3), weights (G,), means (G, J, 3),
    cov (G, J, 3, 3) -> (J,)."""
    L = np.linalg.cholesky(cov)
    r = np.linalg.solve(L, (y[None] - means)[..., None])[..., 0]  # (G, J, 3)
    maha = np.sum(r * r, axis=-1)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    with np.errstate(divide="ignore"):
        logw = np.log(weights)[:, None]
    return logsumexp(logw - 0.5 * (maha + logdet + 3 * math.log(2 * math.pi)), axis=0)


_HPD_NORMALS = np.random.default_rng(HPD_SEED).standard_normal((HPD_SAMPLES, 3))
_HPD_U = (np.arange(HPD_SAMPLES) + 0.5) / HPD_SAMPLES


def hpd_level(y: np.ndarray, weights: np.ndarray, means: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per step, the probability mass of the mixture's region denser than at ``y``: the truth lies
    in the highest-density region of level alpha iff this is <= alpha. A single dominant goal
    (weight > 0.999) is a Gaussian: the chi-square(3) CDF of the Mahalanobis distance. Otherwise
    Monte Carlo with fixed draws (components by systematic resampling of the weights).
    y (J, 3), weights (G,), means (G, J, 3), cov (G, J, 3, 3) -> (J,)."""
    k = int(np.argmax(weights))
    L = np.linalg.cholesky(cov)  # (G, J, 3, 3)
    if weights[k] > 0.999:
        r = np.linalg.solve(L[k], (y - means[k])[..., None])[..., 0]
        return chi2.cdf(np.sum(r * r, axis=-1), df=3)
    comps = np.minimum(np.searchsorted(np.cumsum(weights / weights.sum()), _HPD_U), len(weights) - 1)
    draws = means[comps] + np.einsum("njab,nb->nja", L[comps], _HPD_NORMALS)  # (N, J, 3)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)  # (G, J)
    with np.errstate(divide="ignore"):
        logw = np.log(weights)[:, None, None]

    def logpdf(points: np.ndarray) -> np.ndarray:  # (N, J, 3) -> (N, J), up to a constant
        diff = points[None] - means[:, None]  # (G, N, J, 3)
        r = np.linalg.solve(L[:, None], diff[..., None])[..., 0]
        return logsumexp(logw - 0.5 * (np.sum(r * r, axis=-1) + logdet[:, None]), axis=0)

    return np.mean(logpdf(draws) > logpdf(y[None])[0][None], axis=0)


#: How the spread scales are fitted by default: to the coverage of the 90% region (see
#: :func:`fit_spread_coverage`); ``"likelihood"`` is the earlier fit (:func:`fit_spread_scale`).
SPREAD_FIT = "coverage"
SPREAD_LEVEL = 0.9
#: One training person: the factor on the scales fitted on that person's own held-out reaches.
#: Their deviations from the mean path are a person's own; the next person's are larger, so the
#: region fitted on them under-covers a new person (JoV participants and synthetic handover
#: subjects, each trained on alone and scored on every other person of its set: 90% coverage at
#: 0.5 s of 68-87% on average over 20-80% of the reach). Chosen among 1, 1.15, 1.3, 1.5, 1.75,
#: 2 and 2.5 as the factor whose mean 90% coverage over those trainings is nearest 0.9 (README,
#: "One training person's spread"); several training people calibrate on a held-out person or on
#: their own spread of habits, and take none.
ONE_PERSON_SPREAD_INFLATION = 1.3


def fit_spread_calibration(queries: list[Query], predictions: list[Prediction], steps: int,
                           bins: int = 4, fit: str = SPREAD_FIT, level: float = SPREAD_LEVEL,
                           iterations: int = 30, threads: int = 1, inflation: float = 1.0) -> SpreadCalibration:
    """A :class:`SpreadCalibration` fitted on ``queries``: bin edges at the quartiles of their
    reach progress, per-step scales per bin so that the mixture's ``level`` highest-density region
    covers that share of the calibration truths (``fit="coverage"``, :func:`fit_spread_coverage`
    with ``iterations`` bisection steps) or maximising their likelihood (``fit="likelihood"``,
    :func:`fit_spread_scale`), every scale then times ``inflation`` (> 0; 1 for none,
    :data:`ONE_PERSON_SPREAD_INFLATION` when the queries are of the one training person). The bins
    are independent: ``threads`` fit them at once (numpy's array work runs outside the
    interpreter lock; 1.7x on two cores), with the same result."""
    if fit not in ("coverage", "likelihood"):
        raise ValueError(f"fit must be 'coverage' or 'likelihood', not {fit!r}")
    if not (math.isfinite(inflation) and inflation > 0):
        raise ValueError(f"a spread inflation must be finite and > 0, got {inflation!r}")
    progress = np.array([p.progress for p in predictions])
    finite = progress[np.isfinite(progress)]
    if finite.size < 4 * bins or bins < 2:
        edges = np.array([-np.inf, np.inf])
    else:
        edges = np.concatenate([[-np.inf], np.unique(np.quantile(finite, np.arange(1, bins) / bins)), [np.inf]])
    draft = SpreadCalibration(edges, np.ones((len(edges) - 1, steps)))
    which = np.array([draft.bin(p) for p in progress])

    def one_bin(b: int) -> np.ndarray:
        qs = [q for q, w in zip(queries, which) if w == b]
        ps = [p for p, w in zip(predictions, which) if w == b]
        return (fit_spread_scale(qs, ps, steps) if fit == "likelihood"
                else fit_spread_coverage(qs, ps, steps, level, iterations))

    if threads > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=threads) as pool:
            scale = list(pool.map(one_bin, range(len(edges) - 1)))
    else:
        scale = [one_bin(b) for b in range(len(edges) - 1)]
    return SpreadCalibration(edges, inflation * np.stack(scale), fit=fit, level=level if fit == "coverage" else None)


def fit_spread_scale(queries: list[Query], predictions: list[Prediction], steps: int) -> np.ndarray:
    """Per step j, the ``s_j`` maximising the calibration truths' mixture likelihood (a step no
    calibration query covers takes the nearest fitted step's; 1 when none is fitted). Scaling a
    covariance by ``s^2`` divides the Mahalanobis term by ``s^2`` and adds ``6 log s`` to the
    log-determinant, so each component's two terms are computed once and the scalar search is over
    arrays."""
    scale = np.full(steps, np.nan)
    floor = COVARIANCE_FLOOR_M ** 2 * np.eye(3)
    for j in range(steps):
        rows = [(np.log(np.maximum(p.weights, 1e-300)), *_maha_logdet(q.truth[j], p.means[:, j], p.cov[:, j] + floor))
                for q, p in zip(queries, predictions) if q.covered[j]]
        if not rows:
            continue
        G = max(len(r[0]) for r in rows)
        logw, maha, logdet = (np.full((len(rows), G), fill) for fill in (-np.inf, 0.0, 0.0))
        for i, (w, m, d) in enumerate(rows):
            logw[i, :len(w)], maha[i, :len(w)], logdet[i, :len(w)] = w, m, d

        def nll(log_s: float) -> float:
            terms = logw - 0.5 * (maha * math.exp(-2 * log_s) + logdet + 6 * log_s + 3 * math.log(2 * math.pi))
            return -float(np.sum(logsumexp(terms, axis=1)))

        scale[j] = math.exp(minimize_scalar(nll, bounds=(math.log(1e-3), math.log(1e3)), method="bounded",
                                            options={"xatol": 1e-4}).x)
    return _fill_nearest(scale, 1.0)


def fit_spread_coverage(queries: list[Query], predictions: list[Prediction], steps: int,
                        level: float = SPREAD_LEVEL, iterations: int = 30) -> np.ndarray:
    """Per step j, the smallest ``s_j`` at which the mixture's ``level`` highest-density region,
    the covariances scaled ``s_j^2 (Sigma + eps^2 I)``, holds ``k = ceil(level n_j)`` of the
    ``n_j`` calibration truths at step j -- the coverage measure of the evaluation
    (:func:`hpd_level`, the same draws): the empirical ``level`` quantile of each truth's own
    critical scale (a split-conformal style quantile fit), so the region covers ``level`` of new
    people's positions when they are like the calibration people. (The conformal finite-sample
    target ``ceil((n + 1) level) / n`` guarantees at least ``level`` but, with 40-90 truths per
    bin and step, over-covered the person-held-out sets: 93-96% at 60-80% of the reach; README.)

    Each truth's level ``l_i(s)`` (the mass of the region denser than the truth) falls as ``s``
    grows (exactly for one Gaussian, ``l = F_chi2_3(d^2 / s^2)``; for a mixture up to the Monte
    Carlo draws and the components' overlap), so the share ``c(s) = mean_i [l_i(s) <= level]`` is a
    step function rising in ``s``: bisection on ``log s`` in ``[1e-3, 1e3]`` per step, all steps at
    once, finds where it reaches the target. Why not likelihood: people's deviations from the mean
    path are heavier-tailed than a Gaussian, and the likelihood-fitted scale under-covers the 90%
    region (README, "The hand-path forecast"). A step no query covers takes the nearest fitted
    step's scale (1 when none is fitted)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), not {level}")
    groups: dict = {}  # the queries' covered points, stacked by kind and number of goals
    for q, p in zip(queries, predictions):
        t = _level_terms(q, p, steps)
        key = (t[0], len(p.weights))
        groups.setdefault(key, []).append((np.flatnonzero(q.covered[:steps]), t))
    stacked = [(np.concatenate([c for c, _ in rows]),
                (kind, *(np.concatenate([t[i] for _, t in rows], axis=-1) for i in range(1, len(rows[0][1])))))
               for (kind, _), rows in groups.items()]
    n = np.zeros(steps)
    for step, _ in stacked:
        n += np.bincount(step, minlength=steps)
    lo, hi = np.full(steps, math.log(1e-3)), np.full(steps, math.log(1e3))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        inside = np.zeros(steps)
        for step, t in stacked:
            inside += np.bincount(step, weights=_levels_at(t, np.exp(mid[step])) <= level, minlength=steps)
        enough = inside >= np.ceil(level * n - 1e-9)
        hi = np.where(enough, mid, hi)
        lo = np.where(enough, lo, mid)
    return _fill_nearest(np.where(n > 0, np.exp(hi), np.nan), 1.0)


def _level_terms(query: Query, prediction: Prediction, steps: int) -> tuple:
    """What :func:`hpd_level` needs to be evaluated at any per-step scale ``s`` without new
    Cholesky factors, for the covered steps: with ``L_gj`` the factor of ``Sigma_gj + eps^2 I``,
    the truth's ``d_g = |L_g^-1 (y - m_g)|^2`` and, for each fixed draw n of component c(n),
    ``x_n = m_c + s L_c z_n``, the Mahalanobis distance to component g is
    ``|L_g^-1 (m_c - m_g) / s + L_g^-1 L_c z_n|^2 = a / s^2 + 2 b / s + e`` (the common ``6 log s``
    of the log-determinants cancels in the comparison of densities)."""
    c = np.flatnonzero(query.covered[:steps])
    w = prediction.weights
    means = prediction.means[:, c]
    L = np.linalg.cholesky(prediction.cov[:, c] + COVARIANCE_FLOOR_M ** 2 * np.eye(3))  # (G, J, 3, 3)
    Linv = np.linalg.inv(L)
    k = int(np.argmax(w))
    r = np.einsum("gjab,gjb->gja", Linv, query.truth[c][None] - means)
    d = np.sum(r * r, axis=-1)  # (G, J)
    if w[k] > 0.999:
        return ("gaussian", d[k])  # hpd_level's single dominant goal: its chi-square ellipsoid
    comps = np.minimum(np.searchsorted(np.cumsum(w / w.sum()), _HPD_U), len(w) - 1)  # (N,)
    delta = np.einsum("gjab,ngjb->gnja", Linv, means[comps][:, None] - means[None])  # (G, N, J, 3)
    u = np.einsum("gjab,njbc,nc->gnja", Linv, L[comps], _HPD_NORMALS)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)  # (G, J)
    with np.errstate(divide="ignore"):
        logw = np.log(w)[:, None] - 0.5 * logdet  # (G, J)
    return ("mixture", d, logw, np.sum(delta * delta, -1), np.sum(delta * u, -1), np.sum(u * u, -1))


def _levels_at(terms: tuple, s: np.ndarray) -> np.ndarray:
    """:func:`hpd_level` of a query's covered steps with covariances scaled by ``s^2`` (J,)
    (or of several queries' with as many goals, their terms joined along the last axis)."""
    if terms[0] == "gaussian":
        return chi2.cdf(terms[1] / s ** 2, df=3)
    _, d, logw, a, b, e = terms
    truth = _logsumexp0(logw - 0.5 * d / s ** 2)  # (J,)
    draws = _logsumexp0(logw[:, None] - 0.5 * (a / s ** 2 + 2 * b / s + e))  # (N, J)
    return np.mean(draws > truth[None], axis=0)


def _logsumexp0(x: np.ndarray) -> np.ndarray:
    """``log sum exp`` over axis 0 (the goals), without scipy's generality: the fit's inner loop."""
    top = np.max(x, axis=0)
    top = np.where(np.isfinite(top), top, 0.0)
    return top + np.log(np.sum(np.exp(x - top), axis=0))


def _fill_nearest(values: np.ndarray, default: float) -> np.ndarray:
    """NaN entries take the nearest fitted entry's value (``default`` when nothing is fitted)."""
    fitted = np.flatnonzero(~np.isnan(values))
    if fitted.size == 0:
        return np.full(len(values), default)
    nearest = fitted[np.argmin(np.abs(np.arange(len(values))[:, None] - fitted[None, :]), axis=1)]
    return values[nearest]


def fit_model_spread(predictor, dataset: Dataset, episodes: list[Episode], fractions=FORECAST_FRACTIONS,
                     inflation: float = 1.0) -> SpreadCalibration:
    """The spread calibration of ``predictor``'s forecast fitted on ``episodes`` (1 s of steps),
    its scales times ``inflation`` (:func:`fit_spread_calibration`)."""
    model = forecaster_of(predictor)
    if model is None:
        raise ValueError(f"{getattr(predictor, 'kind', predictor)!r} makes no forecast")
    steps = max(horizon_steps(float(model.dt)))
    queries = make_queries(dataset, episodes, fractions, float(model.dt), model.smoothing, steps)
    return fit_spread_calibration(queries, [model_prediction(predictor, q, steps) for q in queries], steps,
                                  inflation=inflation)


def spread_inflation(train_episodes: list[Episode], calibration_episodes: list[Episode]) -> float:
    """The factor on an inverse-LQR forecast's fitted spread scales: :data:`ONE_PERSON_SPREAD_INFLATION`
    when the model trained on one person and is calibrated on that person's own reaches, else 1.
    A set without subject labels counts as one person, as it does for the held-out person
    (``tools.train.held_out_person``): wider rather than narrower where nothing says who is who."""
    people = {e.subject for e in train_episodes} | {e.subject for e in calibration_episodes}
    return ONE_PERSON_SPREAD_INFLATION if len(people) == 1 else 1.0


def mixture_ade(predictor, dataset: Dataset, episodes: list[Episode], horizon_s: float = 0.5,
                fractions=FORECAST_FRACTIONS) -> float:
    """The mean, over ``fractions`` of the reach, of the forecast mixture mean's ADE (m) up to
    ``horizon_s`` ahead on ``episodes`` (the measure the forecast path is chosen by, ``tools.train``)."""
    model = forecaster_of(predictor)
    if model is None:
        raise ValueError(f"{getattr(predictor, 'kind', predictor)!r} makes no forecast")
    n = horizon_steps(float(model.dt), (horizon_s,))[0]
    queries = make_queries(dataset, episodes, fractions, float(model.dt), model.smoothing, n)
    if not queries:
        raise ValueError("no episode is long enough to score a forecast on")
    per_fraction: dict[int, list[float]] = {}
    for q in queries:
        p = model_prediction(predictor, q, n)
        ade, _ = _ade_fde(np.linalg.norm(np.einsum("g,gja->ja", p.weights, p.means) - q.truth, axis=-1),
                          q.covered, n)
        if not math.isnan(ade):
            per_fraction.setdefault(q.fraction, []).append(ade)
    return float(np.mean([np.mean(v) for v in per_fraction.values()]))


def _maha_logdet(y: np.ndarray, means: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distance of ``y`` (3,) and log-determinant per component: means (G, 3),
    cov (G, 3, 3) -> (G,), (G,)."""
    L = np.linalg.cholesky(cov)
    r = np.linalg.solve(L, (y[None] - means)[..., None])[..., 0]
    return np.sum(r * r, axis=-1), 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def isotropic_spread(queries: list[Query], paths: list[np.ndarray], steps: int) -> np.ndarray:
    """Per step, ``sigma_j^2 = mean ||e_j||^2 / 3`` over the calibration queries covering it (the
    maximum-likelihood isotropic Gaussian); steps nobody covers take the nearest covered one's."""
    var = np.full(steps, np.nan)
    for j in range(steps):
        err = [float(np.sum((p[j] - q.truth[j]) ** 2)) for q, p in zip(queries, paths) if q.covered[j]]
        if err:
            var[j] = max(np.mean(err) / 3.0, COVARIANCE_FLOOR_M ** 2)
    return _fill_nearest(var, COVARIANCE_FLOOR_M ** 2)


@dataclass
class ForecastRecord:
    """Per-query scores of one forecaster (pooled over queries, then summarised)."""

    fraction: list[int] = field(default_factory=list)
    covered: list[np.ndarray] = field(default_factory=list)  # (J,)
    error: list[np.ndarray] = field(default_factory=list)  # (J,) mixture mean
    error_map: list[np.ndarray] = field(default_factory=list)
    min_ade: list[np.ndarray] = field(default_factory=list)  # (n_horizons,) best goal
    min_fde: list[np.ndarray] = field(default_factory=list)
    nll: list[np.ndarray] = field(default_factory=list)  # (J,) calibrated spread
    level: list[np.ndarray] = field(default_factory=list)
    nll_raw: list[np.ndarray] = field(default_factory=list)  # (J,) the model's own spread
    level_raw: list[np.ndarray] = field(default_factory=list)


def horizon_steps(dt: float, horizons=HORIZONS_S) -> list[int]:
    return [max(1, int(round(h / dt))) for h in horizons]


def _ade_fde(err: np.ndarray, covered: np.ndarray, n: int) -> tuple[float, float]:
    c = covered[:n]
    if not c.any():
        return math.nan, math.nan
    e = err[:n][c]
    return float(e.mean()), float(e[-1])


def record(queries: list[Query], predictions: list[Prediction], calibration: SpreadCalibration | None,
           dt: float) -> ForecastRecord:
    """Score each query's prediction (``calibration`` None: the prediction's spread is used as it
    is, the baselines' fitted one)."""
    rec = ForecastRecord()
    hsteps = horizon_steps(dt)
    for q, p in zip(queries, predictions):
        mix = np.einsum("g,gja->ja", p.weights, p.means)
        per_goal = np.linalg.norm(p.means - q.truth[None], axis=-1)  # (G, J)
        rec.fraction.append(q.fraction)
        rec.covered.append(q.covered)
        rec.error.append(np.linalg.norm(mix - q.truth, axis=-1))
        if calibration is not None:  # a goal model: its best goal's and its MAP goal's paths too
            rec.error_map.append(per_goal[int(np.argmax(p.weights))])
            best = [min((_ade_fde(row, q.covered, n) for row in per_goal), key=lambda af: af[0]) for n in hsteps]
            rec.min_ade.append(np.array([b[0] for b in best]))
            rec.min_fde.append(np.array([b[1] for b in best]))
        c = q.covered
        raw = None if calibration is None else p.cov + COVARIANCE_FLOOR_M ** 2 * np.eye(3)
        for cov, nll, level in ((p.cov if calibration is None else calibration.apply(p.cov, p.progress), rec.nll, rec.level),
                                (raw, rec.nll_raw, rec.level_raw)):
            if cov is None:
                continue
            full_nll = np.full(len(c), np.nan)
            full_level = np.full(len(c), np.nan)
            full_nll[c] = -mixture_logpdf(q.truth[c], p.weights, p.means[:, c], cov[:, c])
            full_level[c] = hpd_level(q.truth[c], p.weights, p.means[:, c], cov[:, c])
            nll.append(full_nll)
            level.append(full_level)
    return rec


def summarise(rec: ForecastRecord, n_fractions: int, dt: float) -> dict:
    """The ``forecast`` block of one forecaster: ``measure -> {horizon: [value per fraction]}``
    (NaN where no query covers a step), ``n`` queries per fraction, and ``ade_by_lookahead``:
    per fraction, the ADE up to each step (the PNG's curves)."""
    hsteps = horizon_steps(dt)
    frac = np.asarray(rec.fraction)
    cov = np.asarray(rec.covered) if rec.covered else np.zeros((0, 0), bool)
    out: dict = {"n_queries": [int(np.sum(frac == f)) for f in range(n_fractions)]}

    def per_query(arrays, n, kind):
        vals = []
        for a, c in zip(arrays, cov):
            c = c[:n] & ~np.isnan(a[:n])
            if not c.any():
                vals.append(math.nan)
            elif kind == "mean":
                vals.append(float(np.mean(a[:n][c])))
            else:
                vals.append(float(a[:n][c][-1]))
        return np.asarray(vals)

    def by_fraction(values: np.ndarray) -> list[float]:
        res = []
        for f in range(n_fractions):
            v = values[frac == f] if len(values) else np.zeros(0)
            v = v[~np.isnan(v)]
            res.append(float(v.mean()) if v.size else math.nan)
        return res

    def pointwise(arrays, n, transform):
        """Mean over covered (query, step) points up to step n, per fraction."""
        res = []
        for f in range(n_fractions):
            pts = [transform(a[:n][c[:n]]) for a, c, g in zip(arrays, cov, frac) if g == f]
            pts = np.concatenate(pts) if pts else np.zeros(0)
            pts = pts[~np.isnan(pts)]
            res.append(float(pts.mean()) if pts.size else math.nan)
        return res

    measures: dict[str, dict[str, list[float]]] = {}
    for h, n in zip(HORIZONS_S, hsteps):
        key = f"{h:g}"
        measures.setdefault("ade_m", {})[key] = by_fraction(per_query(rec.error, n, "mean"))
        measures.setdefault("fde_m", {})[key] = by_fraction(per_query(rec.error, n, "final"))
        if rec.min_ade:
            i = hsteps.index(n)
            measures.setdefault("min_ade_m", {})[key] = by_fraction(np.asarray([m[i] for m in rec.min_ade]))
            measures.setdefault("min_fde_m", {})[key] = by_fraction(np.asarray([m[i] for m in rec.min_fde]))
            measures.setdefault("map_ade_m", {})[key] = by_fraction(per_query(rec.error_map, n, "mean"))
            measures.setdefault("map_fde_m", {})[key] = by_fraction(per_query(rec.error_map, n, "final"))
        measures.setdefault("nll_nats", {})[key] = by_fraction(per_query(rec.nll, n, "mean"))
        for level in COVERAGE_LEVELS:
            measures.setdefault(f"coverage_{round(100 * level)}", {})[key] = pointwise(
                rec.level, n, lambda x, level=level: (x <= level).astype(float))
        if rec.nll_raw:
            measures.setdefault("nll_raw_nats", {})[key] = by_fraction(per_query(rec.nll_raw, n, "mean"))
            for level in COVERAGE_LEVELS:
                measures.setdefault(f"coverage_{round(100 * level)}_raw", {})[key] = pointwise(
                    rec.level_raw, n, lambda x, level=level: (x <= level).astype(float))
    out.update(measures)
    steps = max(hsteps)
    out["ade_by_lookahead"] = {
        "lookahead_s": (dt * np.arange(1, steps + 1)).tolist(),
        "ade_m": [[by_fraction(per_query(rec.error, n, "mean"))[f] for n in range(1, steps + 1)]
                  for f in range(n_fractions)],
    }
    return out


#: The measures :func:`served_measures` reports, by the key they have in :func:`summarise`.
SERVED_MEASURES = {"nll_nats": "nll_served_nats", "coverage_50": "coverage_50_served",
                   "coverage_90": "coverage_90_served"}


def served_measures(queries: list[Query], predictions: list[Prediction], spread: SpreadCalibration | None,
                    n_fractions: int, dt: float) -> dict:
    """NLL and coverage with the spread the model file carries, the one the daemon serves
    (``nll_served_nats``, ``coverage_50_served``, ``coverage_90_served``); {} without one. The
    evaluation's own calibration is fitted on its calibration episodes; the model's was fitted
    when it was trained, on the reaches its training had, so this measures the served spread on
    the test people as they come."""
    if spread is None:
        return {}
    s = summarise(record(queries, predictions, spread, dt), n_fractions, dt)
    return {served: s[key] for key, served in SERVED_MEASURES.items()}


def _scored(calib_q: list[Query], test_q: list[Query], predict: Callable[[Query], Prediction],
            served: SpreadCalibration | None, steps: int, n_fractions: int, dt: float, inflation: float = 1.0) -> dict:
    """One model's forecast summary (``steps`` look-ahead steps of ``dt``): its spread calibrated
    on ``calib_q`` (the scales times ``inflation``), scored on ``test_q``, with the measures of the
    spread its model file carries (``served``) beside them."""
    calibration = fit_spread_calibration(calib_q, [predict(q) for q in calib_q], steps, inflation=inflation)
    preds = [predict(q) for q in test_q]
    summary = summarise(record(test_q, preds, calibration, dt), n_fractions, dt)
    summary["spread_calibration"] = {**calibration.to_dict(), "inflation": float(inflation)}
    summary.update(served_measures(test_q, preds, served, n_fractions, dt))
    return summary


# ---------------------------------------------------------------------------------------------
# The whole evaluation


def evaluate_forecasts(predictors: dict, train: Dataset, calibration_episodes: list[Episode], test: Dataset,
                       test_episodes: list[Episode], fractions=FORECAST_FRACTIONS, calibration_source: str = "valid",
                       log: Callable[[str], None] = lambda line: None, spread_inflation: float = 1.0) -> dict | None:
    """The ``forecast`` block of ``intentd eval``'s JSON: every predictor that forecasts, and the
    three baselines, scored at ``fractions`` (only those below 1: at 1 nothing is left to forecast).
    ``spread_inflation``: the factor on the inverse-LQR forecasts' fitted scales
    (:func:`spread_inflation`; the grid forecasts and the baselines take none). None when no
    predictor forecasts."""
    forecasting = {n: p for n, p in predictors.items() if forecaster_of(p) is not None}
    grids = {n: p for n, p in predictors.items() if forecaster_of(p) is None and grid_forecaster_of(p) is not None}
    fractions = [float(f) for f in fractions if f < 1.0]
    if not (forecasting or grids) or not fractions or not calibration_episodes:
        return None
    if forecasting:
        first = forecaster_of(next(iter(forecasting.values())))
        dt, smoothing = float(first.dt), first.smoothing
    else:  # grid models alone: the daemon's forecast step, the default track for the baselines
        from intentd.daemon.model.grid_predictor import ServedGridModel

        dt, smoothing = ServedGridModel.FORECAST_STEP_S, Smoothing()
    steps = max(horizon_steps(dt))
    calib_q = make_queries(train, calibration_episodes, fractions, dt, smoothing, steps)
    test_q = make_queries(test, test_episodes, fractions, dt, smoothing, steps)
    block: dict = {
        "fractions": fractions, "horizons_s": list(HORIZONS_S), "dt_s": dt,
        "coverage_levels": list(COVERAGE_LEVELS),
        "calibration": {"source": calibration_source, "episodes": len(calibration_episodes),
                        "queries": len(calib_q)},
        "methods": {}, "baselines": {},
    }
    for name, predictor in forecasting.items():
        model = forecaster_of(predictor)
        if float(model.dt) != dt or model.smoothing != smoothing:  # another grid: queries of its own
            cq = make_queries(train, calibration_episodes, fractions, float(model.dt), model.smoothing, steps)
            tq = make_queries(test, test_episodes, fractions, float(model.dt), model.smoothing, steps)
        else:
            cq, tq = calib_q, test_q
        log(f"eval: {name}: forecast on {len(cq)} calibration and {len(tq)} test cuts")
        block["methods"][name] = _scored(cq, tq, lambda q, p=predictor: model_prediction(p, q, steps),
                                         served_spread(predictor), steps, len(fractions), float(model.dt),
                                         spread_inflation)
    for name, predictor in grids.items():  # the served grid forecast, on the same cuts
        log(f"eval: {name}: forecast on {len(calib_q)} calibration and {len(test_q)} test cuts")
        block["methods"][name] = _scored(calib_q, test_q, lambda q, p=predictor: grid_prediction(p, q, steps, dt),
                                         grid_forecaster_of(predictor).spread, steps, len(fractions), dt)
    duration = duration_model(train, calibration_episodes)
    calib_paths = [{**baseline_paths(q, dt, steps, duration), **reference_paths(q, dt, steps)} for q in calib_q]
    test_paths = [{**baseline_paths(q, dt, steps, duration), **reference_paths(q, dt, steps)} for q in test_q]
    block["references"] = {}
    for kind, names in (("baselines", BASELINES), ("references", REFERENCES)):
        for name in names:
            var = isotropic_spread(calib_q, [p[name] for p in calib_paths], steps)
            cov = var[:, None, None] * np.eye(3)
            preds = [Prediction(np.ones(1), p[name][None], cov[None]) for p in test_paths]
            summary = summarise(record(test_q, preds, None, dt), len(fractions), dt)
            summary["spread_sigma_m"] = np.sqrt(var).tolist()
            block[kind][name] = summary
    block["baselines"]["minimum_jerk"]["duration_model"] = {"a": duration[0], "b": duration[1]}
    block["goals"] = forecast_goals(block)
    return block


#: The forecast's goals (README, "The hand-path forecast"), at :data:`GOAL_HORIZON_S`: ADE at
#: least 30% below constant velocity's; the 90% region's coverage within [0.85, 0.95]; NLL below
#: every baseline's. And the goal proposed where the first is out of reach: at least 30% below
#: constant velocity where the oracle reference is at least 50% below it, elsewhere no worse.
GOAL_HORIZON_S = 0.5
GOAL_ADE_GAIN = -0.30
GOAL_ORACLE_GAIN = -0.50
GOAL_COVERAGE_90 = (0.85, 0.95)


def forecast_goals(block: dict, horizon_s: float = GOAL_HORIZON_S) -> dict:
    """Per forecasting method, per fraction: which of the forecast's goals it meets at
    ``horizon_s`` (the ``goals`` entry of the ``forecast`` block). ``ade_vs_constant_velocity``
    and ``oracle_vs_constant_velocity`` are relative changes (``ade / ade_cv - 1``);
    ``best_baseline_nll`` the lowest baseline NLL. A goal is None where a measure is missing (no
    query reaches that far, or no oracle reference)."""
    key = f"{horizon_s:g}"
    cv = block["baselines"]["constant_velocity"]["ade_m"][key]
    oracle = block.get("references", {}).get("oracle_minimum_jerk", {}).get("ade_m", {}).get(key)
    baseline_nll = [[b["nll_nats"][key][f] for b in block["baselines"].values()] for f in range(len(cv))]

    def finite(*xs) -> bool:
        return all(x is not None and math.isfinite(x) for x in xs)

    out = {"horizon_s": horizon_s, "ade_gain": GOAL_ADE_GAIN, "oracle_gain": GOAL_ORACLE_GAIN,
           "coverage_90": list(GOAL_COVERAGE_90), "methods": {}}
    for name, m in block["methods"].items():
        rows = {k: [] for k in ("ade_vs_constant_velocity", "ade", "oracle_vs_constant_velocity", "proposed",
                                "coverage_90", "coverage", "nll", "best_baseline_nll")}
        for f in range(len(cv)):
            ade, cov, nll = m["ade_m"][key][f], m["coverage_90"][key][f], m["nll_nats"][key][f]
            gain = ade / cv[f] - 1.0 if finite(ade, cv[f]) and cv[f] > 0 else None
            ref = oracle[f] / cv[f] - 1.0 if oracle is not None and finite(oracle[f], cv[f]) and cv[f] > 0 else None
            best = min((b for b in baseline_nll[f] if finite(b)), default=None)
            rows["ade_vs_constant_velocity"].append(gain)
            rows["ade"].append(None if gain is None else bool(gain <= GOAL_ADE_GAIN))
            rows["oracle_vs_constant_velocity"].append(ref)
            rows["proposed"].append(None if gain is None or ref is None else
                                    bool(gain <= (GOAL_ADE_GAIN if ref <= GOAL_ORACLE_GAIN else 0.0)))
            rows["coverage_90"].append(cov if finite(cov) else None)
            rows["coverage"].append(None if not finite(cov) else bool(GOAL_COVERAGE_90[0] <= cov <= GOAL_COVERAGE_90[1]))
            rows["nll"].append(None if not finite(nll, best) else bool(nll < best))
            rows["best_baseline_nll"].append(best)
        out["methods"][name] = rows
    return out


# ---------------------------------------------------------------------------------------------
# Report and plot


def _fmt(v, percent=False) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{100 * v:.0f}" if percent else f"{v:.3f}"


def markdown_section(block: dict | None) -> list[str]:
    """Lines of the report's forecast section (nothing when no method forecasts)."""
    if not block:
        return []
    heads = " | ".join(f"{round(100 * f)}%" for f in block["fractions"])
    cal = block["calibration"]
    # the factor the inverse-LQR methods' scales carry (each method's own record; grids take none)
    widened = max((m.get("spread_calibration", {}).get("inflation", 1.0) for m in block["methods"].values()),
                  default=1.0)
    lines = [
        "", "## Hand-path forecast", "",
        f"At each fraction the forecast from the newest grid state is compared with the recorded hand "
        f"{', '.join(f'{h:g}' for h in block['horizons_s'])} s ahead (cut at the reach's end). ADE / FDE: "
        "mean / final distance of the mixture mean (m); minADE: best goal's mean; MAP ADE: the most "
        "probable goal's mean; NLL: -log density of the truth under the mixture (nats, m^-3); "
        "coverage: % of points inside the 50% / 90% highest-density region (calibrated: 50 / 90). "
        f"Spreads calibrated on {cal['episodes']} `{cal['source']}` episodes ({cal['queries']} cuts): "
        "a scale per step and reach-progress quartile for the models"
        + (f", the inverse-LQR ones widened {widened:g}x as the one training person's reaches"
           if widened != 1.0 else "")
        + " (raw = the model's own covariance; served = "
        "the calibration its model file carries, fitted when it was trained), a fitted isotropic "
        "Gaussian for the baselines (constant velocity / acceleration from the same smoothed track; "
        "minimum jerk to the goal nearest the heading; oracle_minimum_jerk, a reference and not a forecaster, "
        "knows the reach's last position and remaining time).",
    ]
    rows = [("ade_m", "ADE (m)", False), ("fde_m", "FDE (m)", False), ("min_ade_m", "minADE (m)", False),
            ("map_ade_m", "MAP ADE (m)", False), ("nll_nats", "NLL (nats)", False),
            ("coverage_50", "Coverage 50 (%)", True), ("coverage_90", "Coverage 90 (%)", True),
            ("nll_raw_nats", "NLL, raw spread", False), ("coverage_90_raw", "Coverage 90, raw (%)", True),
            ("nll_served_nats", "NLL, served spread", False), ("coverage_90_served", "Coverage 90, served (%)", True)]
    everyone = {**block["methods"], **block["baselines"], **block.get("references", {})}
    for h in block["horizons_s"]:
        key = f"{h:g}"
        lines += ["", f"**Look-ahead {key} s**", "", f"| Forecaster | Measure | {heads} |",
                  "|---|---|" + "---|" * len(block["fractions"])]
        for name, s in everyone.items():
            first = True
            for measure, title, percent in rows:
                if measure not in s:
                    continue
                cells = " | ".join(_fmt(v, percent) for v in s[measure][key])
                lines.append(f"| {name if first else ''} | {title} | {cells} |")
                first = False
    return lines + _goal_lines(block.get("goals"), heads, len(block["fractions"]))


def _goal_lines(goals: dict | None, heads: str, n: int) -> list[str]:
    """The report's table of the forecast's goals (:func:`forecast_goals`)."""
    if not goals or not goals["methods"]:
        return []

    def mark(v) -> str:
        return "-" if v is None else "met" if v else "missed"

    def pct(v) -> str:
        return "-" if v is None else f"{100 * v:+.0f}%"

    lo, hi = goals["coverage_90"]
    lines = ["", f"**Goals at {goals['horizon_s']:g} s** (ADE at least {-100 * goals['ade_gain']:.0f}% below "
             f"constant velocity's; proposed: that where the oracle reference is at least "
             f"{-100 * goals['oracle_gain']:.0f}% below it, elsewhere no worse; 90% coverage within "
             f"{100 * lo:.0f}-{100 * hi:.0f}%; NLL below every baseline's)", "",
             f"| Forecaster | Goal | {heads} |", "|---|---|" + "---|" * n]
    for name, g in goals["methods"].items():
        rows = [("ADE vs constant velocity", [pct(v) for v in g["ade_vs_constant_velocity"]]),
                ("ADE goal", [mark(v) for v in g["ade"]]),
                ("oracle vs constant velocity", [pct(v) for v in g["oracle_vs_constant_velocity"]]),
                ("proposed ADE goal", [mark(v) for v in g["proposed"]]),
                ("coverage 90", [_fmt(v, True) for v in g["coverage_90"]]),
                ("coverage goal", [mark(v) for v in g["coverage"]]),
                ("NLL goal", [mark(v) for v in g["nll"]])]
        for k, (title, cells) in enumerate(rows):
            lines.append(f"| {name if k == 0 else ''} | {title} | {' | '.join(cells)} |")
    return lines


def write_plot(block: dict | None, directory: Path) -> dict[str, Path]:
    """ADE against look-ahead, one panel per fraction, every forecaster; {title: path}."""
    if not block:
        return {}
    from intentd.tools.plots import _save
    from matplotlib.figure import Figure

    fractions = block["fractions"]
    fig = Figure(figsize=(3.2 * len(fractions), 3.4))
    everyone = {**block["methods"], **block["baselines"], **block.get("references", {})}
    for f, frac in enumerate(fractions):
        ax = fig.add_subplot(1, len(fractions), f + 1)
        for i, (name, s) in enumerate(everyone.items()):
            curve = s["ade_by_lookahead"]
            ax.plot(curve["lookahead_s"], np.asarray(curve["ade_m"][f], dtype=float) * 100,
                    "-" if name in block["methods"] else "--" if name in block["baselines"] else ":",
                    color=f"C{i % 10}", label=name)
        ax.set_title(f"{round(100 * frac)}% of the reach seen", fontsize=9)
        ax.set_xlabel("look-ahead (s)")
        if f == 0:
            ax.set_ylabel("ADE of the mean path (cm)")
            ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return {"Forecast ADE against look-ahead": _save(fig, Path(directory) / "forecast_ade.png")}
