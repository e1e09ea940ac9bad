"""A served goal model stacked with the learnt reach shape: a log-linear pool of the two posteriors.

    log P(g | s_0:i) = sum_k w_k(r_i) log P_k(g | s_0:i) + log prior(g) - log Z_i          (1)
    w_k(r) = sum_j b_j(r) exp(u_jk),           r = min(rho, RHO_MAX) / RHO_MAX               (2)
    rho_i = (distance travelled by sample i) / scale                                         (3)

``P_1`` the base model's posterior under its own prior (an inverse-LQR, grid or MEDIRL model),
``P_2`` the reach shape's (:mod:`~.reach_shape_model`), ``scale`` the mean distance from the
reach's first sample to the goals (``CueTrack.travelled``, the cue pool's progress), ``b_j`` the
hat functions of linear interpolation over the knots ``r_j``, and the prior the external one (the
gaze prior, Mitra eq. 2) or uniform. A component's probability of exactly zero is read as the
smallest normal double's logarithm (about -708), so that one component's certainty cannot veto
the other's evidence with an infinity. How the weights ``u`` are learnt (stacked generalisation on
people the components never saw) is ``intentd.tools.pooled_predictor``'s; this module is the
pool as a model file stores it and the daemon serves it.

The base model carries what the pool does not: its states, its forecast (mixed by the pooled
posterior), its serving limits and, unless the pool carries a spread calibrated for its own
weights (``forecast_spread``), its forecast spread. A pooled model does not adapt a
person's time scale (the reach shape's durations are already integrated over).
"""
from __future__ import annotations

import math

import numpy as np

from intentd.daemon.model.cues import RHO_MAX, CueTrack
from intentd.daemon.model.posterior import Forecast, Prior
from intentd.daemon.model.predictor import fuse_prior, normalise_log
from intentd.daemon.model.reach_shape_model import ReachShapeModel, ReachShapeScorer
from intentd.daemon.model.served import ServedModel, ServedPosterior, served_model
from intentd.daemon.model.spread import SpreadCalibration

__all__ = ["KNOTS", "PooledGoalModel", "PooledPosterior", "ServedPooled", "knot_basis", "log_floored",
           "pool_weights"]

#: The progress shares at which the weights are free (eq. 2); linear between them.
KNOTS = (0.0, 1.0)
#: log of the smallest normal double: a component's zero probability, read as a finite evidence.
LOG_TINY = math.log(np.finfo(float).tiny)


def knot_basis(share: np.ndarray, knots: tuple[float, ...]) -> np.ndarray:
    """(N, J) hat functions of the piecewise-linear interpolation over ``knots`` (increasing, from
    0 to 1) at the progress shares (N,): row n holds the two weights that eq. 2 puts on the knots
    around ``share[n]``."""
    knots_ = np.asarray(knots, dtype=float)
    return np.stack([np.interp(share, knots_, np.eye(len(knots_))[j]) for j in range(len(knots_))], axis=1)


def pool_weights(theta: np.ndarray, share: np.ndarray, knots: tuple[float, ...] = KNOTS) -> np.ndarray:
    """(N, K) weights of eq. 2 at progress shares (N,), from ``theta`` = the (J, K) log weights
    ``u_jk`` at the knots, flattened knot by knot (two knots: the K weights at the start, then the
    K after ``RHO_MAX`` scales)."""
    log_w = np.asarray(theta, dtype=float).reshape(len(knots), -1)
    return knot_basis(np.atleast_1d(np.asarray(share, dtype=float)), knots) @ np.exp(log_w)


def log_floored(proba) -> np.ndarray:
    """``log P`` with a zero read as :data:`LOG_TINY` (module docstring)."""
    with np.errstate(divide="ignore"):
        return np.maximum(np.log(np.asarray(proba, dtype=float)), LOG_TINY)


def check_knots(knots) -> tuple[float, ...]:
    """Eq. 2's knots, validated: increasing from 0 to 1."""
    knots = tuple(float(k) for k in knots)
    if len(knots) < 2 or knots[0] != 0.0 or knots[-1] != 1.0 or np.any(np.diff(knots) <= 0):
        raise ValueError(f"pool.knots: must increase from 0 to 1, got {list(knots)}")
    return knots


def check_pool(knots, log_weights, components: int) -> tuple[tuple[float, ...], np.ndarray]:
    """The knots and log weights of eq. 2, validated: knots increasing from 0 to 1, one finite log
    weight per knot and component."""
    knots = check_knots(knots)
    theta = np.asarray(log_weights, dtype=float).ravel()
    if theta.size != len(knots) * components or not np.all(np.isfinite(theta)):
        raise ValueError(f"pool.log_weights: expected {len(knots) * components} finite numbers "
                         f"({len(knots)} knots x {components} components), found {theta.size}")
    return knots, theta


class PooledGoalModel:
    """A base goal model and the reach shape pooled by eq. 1: ``predict_proba(episode, goals, *,
    prior=None, **person)`` (T, G), and the model file's ``kind = "pooled"`` (``to_dict``,
    ``from_dict``). ``log_weights`` is ``theta`` of :func:`pool_weights`, components in the order
    (base, reach shape)."""

    kind = "pooled"

    def __init__(self, base, shape: ReachShapeModel, knots=KNOTS, log_weights=(0.0, 0.0, 0.0, 0.0),
                 training: dict | None = None, spread: SpreadCalibration | None = None):
        self.base, self.shape = base, shape
        self.knots, self.log_weights = check_pool(knots, log_weights, 2)
        self.training = dict(training or {})
        # the forecast spread calibrated for the pool's own weights (None: the base's own is served)
        self.spread = spread
        # a person's rest reaches the base when it anchors on the person (the grid models' detour)
        self.anchor = getattr(base, "anchor", None)

    def predict_proba(self, episode, goals, *, prior: np.ndarray | None = None, **person) -> np.ndarray:
        positions = np.asarray(goals.positions, dtype=float)
        t, hand = np.asarray(episode.t, dtype=float), np.asarray(episode.hand, dtype=float)
        base = log_floored(self.base.predict_proba(episode, goals, **person))
        shape = log_floored(normalise_log(ReachShapeScorer(self.shape, positions).rows(t, hand)))
        track = CueTrack()
        travelled = np.empty(len(t))
        for i in range(len(t)):
            track.push(t[i], hand[i])
            travelled[i] = track.travelled(positions)
        weights = pool_weights(self.log_weights, np.minimum(travelled, RHO_MAX) / RHO_MAX, self.knots)
        return fuse_prior(weights[:, :1] * base + weights[:, 1:] * shape, prior)

    def to_dict(self) -> dict:
        return {"format": "intentd-model", "version": 1, "kind": "pooled", "base": self.base.to_dict(),
                "reach_shape": self.shape.to_dict(),
                "pool": {"knots": list(self.knots), "log_weights": [float(v) for v in self.log_weights],
                         "components": ["base", "reach_shape"]},
                "training": self.training,
                **({} if self.spread is None else {"forecast_spread": self.spread.to_dict()})}

    @classmethod
    def from_dict(cls, d: dict, base) -> "PooledGoalModel":
        """From a validated model dict, its ``base`` already loaded (the loader maps kinds)."""
        pool = d.get("pool")
        if not isinstance(pool, dict) or "knots" not in pool or "log_weights" not in pool:
            raise ValueError("pool: expected an object with knots and log_weights")
        if pool.get("components", ["base", "reach_shape"]) != ["base", "reach_shape"]:
            raise ValueError("pool.components: expected [\"base\", \"reach_shape\"]")
        for name in ("knots", "log_weights"):
            if not isinstance(pool[name], list) or not all(type(v) in (int, float) for v in pool[name]):
                raise ValueError(f"pool.{name}: expected a list of numbers")
        spread = d.get("forecast_spread")
        return cls(base, ReachShapeModel.from_dict(d.get("reach_shape")), pool["knots"], pool["log_weights"],
                   d.get("training") if isinstance(d.get("training"), dict) else {},
                   None if spread is None else SpreadCalibration.from_dict(spread))


class PooledPosterior:
    """Eq. 1 over one goal set, per sample: the base model's posterior (its states through
    :meth:`update`, its cues through :meth:`observe`), the reach shape's evidence and the progress
    (:meth:`observe`, every sample). Shapes: (G,)."""

    prior = Prior()  # the pool's own goal prior is uniform; an external one arrives by set_prior

    def __init__(self, model: PooledGoalModel, base: ServedPosterior, goal_positions: np.ndarray):
        self.model, self.base = model, base
        self.goals = np.asarray(goal_positions, dtype=float).reshape(-1, 3)
        self.shape = ReachShapeScorer(model.shape, self.goals)
        self.track = CueTrack()
        self.external: np.ndarray | None = None
        self._cached: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return self.base.steps

    def reset(self, goal_positions: np.ndarray | None = None) -> None:
        if goal_positions is not None:
            self.goals = np.asarray(goal_positions, dtype=float).reshape(-1, 3)
        self.base.reset(goal_positions)
        self.shape.reset(goal_positions)
        self.track.reset()
        self._cached = None

    def observe(self, t: float, p) -> None:
        self.base.observe(t, p)
        self.shape.push(t, p)
        self.track.push(t, p)
        self._cached = None

    def update(self, state) -> np.ndarray:
        self.base.update(state)
        self._cached = None
        return self.probabilities

    def end_reach(self) -> None:
        self.base.end_reach()
        self._cached = None

    def set_prior(self, prior: np.ndarray | None) -> None:
        self.external = None if prior is None else np.asarray(prior, dtype=float)
        self._cached = None

    @property
    def weights(self) -> np.ndarray:
        """(2,): eq. 2's weights of the base and the reach shape at the progress so far."""
        share = min(self.track.travelled(self.goals), RHO_MAX) / RHO_MAX
        return pool_weights(self.model.log_weights, share, self.model.knots)[0]

    @property
    def log_likelihood(self) -> np.ndarray:
        """(G,): eq. 1's pooled score before the prior (unnormalised)."""
        return self._pooled()[0]

    @property
    def log_prior(self) -> np.ndarray:
        if self.external is None:
            return np.zeros(len(self.goals))
        with np.errstate(divide="ignore"):
            return np.log(self.external)

    @property
    def probabilities(self) -> np.ndarray:
        return self._pooled()[1]

    def _pooled(self) -> tuple[np.ndarray, np.ndarray]:
        """(score, probabilities) of eq. 1, computed once per change (a sample, a state, a prior):
        the runtime reads them more than once per sample."""
        if self._cached is None:
            w = self.weights
            shape = log_floored(normalise_log(self.shape.evidence))
            score = w[0] * log_floored(self.base.probabilities) + w[1] * shape
            self._cached = (score, normalise_log(score + self.log_prior))
        return self._cached

    def forecast(self, steps: int = 30, with_cov: bool = False, weights: np.ndarray | None = None) -> Forecast:
        """The base model's per-goal paths, mixed by the pooled posterior (or ``weights``)."""
        return self.base.forecast(steps, with_cov, self.probabilities if weights is None else weights)


def _from_base(name: str) -> property:
    return property(lambda self: getattr(self.base, name), doc=f"The base model's ``{name}``.")


class ServedPooled(ServedModel):
    """A :class:`PooledGoalModel` served: the base model's track, states, forecasts and limits, the
    pooled posterior (:class:`PooledPosterior`)."""

    kind = "pooled"

    def __init__(self, model: PooledGoalModel):
        self.model = model
        self.base = served_model(model.base)
        self.forecasts = self.base.forecasts

    def new_track(self):
        return self.base.new_track()

    def new_posterior(self, goal_positions: np.ndarray) -> PooledPosterior:
        return PooledPosterior(self.model, self.base.new_posterior(goal_positions), goal_positions)

    # what the daemon's answer path and serving limits read is the base's own
    forecast_step_s = _from_base("forecast_step_s")
    state_step_s = _from_base("state_step_s")
    horizon_mode = _from_base("horizon_mode")
    forecast_path = _from_base("forecast_path")
    horizon_lengths = _from_base("horizon_lengths")
    hypotheses = _from_base("hypotheses")
    grid_cells = _from_base("grid_cells")

    def forecast_spread(self, posterior: PooledPosterior, forecast: Forecast) -> np.ndarray | None:
        """The pool's own calibration when it has one, binned by the reach progress of the pooled
        posterior; else the base's, as the base serves it."""
        if self.model.spread is not None and forecast.cov is not None:
            return self.model.spread.for_posterior(posterior, forecast)
        return self.base.forecast_spread(posterior.base, forecast)

    def warm_up(self, forecast_steps: int) -> None:
        self.base.warm_up(forecast_steps)
