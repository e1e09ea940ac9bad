"""Grid MaxEnt IRL and MEDIRL goal predictors behind the :class:`GoalPredictor` protocol.

A :class:`GridGoalModel` holds a grid (:mod:`.grid`), Mitra's feature ingredients
(:mod:`.mitra_features`) and a reward (:mod:`.reward`): linear for kind ``"grid"``, the MLP for
kind ``"medirl"``. For a goal set it computes the feature maps, the rewards ``r_G(s)`` and soft
value iteration once, and caches them by goal positions (a few goal sets, least recently used
dropped); the policy of a step is then ``exp(r(s') + V_{k-1}(s') - V_k(s))``, O(G) per step,
so no (K, G, S, A) policy table is kept.

Posterior (Mitra eq. 2, Gaurav eq. 4): after each hand sample,

    log P(G | psi) = log p(G) + sum_j log pi~_{K-j}(a_j | c_j) - logsumexp over goals

where the sum runs over the cell steps the samples so far produced (:class:`~.grid.CellTracker`)
and ``pi~ = (1 - lapse) pi + lapse / |A(s)|`` mixes the MaxEnt policy (Mitra eq. 5) with a uniform
choice among the moves allowed at ``s``. With ``lapse = 0`` the sum is exactly Mitra eq. 8 until
the walk first enters a goal region; the lapse is the robustness a deployed model needs: hand
jitter or an overshoot past the goal row makes a step impossible under the strict model
(probability 0 for that goal, forever); with the lapse it costs ``log(lapse / |A|)`` instead.

Once the walk is inside goal G's absorbing region the reach is over under G, and the model says
nothing about what the hand does next; such steps are scored as undirected settling motion,
uniform over the allowed moves (``log 1/|A(s)|`` under G). Without this, the step or two a hand
makes on arriving would each cost G the lapse penalty and hand the posterior to a goal further
along the same line; and a walk merely passing through G's region on its way elsewhere still
loses to the goal it heads for, since directed moves score higher there than uniform ones.

Time-to-go starts at the model's horizon ``K`` and is clamped at 1 for walks longer than ``K``.

Timing (optional ``speed`` field): a cell walk alone cannot tell a near goal from a far one on
the same bearing. Each cell step therefore also adds, per goal, ``weight * log p(v | xi_G)``:
Mitra eq. 10-11 evaluated on the actual speed of the sample that caused the step, as the
pace-free ratio ``v / v_bar`` (causal speed over a chord of the grid's ``speed_chord`` and at
least its ``speed_share`` of the reach's time, :func:`~.grid.causal_speeds`, over the reach's
mean speed so far), against the
desired-speed profile at ``xi_G = X_G / D_G`` (distance to goal G over G's distance from the
reach's first sample), with the profile's own spread there
(:func:`~.mitra_features.fit_speed_emission`), mixed with a uniform lapse so that one step
costs a goal a bounded amount (:func:`~.mitra_features.speed_log_density`). The weight is chosen
on validation reaches.

Detour anchor: Mitra's distance feature (eq. 9) measures the detour from "the straight line path
from start to end of the trajectory". With ``anchor = "pooled"`` the start is one position for
everyone, the mean start of the training reaches (``features.start``). With ``anchor = "person"``
it is the person's own rest: the mean first sample of their reaches so far, the current one
included, snapped to the centre of the cell it falls in (so that a person whose rest settles in
one cell costs one soft value iteration per goal set, then look-ups; the tables are cached by goal
set and anchor). ``predict_proba(..., rest=)`` takes that mean; without it the reach's own first
sample stands in (a person's first reach). :func:`~.predictor.running_rests` gives the causal means of a
sequence of reaches, and a :class:`GridPosterior` keeps them across the reaches it is reset for.

Cues (optional ``cues`` field, our extension of the seed): the model's evidence is pooled with
the goal-relative kinematic cues of :mod:`.cues`, as the inverse-LQR model's is,

    log P(G | psi) = w(rho) L(G) + c(rho) . f(G | psi) + log p(G) - logsumexp over goals

with ``L(G)`` the sum above (walk and speed terms) and ``f`` the cues of the samples so far, read
after every sample. The weights are fitted on people the model did not train on
(``tools.train_grid.fit_grid_cues``); without the field the posterior is the one above, exactly.

Forecast (served): per goal, the expected cell path under the soft policy (Mitra eq. 5) with
its spread, timed by the training speeds of the cells it crosses, in workspace coordinates at
the served step (:meth:`GridGoalModel.forecast_paths`). The walk's own spread is the soft
policy's cell-to-cell doubt alone, far narrower than people's deviations from the path (its 90%
region held 2-15% of held-out people's positions at 0.5 s), so a trained model carries a calibration
(``forecast_spread``, :class:`~intentd.daemon.model.spread.SpreadCalibration`): per look-ahead
step and bin of :func:`walk_progress`, fitted by ``tools.train_grid.fit_grid_spread`` on reaches
the model that forecast them never trained on, and applied by
:meth:`ServedGridModel.forecast_spread`.

Model file (kinds ``grid`` and ``medirl``), beside the common header:

| field          | content                                                                    |
|----------------|----------------------------------------------------------------------------|
| `grid`         | origin, lateral and forward unit vectors (3 each), shape [nu, nv], extent [m, m], action-set name, speed_edges (m/s; [] = cells only), optional speed_chord (m: each sample's speed over the latest earlier sample that far; absent: over the last 0.1 s), optional speed_share (with it the speed is the least-squares slope over that chord and at least this share of the time since the reach's first sample; absent: the chord's two-point difference) |
| `horizon`      | steps of soft value iteration K (integer >= 1)                             |
| `goal_radius`  | absorbing goal region radius, in cells                                     |
| `lapse`        | uniform share mixed into the served policy, in [0, 1)                      |
| `reward`       | linear: theta (4), bias; mlp: hidden widths, weights and biases per layer  |
| `features`     | names, start (3), anchor ("pooled" or "person"; absent: pooled), path_scale, moments (5 per-cell maps), speed_bins (mean, mean2 per bin), low/high (4) |
| `velocity_fit` | coef of the desired-speed quadratic (eq. 10) and the Table 1 style fit report (plus the goal-conditioned profile's fit report) |
| `speed`        | optional: the goal-conditioned desired-speed profile (knots, mean, sd over xi), the weight of its per-step term and the emission's lapse (absent: 0, a normal alone) |
| `cues`         | optional: the weights of the cue pool (``cues.CueWeights``: model_weight, model_weight_travelled, features, coef, coef_travelled, and optionally arrival: speed_share, radius_m, progress_share, stop_spread_m) |
| `forecast_spread` | optional: the forecast's spread calibration (``spread.SpreadCalibration``: progress_edges over :func:`walk_progress`, scale per bin and look-ahead step, fit, level; absent: the walk's own spread is served) |
| `training`     | objective, dataset name, episodes, steps, fractions, lr, l2, final losses, seed, seconds; `grid_sweep`: how the cell size and action set were chosen (validation reaches, every candidate's cell, shape, actions, validation goal log loss and seconds, the choice, `worker_processes`: how many processes besides the trainer's trained the candidates (0: all in it), `served`: the chosen candidate or its retrain on all N training episodes when the validation person was taken out of them) |

:meth:`GridGoalModel.from_dict` checks every field (types, shapes, finiteness, ranges) and names
the one that is wrong; a model file is JSON only and nothing in it is ever executed.
"""
from __future__ import annotations

import copy
import math
from collections import OrderedDict

import numpy as np

from intentd.daemon.model.cues import CueTrack, CueWeights, pool
from intentd.daemon.model.grid import (
    CellTracker,
    GridSpec,
    causal_speeds,
    goal_objective,
    soft_value_iteration,
    trajectory_objective,
    trajectory_to_cells,
)
from intentd.daemon.model.mitra_features import (
    FEATURE_NAMES,
    MOMENT_NAMES,
    FeatureScaler,
    raw_features,
    speed_log_density,
    speed_ratios,
)
from intentd.daemon.model.posterior import Forecast, Prior
from intentd.daemon.model.predictor import normalise_log
from intentd.daemon.model.served import ServedModel
from intentd.daemon.model.spread import SpreadCalibration
from intentd.daemon.model.reward import LinearReward, MLPReward, reward_from_dict
from intentd.protocol.dataset import Episode, GoalSet

FORMAT = "intentd-model"
VERSION = 1
KINDS = {"grid": "linear", "medirl": "mlp"}
#: Where the detour of Mitra eq. 9 is measured from (module docstring, "Detour anchor").
ANCHORS = ("pooled", "person")
_CACHE_SIZE = 8
#: Slowest hand speed (m/s) the forecast's timing assumes, so every forecast reaches its goal.
MIN_FORECAST_SPEED = 0.05
#: Forecasts kept per goal set (state, time-to-go): about 10 kB each at 4 goals and 30 steps.
_FORECAST_CACHE = 2048


def detour_start(spec: GridSpec, anchor: str, pooled: np.ndarray, rest=None) -> np.ndarray:
    """(3,) where the detour of Mitra eq. 9 is measured from: the ``pooled`` training start, or
    with ``anchor = "person"`` the centre of the cell under the person's ``rest`` (3,) (the
    pooled start when no rest is known)."""
    if anchor == "pooled" or rest is None:
        return pooled
    rest = np.asarray(rest, dtype=float).reshape(1, 3)
    if not np.all(np.isfinite(rest)):
        raise ValueError(f"rest must be a finite 3-vector, got {rest.ravel()!r}")
    return spec.centres(spec.to_states(rest))[0]


def _goal_positions(goals) -> np.ndarray:
    pos = goals.positions if isinstance(goals, GoalSet) else goals
    pos = np.asarray(pos, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) == 0:
        raise ValueError(f"goals must be a GoalSet or a (G, 3) array, got shape {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("goal positions must be finite")
    return pos


def _log_prior(prior, n_samples: int | None, n_goals: int) -> np.ndarray:
    """(G,) or (T, G) log prior from None / (G,) / (T, G) non-negative weights (each row
    normalised); a row of zeros is an error."""
    if prior is None:
        return np.full(n_goals, -math.log(n_goals))
    p = np.asarray(prior, dtype=float)
    if p.shape not in ((n_goals,), (n_samples, n_goals)):
        raise ValueError(f"prior must have shape ({n_goals},) or ({n_samples}, {n_goals}), got {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < 0):
        raise ValueError("prior must be finite and non-negative")
    total = p.sum(axis=-1, keepdims=True)
    if np.any(total <= 0):
        raise ValueError("every prior row needs a positive entry")
    with np.errstate(divide="ignore"):
        return np.log(p / total)


def _posterior(log_lik: np.ndarray, log_prior: np.ndarray) -> np.ndarray:
    """Bayes (Mitra eq. 2). Where likelihood and prior exclude every goal (possible only with
    lapse 0), the prior alone is returned rather than NaN."""
    joint = log_lik + log_prior
    if joint.ndim == 1:  # the per-sample path: as few numpy calls as possible
        top = joint.max()
        if top == -np.inf:
            joint, top = log_prior, log_prior.max()
        p = np.exp(joint - top)
        return p / p.sum()
    dead = ~np.any(np.isfinite(joint), axis=-1, keepdims=True)
    joint = np.where(dead, np.broadcast_to(log_prior, joint.shape), joint)
    return normalise_log(joint, axis=-1)


def _checked_speed(d) -> dict:
    """The ``speed`` field: the desired-speed profile (``knots``, ``mean``, ``sd`` > 0, equal
    lengths >= 2, knots increasing; :func:`~.mitra_features.fit_speed_emission`) and the
    ``weight`` >= 0 of the per-step speed term."""
    if not isinstance(d, dict) or not {"knots", "mean", "sd", "weight"} <= set(d):
        raise ValueError("speed: expected an object with knots, mean, sd and weight")
    out = {}
    for key in ("knots", "mean", "sd"):
        v = d[key]
        if not (isinstance(v, (list, tuple, np.ndarray)) and len(v) >= 2
                and all(isinstance(c, (int, float, np.floating)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
            raise ValueError(f"speed.{key}: expected a list of at least two finite numbers")
        out[key] = np.asarray(v, dtype=float)
    if not len(out["knots"]) == len(out["mean"]) == len(out["sd"]):
        raise ValueError("speed: knots, mean and sd must have the same length")
    if np.any(np.diff(out["knots"]) <= 0) or np.any(out["sd"] <= 0):
        raise ValueError("speed: knots must increase and sd must be positive")
    w = d["weight"]
    if not isinstance(w, (int, float)) or isinstance(w, bool) or not math.isfinite(w) or w < 0:
        raise ValueError(f"speed.weight: expected a finite number >= 0, got {w!r}")
    out["weight"] = float(w)
    lapse = d.get("lapse", 0.0)  # absent: the pure normal of the files written before the lapse
    if not isinstance(lapse, (int, float)) or isinstance(lapse, bool) or not (0.0 <= lapse < 1.0):
        raise ValueError(f"speed.lapse: expected a number in [0, 1), got {lapse!r}")
    out["lapse"] = float(lapse)
    return out


def _speed_terms(speed_model: dict, tab: dict, reach: np.ndarray, u, v, speed) -> np.ndarray:
    """``weight * log p(v | xi_G)`` of a cell step: Mitra eq. 10-11 on the speed ratio ``speed``
    (:func:`~.mitra_features.speed_ratios`) of the sample that caused it, at in-plane position
    (u, v), with ``xi_G = X_G / D_G`` (``reach`` = D, (G,)); (G,) for scalars, (n, G) for (n,)
    arrays; 0 where the ratio is NaN (too early in the reach)."""
    u, v, speed = (np.asarray(x, dtype=float)[..., None] for x in (u, v, speed))
    du, dv = u - tab["goal_u"], v - tab["goal_v"]
    xi = np.sqrt(du * du + dv * dv) / reach
    with np.errstate(invalid="ignore"):
        out = speed_model["weight"] * speed_log_density(speed_model["knots"], speed_model["mean"], speed_model["sd"],
                                                        xi, speed, speed_model["lapse"])
    return np.where(np.isnan(speed), 0.0, out)  # no ratio yet: no speed evidence


def walk_progress(steps: int, horizon: int) -> float:
    """The share of the model's horizon ``K`` a walk of ``steps`` cell steps has used,
    ``min(steps / K, 1)``: the reach progress a grid forecast's spread calibration is binned by
    (known live; the inverse-LQR model's counterpart is ``spread.reach_progress``)."""
    return min(int(steps) / max(int(horizon), 1), 1.0)


class GridGoalModel:
    """Goal predictor on a grid MDP with a learnt state reward (Mitra section 2; Gaurav 3.1)."""

    def __init__(
        self,
        kind: str,
        spec: GridSpec,
        reward: LinearReward | MLPReward,
        *,
        start: np.ndarray,
        moments: np.ndarray,
        velocity: dict,
        scaler: FeatureScaler,
        bin_moments: np.ndarray | None = None,
        path_scale: float = 0.1,
        horizon: int = 60,
        goal_radius: float = 1.0,
        lapse: float = 0.01,
        speed: dict | None = None,
        anchor: str = "pooled",
        cues: CueWeights | None = None,
        spread: SpreadCalibration | None = None,
        training: dict | None = None,
    ):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
        if reward.kind != KINDS[kind]:
            raise ValueError(f"kind {kind!r} needs a {KINDS[kind]} reward, got {reward.kind}")
        if reward.n_features != len(FEATURE_NAMES):
            raise ValueError(f"reward expects {reward.n_features} features, the model has {len(FEATURE_NAMES)}")
        if not (0.0 <= lapse < 1.0):
            raise ValueError(f"lapse must lie in [0, 1), got {lapse}")
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        if not path_scale > 0:
            raise ValueError(f"path_scale must be positive, got {path_scale}")
        if not goal_radius >= 0:
            raise ValueError(f"goal_radius must be non-negative, got {goal_radius}")
        if anchor not in ANCHORS:
            raise ValueError(f"anchor must be one of {ANCHORS}, got {anchor!r}")
        self.anchor = anchor
        self.cues = cues
        self.spread = spread
        self.kind = kind
        self.spec = spec
        self.reward = reward
        self.start = np.asarray(start, dtype=float).reshape(3)
        self.moments = np.asarray(moments, dtype=float)
        if self.moments.shape != (len(MOMENT_NAMES), spec.n_cells):
            raise ValueError(f"moments must be {(len(MOMENT_NAMES), spec.n_cells)}, got {self.moments.shape}")
        self.bin_moments = None if spec.n_speeds == 1 else np.asarray(bin_moments, dtype=float)
        if self.bin_moments is not None and self.bin_moments.shape != (2, spec.n_speeds):
            raise ValueError(f"bin_moments must be (2, {spec.n_speeds}), got {self.bin_moments.shape}")
        self.velocity = velocity
        self.velocity_coef = np.asarray(velocity["coef"], dtype=float)
        self.scaler = scaler
        self.path_scale = float(path_scale)
        self.horizon = int(horizon)
        self.goal_radius = float(goal_radius)
        self.lapse = float(lapse)
        self.speed = None if speed is None else _checked_speed(speed)
        self.training = dict(training or {})
        self.next_state, self.valid = spec.transitions()
        self._n_valid = self.valid.sum(axis=1)
        self._cache: OrderedDict[bytes, dict] = OrderedDict()

    def with_cues(self, cues: CueWeights | None) -> "GridGoalModel":
        """A copy serving ``cues`` (None: its evidence alone), everything else shared: the reward,
        the grid and the cached tables, which do not depend on the cues."""
        other = copy.copy(self)
        other.cues = cues
        return other

    # ------------------------------------------------------------------ model maths
    def detour_start(self, rest=None) -> np.ndarray:
        """(3,) this model's detour start for a person at ``rest`` (:func:`detour_start`)."""
        return detour_start(self.spec, self.anchor, self.start, rest)

    def features(self, goal_positions: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """(G, S, 4) normalised Mitra features (section 2.2) for a goal set, the detour measured
        from ``start`` (3,) (default: the pooled training start)."""
        raw = raw_features(self.spec, self.moments, self.velocity_coef, self.start if start is None else start,
                           goal_positions, self.path_scale, self.bin_moments)
        return self.scaler.transform(raw)

    def rewards(self, goal_positions: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """(G, S) goal-conditioned rewards ``r_G(s) = g(f_G(s), w)``."""
        X = self.features(goal_positions, start)
        G, S, d = X.shape
        return self.reward(X.reshape(G * S, d)).reshape(G, S)

    def goal_mask(self, goal_positions: np.ndarray) -> np.ndarray:
        return self.spec.goal_mask(goal_positions, self.goal_radius)

    def tables(self, goals, start: np.ndarray | None = None) -> dict:
        """Cached per goal set and detour start (:meth:`detour_start`; default the pooled one):
        rewards (G, S), goal regions (G, S) and the values ``V`` (K+1, G, S); the policy of any
        step follows from them in O(G) (Mitra eq. 5)."""
        pos = _goal_positions(goals)
        start = self.start if start is None else np.asarray(start, dtype=float).reshape(3)
        key = pos.tobytes() + start.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        r = self.rewards(pos, start)
        mask = self.goal_mask(pos)
        V = soft_value_iteration(r, mask, self.next_state, self.valid, self.horizon)
        goal_uv = self.spec.plane_coords(pos)
        entry = {"positions": pos, "start": start, "rewards": r, "goal_mask": mask, "V": V,
                 "goal_u": goal_uv[:, 0].copy(), "goal_v": goal_uv[:, 1].copy()}
        self._cache[key] = entry
        if len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return entry

    def step_logliks(self, tab: dict, states: np.ndarray, actions: np.ndarray, first_step: int = 0) -> np.ndarray:
        """(n, G) ``log pi~_{K-j}(a_j | c_j)`` of consecutive steps, the first being step
        ``first_step``: ``pi = exp(r(s') + V_{k-1}(s') - V_k(s))`` (Mitra eq. 5-7), 0 at
        absorbing and dead states, mixed with the lapse (module docstring)."""
        states = np.asarray(states, dtype=int)
        actions = np.asarray(actions, dtype=int)
        k = np.maximum(self.horizon - (first_step + np.arange(len(actions))), 1)[:, None]
        nxt = self.next_state[states, actions][:, None]
        s = states[:, None]
        g = np.arange(tab["V"].shape[1])[None, :]
        V, r = tab["V"], tab["rewards"]
        v_here = V[k, g, s]
        with np.errstate(invalid="ignore", under="ignore"):
            log_pi = r[g, nxt] + V[k - 1, g, nxt] - v_here
            pi = np.where(np.isfinite(v_here), np.exp(log_pi), 0.0)
        pi = np.where(np.isnan(pi), 0.0, pi)
        uniform = 1.0 / self._n_valid[s]
        pi = np.where(tab["goal_mask"][g, s], uniform, pi)  # arrived: settling motion
        with np.errstate(divide="ignore"):
            return np.log((1.0 - self.lapse) * pi + self.lapse * uniform)

    def step_loglik(self, tab: dict, state: int, action: int, step: int) -> np.ndarray:
        """(G,) the term of one step: :meth:`step_logliks` for a single step, with the fewest
        numpy calls (the per-sample path)."""
        k = max(self.horizon - step, 1)
        nxt = int(self.next_state[state, action])
        V = tab["V"]
        v_here = V[k, :, state]
        with np.errstate(invalid="ignore", under="ignore"):
            pi = np.exp(tab["rewards"][:, nxt] + V[k - 1, :, nxt] - v_here)
        pi[~np.isfinite(v_here) | np.isnan(pi)] = 0.0
        uniform = 1.0 / self._n_valid[state]
        pi[tab["goal_mask"][:, state]] = uniform  # arrived: settling motion
        with np.errstate(divide="ignore"):
            return np.log((1.0 - self.lapse) * pi + self.lapse * uniform)

    def reach_lengths(self, tab: dict, start_u: float, start_v: float) -> np.ndarray:
        """(G,) in-plane distance ``D_G`` from a reach's first sample to each goal (floored at a
        millimetre)."""
        du, dv = tab["goal_u"] - start_u, tab["goal_v"] - start_v
        return np.maximum(np.sqrt(du * du + dv * dv), 1e-3)

    def speed_terms(self, tab: dict, reach: np.ndarray, u, v, speed) -> np.ndarray:
        """The speed term of a cell step (:func:`_speed_terms` with this model's speed model)."""
        return _speed_terms(self.speed, tab, reach, u, v, speed)

    # ------------------------------------------------------------------ GoalPredictor
    def episode_terms(self, episode: Episode, goals, rest=None
                      ) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray | None]:
        """The pieces of :meth:`predict_proba`: the goal set's tables, ``steps_at`` (T,), the walk's
        per-step policy terms (m, G) and the per-step speed terms at unit weight (m, G), or None
        without a speed model."""
        hand = np.asarray(episode.hand, dtype=float)
        if hand.ndim != 2 or hand.shape[1] != 3 or len(hand) == 0:
            raise ValueError(f"episode {episode.episode!r}: hand must be (T, 3) with T >= 1, got {hand.shape}")
        if not np.all(np.isfinite(hand)):
            raise ValueError(f"episode {episode.episode!r}: hand positions must be finite")
        tab = self.tables(goals, self.detour_start(hand[0] if rest is None else rest))
        walk = trajectory_to_cells(self.spec, hand, episode.t)
        terms = self.step_logliks(tab, walk.states[:-1], walk.actions)  # (m, G)
        speed = None
        if self.speed is not None:
            # each step carries the speed of the sample that caused it (Mitra eq. 10-11)
            cause = np.searchsorted(walk.steps_at, np.arange(len(walk.actions)), side="right")
            uv = self.spec.plane_coords(hand)
            t = np.asarray(episode.t, dtype=float)
            reach = self.reach_lengths(tab, uv[0, 0], uv[0, 1])
            ratio = speed_ratios(causal_speeds(self.spec, t, hand), uv[:, 0] - uv[0, 0], uv[:, 1] - uv[0, 1], t - t[0])
            unit = dict(self.speed, weight=1.0)
            speed = _speed_terms(unit, tab, reach, uv[cause, 0], uv[cause, 1], ratio[cause])
        return tab, walk.steps_at, terms, speed

    def log_evidence(self, episode: Episode, goals, rest=None) -> np.ndarray:
        """(T, G) the model's own log evidence after each hand sample, ``sum_j log pi~(a_j | c_j)``
        plus the weighted speed terms (Mitra eq. 8 and 10-11), before any cue or prior."""
        tab, steps_at, terms, speed = self.episode_terms(episode, goals, rest)
        if speed is not None:
            terms = terms + self.speed["weight"] * speed
        G = tab["positions"].shape[0]
        return np.vstack([np.zeros((1, G)), np.cumsum(terms, axis=0)])[steps_at]  # (T, G)

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None,
                      rest: np.ndarray | None = None) -> np.ndarray:
        """Posterior (T, G) after each hand sample (Mitra eq. 2 and 8, pooled with the kinematic
        cues when the model has them: module docstring, Cues); see the module docstring.
        ``rest`` (3,): the person's rest (:func:`~.predictor.running_rests`) for a person-anchored detour;
        default the reach's first sample. A pooled anchor ignores it."""
        evidence = self.log_evidence(episode, goals, rest)
        if self.cues is not None:
            positions = _goal_positions(goals)
            track = CueTrack()
            last = len(episode.t) - 1 if episode.ended else -1  # the known end (GridPosterior.end_reach)
            for i, (t, p) in enumerate(zip(episode.t, np.asarray(episode.hand, dtype=float))):
                track.push(t, p)
                if i == last:
                    track.end()
                evidence[i] = pool(self.cues, track, positions, evidence[i])
        return _posterior(evidence, _log_prior(prior, len(evidence), evidence.shape[1]))

    # ------------------------------------------------------------------ forecast
    def expected_walks(self, tab: dict, state: int, step: int, duration: float = math.inf
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Expected cell path to each goal under the soft policy (Mitra eq. 5) from ``state`` after
        ``step`` steps: per goal, the mean in-plane position (G, n+1, 2), its covariance
        (G, n+1, 2, 2), the absorbed share (G, n+1) and the time (G, n+1) of each of n further
        cell steps.

        The walk starts at time-to-go ``k = max(K - step, 1)`` (or K when the goal is out of reach
        in k steps), so every walk is absorbed within k steps; absorbed mass sits at the goal's
        own position, moving mass at cell centres (each a uniform cell: variance ``du^2 / 12``).
        A step takes the length of the mean's move at the training speed of the cell under the
        mean (the per-cell ``E[v]``, at least ``MIN_FORECAST_SPEED``); the walk stops once every
        goal's time passes ``duration``. Only occupied states are visited: a step costs
        O(occupied states x A), not O(G S A)."""
        V, r, mask = tab["V"], tab["rewards"], tab["goal_mask"]
        K = V.shape[0] - 1
        G, S = r.shape
        spec = self.spec
        k0 = np.full(G, max(K - step, 1))
        k0 = np.where(np.isfinite(V[k0, np.arange(G), state]), k0, K)
        n = int(k0.max())
        cu, cv = (c[np.arange(S) % spec.n_cells] for c in spec.centres_uv().T)
        gu, gv = tab["goal_u"], tab["goal_v"]
        du, dv = spec.cell_size
        ev = self.moments[1]
        nu, nv = spec.shape
        # active entries: goal index, state, mass (one start per goal not already absorbed)
        inside = mask[:, state]
        g_i = np.flatnonzero(~inside)
        s_i = np.full(len(g_i), int(state))
        w = np.ones(len(g_i))
        absorbed = inside.astype(float)
        means, covs, shares, times = [], [], [], []
        clock = np.zeros(G)
        prev = None
        for i in range(n + 1):
            mg = np.bincount(g_i, w, G)
            total = np.maximum(mg + absorbed, 1e-300)  # one for a reachable goal
            wu, wv = w * cu[s_i], w * cv[s_i]
            mu = (np.bincount(g_i, wu, G) + absorbed * gu) / total
            mv = (np.bincount(g_i, wv, G) + absorbed * gv) / total
            # E[x^2] - E[x]^2 may round below zero where the mass is in one place
            suu = np.maximum((np.bincount(g_i, wu * cu[s_i], G) + absorbed * gu * gu) / total - mu * mu, 0.0)
            svv = np.maximum((np.bincount(g_i, wv * cv[s_i], G) + absorbed * gv * gv) / total - mv * mv, 0.0)
            suv = (np.bincount(g_i, wu * cv[s_i], G) + absorbed * gu * gv) / total - mu * mv
            moving = mg / total
            if prev is not None:  # the time this step took, at the speed of the cell left
                pu, pv = prev
                ci = np.clip(np.floor(pu / du), 0, nu - 1).astype(int)
                cj = np.clip(np.floor(pv / dv), 0, nv - 1).astype(int)
                speed = np.maximum(ev[cj * nu + ci], MIN_FORECAST_SPEED)
                clock = clock + np.sqrt((mu - pu) ** 2 + (mv - pv) ** 2) / speed
            prev = (mu, mv)
            means.append(np.stack([mu, mv], axis=1))
            covs.append(np.stack([np.stack([suu + moving * du * du / 12.0, suv], -1),
                                  np.stack([suv, svv + moving * dv * dv / 12.0], -1)], -2))
            shares.append(absorbed / total)
            times.append(clock)
            if i == n or not len(g_i) or clock.min() > duration:
                break
            k = k0[g_i] - i
            live = k >= 1
            g_i, s_i, w, k = g_i[live], s_i[live], w[live], k[live]
            nxt = self.next_state[s_i]  # (n_s, A)
            gg = g_i[:, None]
            with np.errstate(invalid="ignore", under="ignore"):
                pi = np.exp(r[gg, nxt] + V[k[:, None] - 1, gg, nxt] - V[k, g_i, s_i][:, None])  # Mitra eq. 5
            flow = np.where(self.valid[s_i] & np.isfinite(pi), pi, 0.0) * w[:, None]
            key = (gg * S + nxt).ravel()
            arrived = np.bincount(key, flow.ravel(), G * S)
            into_goal = mask.ravel()[key]
            absorbed = absorbed + np.bincount(key[into_goal] // S, flow.ravel()[into_goal], G)
            arrived[mask.ravel()] = 0.0
            keep = np.flatnonzero(arrived > 1e-12)
            g_i, s_i, w = keep // S, keep % S, arrived[keep]
        return (np.stack(means, axis=1), np.stack(covs, axis=1), np.stack(shares, axis=1),
                np.stack(times, axis=1))

    def forecast_paths(self, tab: dict, state: int, step: int, height: float, n_out: int, dt: float
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Per-goal mean hand path (G, n_out, 3) and covariance (G, n_out, 3, 3) at times
        ``0, dt, 2 dt, ...`` in world coordinates: the expected cell path
        (:meth:`expected_walks`) at its own timing, interpolated, held at its last point (the
        goal, once absorbed). The normal coordinate moves from the hand's ``height`` above the
        grid plane to the goal's with the absorbed share.

        The paths depend on the state, the time-to-go and the output steps only (the height
        enters linearly), so they are kept per goal set (the most recent ``_FORECAST_CACHE``):
        a reach through cells an earlier reach crossed costs a look-up."""
        spec = self.spec
        K = tab["V"].shape[0] - 1
        key = (int(state), min(int(step), K), int(n_out), float(dt))
        memo = tab.setdefault("forecasts", OrderedDict())
        hit = memo.get(key)
        if hit is None:
            hit = self._forecast_in_plane(tab, state, step, n_out, dt)
            memo[key] = hit
            if len(memo) > _FORECAST_CACHE:
                memo.popitem(last=False)
        else:
            memo.move_to_end(key)
        base, away, cov = hit
        return base + (away * height)[..., None] * spec.normal, cov

    def _forecast_in_plane(self, tab: dict, state: int, step: int, n_out: int, dt: float):
        """(mean at height 0 (G, n_out, 3), the not-yet-absorbed share (G, n_out), covariance)."""
        spec = self.spec
        means, cov, share, times = self.expected_walks(tab, state, step, duration=dt * (n_out - 1))
        G = means.shape[0]
        t_out = dt * np.arange(n_out)
        goal_h = (tab["positions"] - spec.origin) @ spec.normal
        J = np.stack([spec.lateral, spec.forward], axis=1)  # (3, 2)
        # one interpolation for every goal and series: per goal, the output times' place in
        # that goal's own step times
        n1 = times.shape[1]
        idx = np.stack([np.searchsorted(times[g], t_out, side="right") for g in range(G)])  # (G, n_out)
        hi = np.minimum(idx, n1 - 1)
        lo = np.maximum(hi - 1, 0)
        g = np.arange(G)[:, None]
        t_lo, t_hi = times[g, lo], times[g, hi]
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(t_hi > t_lo, (t_out[None, :] - t_lo) / (t_hi - t_lo), 1.0)
        f = np.clip(f, 0.0, 1.0)
        lerp = lambda x: x[g, lo] + (x[g, hi] - x[g, lo]) * (f.reshape(f.shape + (1,) * (x.ndim - 2)))  # noqa: E731
        uv, a, c2 = lerp(means), lerp(share), lerp(cov)
        base = spec.origin + uv @ J.T + (a * goal_h[:, None])[..., None] * spec.normal
        c3 = J @ c2 @ J.T
        c3 = 0.5 * (c3 + np.swapaxes(c3, -1, -2))
        d = np.arange(3)
        c3[..., d, d] = np.maximum(c3[..., d, d], 0.0)  # rounding, never a real negative variance
        return base, 1.0 - a, c3

    def new_posterior(self, goals, prior: np.ndarray | None = None) -> "GridPosterior":
        return GridPosterior(self, goals, prior)

    # ------------------------------------------------------------------ training hooks
    def objective(self, goal_positions: np.ndarray, walks: list[np.ndarray], goal_index: np.ndarray,
                  which: str, steps: np.ndarray | None = None, with_grad: bool = True,
                  start: np.ndarray | None = None) -> tuple[float, list[np.ndarray] | None]:
        """Mean log-likelihood and its gradient with respect to the reward parameters.

        ``which`` is ``"trajectory"`` (complete walks under their goal, Mitra eq. 4) or
        ``"goal"`` (``log P(g* | prefix)`` of the prefixes of ``steps`` steps, Gaurav Theorem
        3.2). The gradient with respect to the reward map is back-propagated into the reward
        (Mitra eq. 4's ``dg/dw``). Uses the strict model (no lapse). Without ``with_grad`` only
        the value is computed and the gradient is None. ``start``: the walks' detour start
        (:meth:`detour_start`), default the pooled one.
        """
        X = self.features(goal_positions, start)
        G, S, d = X.shape
        r_flat, cache = self.reward.forward(X.reshape(G * S, d))
        r = r_flat.reshape(G, S)
        mask = self.goal_mask(goal_positions)
        if which == "trajectory":
            value, dr = trajectory_objective(r, mask, self.next_state, self.valid, self.horizon, walks, goal_index,
                                             with_grad=with_grad)
        elif which == "goal":
            if steps is None:
                raise ValueError("the goal objective needs prefix lengths")
            value, dr = goal_objective(r, mask, self.next_state, self.valid, self.horizon, walks, steps, goal_index,
                                       with_grad=with_grad)
        else:
            raise ValueError(f"objective must be 'trajectory' or 'goal', got {which!r}")
        if not with_grad:
            return value, None
        return value, self.reward.backward(cache, dr.reshape(G * S))

    def clear_cache(self) -> None:
        self._cache.clear()

    # ------------------------------------------------------------------ model file
    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "kind": self.kind,
            "grid": self.spec.to_dict(),
            "horizon": self.horizon,
            "goal_radius": self.goal_radius,
            "lapse": self.lapse,
            "reward": self.reward.to_dict(),
            "features": {
                "names": list(FEATURE_NAMES),
                "start": self.start.tolist(),
                "anchor": self.anchor,
                "path_scale": self.path_scale,
                "moments": {name: self.moments[i].tolist() for i, name in enumerate(MOMENT_NAMES)},
                "speed_bins": {} if self.bin_moments is None else
                {"mean": self.bin_moments[0].tolist(), "mean2": self.bin_moments[1].tolist()},
                "low": self.scaler.low.tolist(),
                "high": self.scaler.high.tolist(),
            },
            "velocity_fit": self.velocity,
            **({} if self.speed is None else {"speed": {k: self.speed[k].tolist() for k in ("knots", "mean", "sd")}
                                              | {"weight": self.speed["weight"]}
                                              | ({"lapse": self.speed["lapse"]} if self.speed["lapse"] > 0 else {})}),
            **({} if self.cues is None else {"cues": self.cues.to_dict()}),
            **({} if self.spread is None else {"forecast_spread": self.spread.to_dict()}),
            "training": self.training,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "GridGoalModel":
        """Build from a parsed model file, checking every field; the error names what is wrong."""
        if not isinstance(d, dict):
            raise ValueError("model file: expected a JSON object")
        if d.get("format") != FORMAT:
            raise ValueError(f"model file: format must be {FORMAT!r}, got {d.get('format')!r}")
        if d.get("version") != VERSION:
            raise ValueError(f"model file: unsupported version {d.get('version')!r} (this reader knows {VERSION})")
        kind = d.get("kind")
        if kind not in KINDS:
            raise ValueError(f"model file: kind must be one of {sorted(KINDS)}, got {kind!r}")
        missing = {"grid", "horizon", "reward", "features", "velocity_fit"} - set(d)
        if missing:
            raise ValueError(f"model file: missing keys {sorted(missing)}")
        spec = GridSpec.from_dict(d["grid"])

        def number(key, value, lo=None, integer=False):
            ok = isinstance(value, int) if integer else isinstance(value, (int, float))
            if not ok or isinstance(value, bool) or not math.isfinite(value) or (lo is not None and value < lo):
                raise ValueError(f"model file: {key} must be a finite {'integer' if integer else 'number'}"
                                 + (f" >= {lo}" if lo is not None else "") + f", got {value!r}")
            return value

        horizon = number("horizon", d["horizon"], 1, integer=True)
        goal_radius = number("goal_radius", d.get("goal_radius", 1.0), 0)
        lapse = number("lapse", d.get("lapse", 0.0), 0)
        if lapse >= 1:
            raise ValueError(f"model file: lapse must be below 1, got {lapse}")
        reward = reward_from_dict(d["reward"])
        if reward.kind != KINDS[kind]:
            raise ValueError(f"model file: kind {kind!r} needs a {KINDS[kind]} reward, got {reward.kind!r}")
        f = d["features"]
        if not isinstance(f, dict):
            raise ValueError("model file: features must be an object")
        if f.get("names") != list(FEATURE_NAMES):
            raise ValueError(f"model file: features.names must be {list(FEATURE_NAMES)}, got {f.get('names')!r}")

        def array(key, value, shape):
            try:
                arr = np.array(value, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"model file: {key} must be numbers of shape {list(shape)}") from None
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ValueError(f"model file: {key} must be finite numbers of shape {list(shape)}, got shape {list(arr.shape)}")
            return arr

        start = array("features.start", f.get("start"), (3,))
        anchor = f.get("anchor", "pooled")
        if anchor not in ANCHORS:
            raise ValueError(f"model file: features.anchor must be one of {list(ANCHORS)}, got {anchor!r}")
        path_scale = number("features.path_scale", f.get("path_scale"), 1e-12)
        m = f.get("moments")
        if not isinstance(m, dict) or set(m) != set(MOMENT_NAMES):
            raise ValueError(f"model file: features.moments must have exactly the keys {list(MOMENT_NAMES)}")
        moments = np.stack([array(f"features.moments.{k}", m[k], (spec.n_cells,)) for k in MOMENT_NAMES])
        bins = f.get("speed_bins", {})
        if not isinstance(bins, dict):
            raise ValueError("model file: features.speed_bins must be an object")
        bin_moments = None
        if spec.n_speeds > 1:
            if set(bins) != {"mean", "mean2"}:
                raise ValueError(f"model file: a grid with {spec.n_speeds} speed bins needs features.speed_bins "
                                 "with 'mean' and 'mean2'")
            bin_moments = np.stack([array(f"features.speed_bins.{k}", bins[k], (spec.n_speeds,))
                                    for k in ("mean", "mean2")])
        low = array("features.low", f.get("low"), (len(FEATURE_NAMES),))
        high = array("features.high", f.get("high"), (len(FEATURE_NAMES),))
        if np.any(high < low):
            raise ValueError("model file: features.high must not be below features.low")
        vel = d["velocity_fit"]
        if not isinstance(vel, dict) or "coef" not in vel:
            raise ValueError("model file: velocity_fit must be an object with 'coef'")
        coef = np.array(vel["coef"], dtype=float) if isinstance(vel["coef"], list) else None
        if coef is None or coef.ndim != 1 or len(coef) == 0 or not np.all(np.isfinite(coef)):
            raise ValueError("model file: velocity_fit.coef must be a non-empty list of finite numbers")
        training = d.get("training", {})
        if not isinstance(training, dict):
            raise ValueError("model file: training must be an object")
        try:
            speed = None if d.get("speed") is None else _checked_speed(d["speed"])
        except ValueError as exc:
            raise ValueError(f"model file: {exc}") from None
        try:
            cues = None if d.get("cues") is None else CueWeights.from_dict(d["cues"], where="cues")
        except ValueError as exc:
            raise ValueError(f"model file: {exc}") from None
        try:
            spread = None if d.get("forecast_spread") is None else SpreadCalibration.from_dict(d["forecast_spread"])
        except ValueError as exc:
            raise ValueError(f"model file: {exc}") from None
        return cls(kind, spec, reward, start=start, moments=moments, velocity=vel, scaler=FeatureScaler(low, high),
                   bin_moments=bin_moments,
                   path_scale=float(path_scale), horizon=int(horizon), goal_radius=float(goal_radius),
                   lapse=float(lapse), speed=speed, anchor=anchor, cues=cues, spread=spread,
                   training=training)


class GridPosterior:
    """Incremental posterior for one reach: ``update(position)`` costs one cell lookup and, when
    the hand enters a new cell, one (G,) log-policy term per cell step. Its outputs equal
    :meth:`GridGoalModel.predict_proba` row by row."""

    def __init__(self, model: GridGoalModel, goals, prior: np.ndarray | None = None):
        self.model = model
        # the person's rest (a person-anchored detour): the first samples of their earlier
        # reaches, and the first sample of the reach in progress, counted once its reach is over
        self._rest_sum = np.zeros(3)
        self._rest_count = 0
        self._reach_first: np.ndarray | None = None
        self._cue_track = None if model.cues is None else CueTrack()
        self.reset(goals, prior)

    def rest(self, first=None) -> np.ndarray | None:
        """(3,) the person's rest as :func:`~.predictor.running_rests` gives it: the mean first sample of
        their reaches so far, with ``first`` (3,) as the reach in progress' (None: none known)."""
        if first is None:
            return None if self._rest_count == 0 else self._rest_sum / self._rest_count
        return (self._rest_sum + np.asarray(first, dtype=float)) / (self._rest_count + 1)

    def reset(self, goals=None, prior: np.ndarray | None = None) -> None:
        """Start a new reach (optionally with a new goal set and prior).

        Without goals this is the person's next reach, and the last one's first sample joins
        their rest. With goals it may be the reach in progress replayed over a new goal set
        (the daemon's goal-set change), so that reach's first sample is not counted yet."""
        if goals is None and self._reach_first is not None:
            self._rest_sum = self._rest_sum + self._reach_first
            self._rest_count += 1
            self._reach_first = None
        if goals is not None:
            self._tables = self.model.tables(goals, self.model.detour_start(self.rest()))
            self.n_goals = self._tables["positions"].shape[0]
            self._log_prior = _log_prior(prior, None, self.n_goals)
        elif prior is not None:
            self._log_prior = _log_prior(prior, None, self.n_goals)
        self._first_seen = False
        self._tracker = CellTracker(self.model.spec, track_speed=self.model.speed is not None)
        self._reach = None  # (G,) reach lengths D_G, from the reach's first sample
        self.height = 0.0  # the hand's height over the grid plane at the last cell step (m)
        self.log_likelihood = np.zeros(self.n_goals)  # the model's own evidence, without the cues
        self.steps = 0
        if self._cue_track is not None:
            self._cue_track.reset()
        self._evidence = self.log_likelihood  # what the read-out uses: pooled with the cues, if any
        self.probabilities = _posterior(self._evidence, self._log_prior)

    def set_prior(self, prior: np.ndarray | None) -> None:
        self._log_prior = _log_prior(prior, None, self.n_goals)
        self.probabilities = _posterior(self._evidence, self._log_prior)

    def observe(self, t: float, p) -> None:
        """Nothing: every sample already enters through ``update`` (``ServedPosterior``)."""

    def end_reach(self) -> None:
        """The newest sample is the reach's known end (``cues.CueTrack.end``): the arrival's speed
        condition waived, the read-out formed again. Nothing for a model without an arrival."""
        cues = self.model.cues
        if self._cue_track is not None and cues.arrival is not None and self._cue_track.start is not None:
            self._cue_track.end()
            self._evidence = pool(cues, self._cue_track, self._tables["positions"], self.log_likelihood)
            self.probabilities = _posterior(self._evidence, self._log_prior)

    def update(self, position, t: float | None = None, *, prior: np.ndarray | None = None) -> np.ndarray:
        """Posterior (G,) after one more hand sample (3,) at time ``t`` (needed by speed-binned
        grids); ``prior`` (G,) replaces the current one.

        The common case, a sample in the cell already reached, costs a cell lookup and nothing
        else (with cues, their O(G) read-out); a new cell adds one (G,) log-policy term per cell step."""
        if len(position) != 3 or not all(math.isfinite(x) for x in position):
            raise ValueError(f"position must be a finite 3-vector, got {position!r}")
        cue_track = self._cue_track
        if cue_track is not None and t is None:
            raise ValueError("a grid model with cues needs each sample's time")
        changed = False
        if prior is not None:
            self._log_prior = _log_prior(prior, None, self.n_goals)
            changed = True
        if not self._first_seen:
            self._first_seen = True
            self._reach_first = np.array(position, dtype=float)
            if self.model.anchor == "person":
                start = self.model.detour_start(self.rest(self._reach_first))
                if not np.array_equal(start, self._tables.get("start")):
                    self._tables = self.model.tables(self._tables["positions"], start)
        tracker = self._tracker
        steps = tracker.push(position, t)
        if self._reach is None and self.model.speed is not None:
            self._reach = self.model.reach_lengths(self._tables, *tracker.uv)
            self._start = (float(t), *tracker.uv)
        if steps:
            ll = self.log_likelihood
            speed = None
            if self.model.speed is not None:  # every step of this sample carries its speed
                u, v = tracker.uv
                ratio = speed_ratios(tracker.speed, u - self._start[1], v - self._start[2], float(t) - self._start[0])
                speed = self.model.speed_terms(self._tables, self._reach, u, v, ratio)
            for s, a in steps:  # sequential sum, the same order as the batch cumulative sum
                term = self.model.step_loglik(self._tables, s, a, self.steps)
                ll = ll + (term if speed is None else term + speed)
                self.steps += 1
            self.log_likelihood = ll
            self.height = float((np.asarray(position, dtype=float) - self.model.spec.origin) @ self.model.spec.normal)
            changed = True
        if cue_track is not None:  # every sample moves the cues
            cue_track.push(t, position)
            self._evidence = pool(self.model.cues, cue_track, self._tables["positions"], self.log_likelihood)
            changed = True
        elif steps:
            self._evidence = self.log_likelihood
        if changed:
            self.probabilities = _posterior(self._evidence, self._log_prior)
        return self.probabilities


# --------------------------------------------------------------------------- served by the daemon


class SampleTrack:
    """The daemon's track for a grid model: every hand sample is a state, ``(t, position)``; the
    walk over cells is the posterior's own (:class:`~.grid.CellTracker`), so a live posterior
    sees exactly the samples ``predict_proba`` sees."""

    def reset(self) -> None:
        pass

    def push(self, t: float, p) -> list[tuple[float, tuple[float, tuple]]]:
        return [(t, (float(t), tuple(p)))]


class ServedGridPosterior(GridPosterior):
    """:class:`GridPosterior` behind the interface the daemon's runtime drives every model
    through: ``update(state)`` with the ``(t, position)`` states of :class:`SampleTrack`,
    ``reset(goal_positions=...)``, ``set_prior`` (the gaze prior, Mitra eq. 1-2), ``log_prior``,
    ``prior`` (the model's own prior is uniform, with no floor) and ``forecast``."""

    prior = Prior()

    def __init__(self, model: GridGoalModel, goals, prior: np.ndarray | None = None, dt: float = 1.0 / 30.0):
        self.dt = float(dt)
        super().__init__(model, goals, prior)

    def forecast(self, steps: int = 30, with_cov: bool = False, weights: np.ndarray | None = None) -> Forecast:
        """Per-goal mean hand path and spread at the served step ``dt`` (row 0: the walk's current
        cell), from the expected cell path under the soft policy to each goal
        (:meth:`GridGoalModel.forecast_paths`), and their mixture weighted by ``weights`` (G,),
        by default this posterior's probabilities. It depends on the walk's state only, so it
        stays valid until the next cell step."""
        state = self._tracker.state
        if state is None:
            raise ValueError("no state yet")
        means, cov = self.model.forecast_paths(self._tables, state, self.steps, self.height, int(steps), self.dt)
        weights = self.probabilities if weights is None else np.asarray(weights, dtype=float)
        G = means.shape[0]
        mixture = (weights @ means.reshape(G, -1)).reshape(means.shape[1], 3)
        togo = np.full(G, max(self.model.horizon - self.steps, 1))
        return Forecast(means=means, mixture=mixture, cov=cov if with_cov else None, steps_to_go=togo)

    def reset(self, goal_positions=None, prior: np.ndarray | None = None) -> None:
        super().reset(goals=goal_positions, prior=prior)

    def update(self, state, t: float | None = None, *, prior: np.ndarray | None = None) -> np.ndarray:
        t, position = state
        return super().update(position, t, prior=prior)

    @property
    def log_prior(self) -> np.ndarray:
        return self._log_prior


class ServedGridModel(ServedModel):
    """A grid or MEDIRL model as the daemon serves it (``intentd run --model``): a per-sample
    posterior (Mitra eq. 2 and 8, equal to ``predict_proba`` row by row), the gaze prior through
    ``set_prior`` and a hand-path forecast per goal.

    Every hand sample is a state (:class:`SampleTrack`); a grid model has no time step of its
    own, so its forecast paths are sampled every ``forecast_step_s`` (default
    ``FORECAST_STEP_S``)."""

    FORECAST_STEP_S = 1.0 / 30.0
    forecasts = True

    def __init__(self, model: GridGoalModel, forecast_step_s: float | None = None):
        self.model = model
        self.kind = model.kind
        self._forecast_step_s = float(forecast_step_s or self.FORECAST_STEP_S)

    @property
    def forecast_step_s(self) -> float:
        return self._forecast_step_s

    @property
    def forecast_path(self) -> str:
        return "expected_cell_path"

    @property
    def grid_cells(self) -> int:
        return int(self.model.spec.n_cells)

    def new_track(self) -> SampleTrack:
        return SampleTrack()

    def new_posterior(self, goal_positions) -> ServedGridPosterior:
        return ServedGridPosterior(self.model, goal_positions, dt=self._forecast_step_s)

    def forecast_spread(self, posterior: ServedGridPosterior, forecast: Forecast) -> np.ndarray | None:
        """Calibrated by the model's ``forecast_spread`` when it has one (binned by the walk's
        :func:`walk_progress`), else the walk's own; None when the forecast has no covariance."""
        if forecast.cov is None or self.model.spread is None:
            return forecast.cov
        return self.model.spread.for_forecast(forecast.cov, walk_progress(posterior.steps, self.model.horizon))
