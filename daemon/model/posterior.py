"""The incremental goal posterior of the inverse-LQR model, and its forecast.

    log P(g | s_{1:n}) = log prior(g) + log sum_h P(h) P(s_{1:n} | g, h) - (normaliser over g)
                                                              (Gaurav eq. 4 and 12; Mitra eq. 2)

``h`` ranges over horizon hypotheses (total lengths T_h, in grid states), and, with time scales
(``Horizon.time_scales``, our extension), over (time scale s, length) pairs, each scale's policy
that of the time-scaled model (``InverseLQR.time_scaled``: the trained cost per unit of time on the
person's own grid, so every scale scores the same observed actions). Each new state adds one
``log pi_{T_h-1-tau}(u_tau | z_tau)`` term per (goal, hypothesis): O(G x S x H) vectorised work in
log space, the policy-product form of Gaurav eq. 12. The prior is applied when the posterior is read, so
the likelihood accumulated so far is never touched by a prior change (a new gaze prior costs nothing).

Horizon modes (how the unknown duration of a reach is handled):

- ``known``: one hypothesis, the true length (the seed's evaluation setting; needs ``length``);
- ``hypotheses``: lengths T_h with a prior learnt from training durations, marginalised; past
  its length a hypothesis goes on with the stationary policy (or dies: ``Evidence.tail``);
- ``stationary``: the horizon-free policy of the discrete algebraic Riccati equation.

Evidence (``Evidence``): a temperature ``tau`` in (0, 1] on the per-step log-likelihood terms, a
power likelihood ``P(s | g, h)^tau`` (tempering; ``tau = 1`` is the seed's exact posterior), fitted on
held-out people so that a model trained on one person is not overconfident on the next; and the
``tail`` rule for a reach that outlasts a horizon hypothesis: ``stationary`` (default) scores the
steps past ``T_h`` with the horizon-free DARE policy (the person arrived and holds, or moves on at
the policy's steady rate), so no hypothesis dies and the evidence keeps following the hand to where
it stops; ``hold`` is the seed's rule: a hypothesis the reach outlasted dies, and once all have, the
evidence is held (``exhausted``).

Goal spread (``Evidence.goal_spread``, sigma in metres, 0 = off: the seed's posterior): where a
person's hand ends is not the goal's registered position but somewhere around it, by an offset
``d`` that is one per reach (a person's grasp point, a tracker's landmark against the object's
centre), ``d ~ N(0, sigma^2 I)``. The evidence is marginalised over it, per hypothesis:

    P(s | g, h) = int N(d; 0, sigma^2 I) P(s | g + d, h) dd

Each step's log-likelihood term is quadratic in the goal (Gaurav eq. 12: the residual is
``a - K_goal g``), so ``l_h(g) = c_h + b_h^T g - g^T A_h g`` with ``b_h = sum 2 tau K_goal^T Huu a``
and ``A_h = sum tau K_goal^T Huu K_goal`` accumulated step by step, and the integral is closed:

    log P(s | g, h) = l_h(g) + 1/2 r^T (2 A_h + I / sigma^2)^{-1} r - 1/2 log det(I + 2 sigma^2 A_h),
    r = b_h - 2 A_h g = grad_g l_h(g)

(our extension of the seed). Far from the goals it changes little (the direction of the hand
carries the evidence); at the end of a reach a hand that stops a few centimetres off the
registered goal is no longer evidence against it.

The spread hedge (``Evidence.spread_hedge``, eps; our extension): how far a new person's hand
stops from the goals is unknown before their first reach (a grasp point, a tracker's landmark
off the object's centre), and a spread learnt from people who stop on the goals pins the goals
too tightly for one who does not. So the spread is a scale mixture: ``sigma = goal_spread`` with
probability ``1 - eps``, else one of ``hedge_spreads`` (equally likely), marginalised per
hypothesis like the offset itself,

    P(s | g, h) = sum_k w_k int N(d; 0, sigma_k^2 I) P(s | g + d, h) dd,

one more 3 x 3 inverse per component and hypothesis. A goal the hand stops beside takes the wide
component and a goal it stops on the narrow one; the weights shift every goal's evidence alike,
so ``eps`` costs little confidence where the narrow spread holds. ``eps = 0`` is the single
spread exactly.

The evidence stays in log space up to the read-out: the probabilities are one scaled exponential
of it (nothing is exponentiated and logged back), and ``log_probabilities`` is the log posterior
itself by log-sum-exp, finite for a goal whose probability is below the smallest double.

Priors: ``uniform``; ``distance`` (Gaurav eq. 17, ``prior(g) ∝ exp(-beta ||p_t - g||)`` at the current
position); and an external vector (the gaze prior, Mitra eq. 1) set with ``set_prior``; the log prior
is the sum of the model's and the external one. An overconfidence floor mixes the result with a
uniform share: ``p <- (1 - floor) p + floor / G``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import ndtr

from intentd.daemon.model.cues import CueTrack, CueWeights, pool
from intentd.daemon.model.lqr import LOG_PI, N_ACTION, N_STATE, InverseLQR
from intentd.daemon.model.paths import ForecastPath, minimum_jerk, remaining_states

HORIZON_MODES = ("known", "hypotheses", "stationary")
MAX_TIME_SCALES = 9  # time-scale hypotheses multiply the per-update work (O(S H G))
MAX_TIME_SCALE_FACTOR = 4.0
TAIL_RULES = ("stationary", "hold")
MAX_GOAL_SPREAD_M = 1.0  # a goal spread beyond a metre says the goal positions mean nothing
MAX_HEDGE_SPREADS = 4  # each one more 3 x 3 inverse per hypothesis and step
DEFAULT_HEDGE_SPREADS_M = (0.02, 0.04, 0.08)  # a few centimetres to a hand's width off the goals


def log_sum_exp(a: np.ndarray, axis: int = 0) -> np.ndarray:
    """``log sum exp a`` along ``axis``, exact for columns that are all ``-inf`` (they give -inf).
    When every column's maximum is finite (the common case, met per read-out) it skips the guards:
    fewer NumPy calls on the daemon's per-sample path."""
    m = np.max(a, axis=axis)
    if np.isfinite(m.min()) and np.isfinite(m.max()):
        return m + np.log(np.sum(np.exp(a - np.expand_dims(m, axis)), axis=axis))
    m_safe = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return m_safe + np.log(np.sum(np.exp(a - np.expand_dims(m_safe, axis)), axis=axis))


def inverse_3x3(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses and determinants of a stack of 3 x 3 matrices (..., 3, 3), by the adjugate: at a
    few dozen matrices several times faster than the batched LAPACK call. For well-conditioned
    matrices only (the goal spread's ``I + 2 sigma^2 A``, eigenvalues >= 1)."""
    a, b, c = C[..., 0, 0], C[..., 0, 1], C[..., 0, 2]
    d, e, f = C[..., 1, 0], C[..., 1, 1], C[..., 1, 2]
    g, h, i = C[..., 2, 0], C[..., 2, 1], C[..., 2, 2]
    co = np.empty_like(C)  # the adjugate (transposed cofactors)
    co[..., 0, 0], co[..., 0, 1], co[..., 0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    co[..., 1, 0], co[..., 1, 1], co[..., 1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    co[..., 2, 0], co[..., 2, 1], co[..., 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * co[..., 0, 0] + b * co[..., 1, 0] + c * co[..., 2, 0]
    return co / det[..., None, None], det


@dataclass(frozen=True)
class Evidence:
    """How the hand's evidence enters the posterior (module docstring).

    ``temperature``: tau in (0, 1], the power on every per-step likelihood term (1 = exact).
    ``tail``: what the steps past a hypothesis' length add, ``stationary`` (the DARE policy's
    terms) or ``hold`` (the hypothesis dies; past all of them nothing is added).
    """

    temperature: float = 1.0
    tail: str = "stationary"
    cues: CueWeights | None = None  # kinematic cues pooled with the evidence (cues.py); None: none
    goal_spread: float = 0.0  # sigma (m) of the per-reach end-point offset marginalised (module docstring)
    # the spread hedge (module docstring, Goal spread): with probability ``spread_hedge`` a person's
    # end points scatter by one of ``hedge_spreads`` (m, equally likely) instead of ``goal_spread``
    spread_hedge: float = 0.0
    hedge_spreads: tuple[float, ...] = DEFAULT_HEDGE_SPREADS_M

    def __post_init__(self):
        if not (np.isfinite(self.temperature) and 0.0 < self.temperature <= 1.0):
            raise ValueError(f"evidence temperature must be in (0, 1], got {self.temperature!r}")
        if not (np.isfinite(self.goal_spread) and 0.0 <= self.goal_spread <= MAX_GOAL_SPREAD_M):
            raise ValueError(f"evidence goal_spread must be in [0, {MAX_GOAL_SPREAD_M}] m, got {self.goal_spread!r}")
        if self.tail not in TAIL_RULES:
            raise ValueError(f"evidence tail must be one of {TAIL_RULES}, got {self.tail!r}")
        if not (np.isfinite(self.spread_hedge) and 0.0 <= self.spread_hedge < 1.0):
            raise ValueError(f"evidence spread_hedge must be in [0, 1), got {self.spread_hedge!r}")
        if self.spread_hedge > 0 and not (
                1 <= len(self.hedge_spreads) <= MAX_HEDGE_SPREADS
                and all(np.isfinite(x) and 0.0 < x <= MAX_GOAL_SPREAD_M for x in self.hedge_spreads)):
            raise ValueError(f"evidence hedge_spreads: 1..{MAX_HEDGE_SPREADS} spreads in (0, {MAX_GOAL_SPREAD_M}] m, "
                             f"got {self.hedge_spreads!r}")

    @property
    def spread_components(self) -> tuple[np.ndarray, np.ndarray]:
        """The goal spread's scale mixture: spreads sigma_k (m) and their log weights (K,), the
        model's ``goal_spread`` first (weight 1 - hedge), then the hedge's (sharing the hedge)."""
        if self.spread_hedge <= 0:
            return np.array([self.goal_spread]), np.zeros(1)
        n = len(self.hedge_spreads)
        return (np.array((self.goal_spread,) + tuple(self.hedge_spreads)),
                np.array([np.log1p(-self.spread_hedge)] + [np.log(self.spread_hedge / n)] * n))

    def to_dict(self) -> dict:
        out = {"temperature": self.temperature, "tail": self.tail}
        if self.goal_spread > 0:
            out["goal_spread"] = self.goal_spread
        if self.spread_hedge > 0:
            out["spread_hedge"] = {"weight": self.spread_hedge, "spreads": list(self.hedge_spreads)}
        if self.cues is not None:
            out["cues"] = self.cues.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: dict | None) -> "Evidence":
        # a model file written before the section existed keeps its old behaviour exactly
        if not d:
            return cls(temperature=1.0, tail="hold")
        cues = CueWeights.from_dict(d["cues"]) if d.get("cues") is not None else None
        hedge = d.get("spread_hedge") or {"weight": 0.0, "spreads": list(DEFAULT_HEDGE_SPREADS_M)}
        spreads = hedge.get("spreads", ()) if isinstance(hedge, dict) else ()
        if not isinstance(hedge, dict) or not isinstance(spreads, list) or len(spreads) > MAX_HEDGE_SPREADS:
            raise ValueError(f"evidence.spread_hedge: an object with a weight and at most {MAX_HEDGE_SPREADS} spreads")
        return cls(temperature=float(d.get("temperature", 1.0)), tail=str(d.get("tail", "stationary")), cues=cues,
                   goal_spread=float(d.get("goal_spread", 0.0)), spread_hedge=float(hedge.get("weight", 0.0)),
                   hedge_spreads=tuple(float(x) for x in spreads))


@dataclass(frozen=True)
class Horizon:
    """How the posterior treats the unknown length of a reach (lengths in grid states)."""

    mode: str = "hypotheses"
    lengths: tuple[int, ...] = ()
    log_prior: tuple[float, ...] = ()
    # Optional Fitts-like duration model: log T ~ Normal(a + b log D, sigma^2) with D the distance
    # (m) from the reach's first position to the goal and T in grid states. When set, the
    # hypotheses' prior is per goal (a farther goal takes longer), replacing ``log_prior``.
    duration_model: tuple[float, float, float] | None = None
    # Within-reach time-scale hypotheses (our extension): factors s (the person's reach takes s
    # times the training people's time; InverseLQR.time_scaled) and their log prior, marginalised
    # with the lengths: P(s, T_h | g) = P(s) P(T_h | g, s), the duration model shifted by log s
    # (goal_log_prior; without one, P(T_h)). (1.0,) is the model as trained, exactly.
    time_scales: tuple[float, ...] = (1.0,)
    time_scale_log_prior: tuple[float, ...] = (0.0,)

    def __post_init__(self):
        if self.mode not in HORIZON_MODES:
            raise ValueError(f"horizon mode must be one of {HORIZON_MODES}, got {self.mode!r}")
        if not self.time_scales or len(self.time_scales) != len(self.time_scale_log_prior):
            raise ValueError("time scales need factors and a log prior of the same size")
        if len(self.time_scales) > MAX_TIME_SCALES:
            raise ValueError(f"horizon: {len(self.time_scales)} time scales, at most {MAX_TIME_SCALES}")
        if len(set(self.time_scales)) != len(self.time_scales):
            raise ValueError("time scales must be distinct")
        for x in self.time_scales:
            if not (np.isfinite(x) and 1.0 / MAX_TIME_SCALE_FACTOR <= x <= MAX_TIME_SCALE_FACTOR):
                raise ValueError(f"time scale {x!r} is outside 1/{MAX_TIME_SCALE_FACTOR:g}..{MAX_TIME_SCALE_FACTOR:g}")
        if not np.all(np.isfinite(self.time_scale_log_prior)):
            raise ValueError("time scale log prior must be finite")
        if self.mode == "hypotheses":
            if not self.lengths or len(self.lengths) != len(self.log_prior):
                raise ValueError("hypotheses need lengths and a log prior of the same size")
            if min(self.lengths) < 2:
                raise ValueError("horizon lengths must be at least 2 states")
            if not np.all(np.isfinite(self.log_prior)):
                raise ValueError("horizon log prior must be finite")
            if self.duration_model is not None:
                a, b, sigma = self.duration_model
                if not (np.isfinite(a) and np.isfinite(b) and sigma > 0):
                    raise ValueError("duration model needs finite a, b and sigma > 0")

    def goal_log_prior(self, distances: np.ndarray, time_scale: float = 1.0) -> np.ndarray:
        """log P(T_h | g, s) per hypothesis and goal (H, G) from the duration model (normalised over
        h: each hypothesis gets the probability mass of its cell in log length). A person of time
        scale ``s`` takes ``s`` times the training people's time: ``log T ~ a + b log D + log s``
        (our extension; ``s = 1`` is the training people's own duration model)."""
        a, b, sigma = self.duration_model
        L = np.asarray(self.lengths, dtype=float)
        edges = np.log(np.concatenate([[L[0] - 0.5], (L[1:] + L[:-1]) / 2, [L[-1] + 0.5]]))
        mu = a + b * np.log(np.maximum(distances, 1e-3)) + np.log(time_scale)  # (G,)
        cdf = ndtr((edges[:, None] - mu[None, :]) / sigma)
        mass = np.maximum(np.diff(cdf, axis=0), 1e-12)
        return np.log(mass / mass.sum(axis=0, keepdims=True))

    @classmethod
    def from_durations(cls, lengths_seen, n_hypotheses: int = 12, spread: float = 3.0,
                       distances=None, speed_range: float = 1.0) -> "Horizon":
        """Hypotheses from training lengths: a log-normal fit, ``n_hypotheses`` lengths evenly spaced
        in log length over mean +- ``spread`` standard deviations, each with the fitted probability
        mass of its cell (normalised). With ``distances`` (start-to-goal, m) also the duration model
        ``log T = a + b log D`` by least squares (Fitts-like), its residual deviation as sigma.

        ``speed_range`` s >= 1 makes the hypotheses hold for people up to s times faster or slower
        than anyone in training: the grid reaches from the shortest training length / s to the
        longest x s, and both deviations widen by ``log(s) / 2`` in quadrature, so a person s times
        faster than the training mean sits two deviations out instead of off the grid. Which
        hypothesis fits is then read from the reach itself: the posterior over ``h`` is an online
        estimate of the reach's time scale."""
        if not speed_range >= 1.0:
            raise ValueError(f"speed_range must be >= 1, got {speed_range!r}")
        logT = np.log(np.asarray(lengths_seen, dtype=float))
        widen = (np.log(speed_range) / 2.0) ** 2
        mu, sigma = float(np.mean(logT)), max(float(np.std(logT)), 0.05)
        sigma = float(np.sqrt(sigma ** 2 + widen))
        duration_model = None
        if distances is not None:
            X = np.column_stack([np.ones_like(logT), np.log(np.maximum(np.asarray(distances, float), 1e-3))])
            coef, *_ = np.linalg.lstsq(X, logT, rcond=None)
            resid = max(float(np.std(logT - X @ coef)), 0.03)
            duration_model = (float(coef[0]), float(coef[1]), float(np.sqrt(resid ** 2 + widen)))
        # the grid reaches the longest training reach (x speed_range), so no training reach
        # outlasts every hypothesis
        lo = min(mu - spread * sigma, float(np.min(logT)) - np.log(speed_range))
        top = max(mu + spread * sigma, float(np.max(logT)) + np.log(speed_range) + 0.05)
        grid = np.unique(np.maximum(2, np.round(np.exp(np.linspace(lo, top, n_hypotheses))).astype(int)))
        edges = np.log(np.concatenate([[grid[0] - 0.5], (grid[1:] + grid[:-1]) / 2, [grid[-1] + 0.5]]))
        mass = np.diff(ndtr((edges - mu) / sigma))
        mass = np.maximum(mass, 1e-12)
        return cls(mode="hypotheses", lengths=tuple(int(x) for x in grid),
                   log_prior=tuple(float(x) for x in np.log(mass / mass.sum())), duration_model=duration_model)

    def with_time_scales(self, n_scales: int, speed_range: float) -> "Horizon":
        """This horizon with ``n_scales`` time-scale hypotheses evenly spaced in log over
        ``[1/speed_range, speed_range]`` (``n_scales = 1``: the scale 1 alone), each with the mass of
        its cell under ``log s ~ Normal(0, (log(speed_range) / 2)^2)`` (normalised): a person
        ``speed_range`` times faster or slower than the training people is two deviations out.
        Our extension; the posterior over ``s`` is a within-reach estimate of the person's tempo."""
        if n_scales < 1 or n_scales > MAX_TIME_SCALES:
            raise ValueError(f"time scales: 1..{MAX_TIME_SCALES}, got {n_scales!r}")
        if n_scales == 1:
            return replace(self, time_scales=(1.0,), time_scale_log_prior=(0.0,))
        if not speed_range > 1.0:
            raise ValueError(f"time scales need a speed range > 1, got {speed_range!r}")
        log_s = np.linspace(-np.log(speed_range), np.log(speed_range), n_scales)
        if n_scales % 2:
            log_s[n_scales // 2] = 0.0  # the training scale itself, exactly
        sd = np.log(speed_range) / 2.0
        edges = np.concatenate([[-np.inf], (log_s[1:] + log_s[:-1]) / 2, [np.inf]])
        mass = np.maximum(np.diff(ndtr(edges / sd)), 1e-12)
        factors = np.exp(log_s)
        return replace(self, time_scales=tuple(float(x) for x in factors),
                       time_scale_log_prior=tuple(float(x) for x in np.log(mass / mass.sum())))

    def expected_length(self, distance: float) -> float:
        """The typical length (states) of a reach over ``distance`` metres: the duration model's
        median ``exp(a + b log D)``, else the prior's geometric mean of the lengths."""
        if self.duration_model is not None:
            a, b, _ = self.duration_model
            return float(np.exp(a + b * np.log(max(distance, 1e-3))))
        if self.mode == "hypotheses":
            p = np.exp(np.asarray(self.log_prior))
            return float(np.exp(np.sum(p * np.log(self.lengths)) / np.sum(p)))
        raise ValueError(f"horizon mode {self.mode!r} has no expected reach length")

    def to_dict(self) -> dict:
        d = {"mode": self.mode}
        if self.lengths:
            d["lengths"] = list(self.lengths)
            d["log_prior"] = list(self.log_prior)
        if self.duration_model is not None:
            d["duration_model"] = dict(zip(("a", "b", "sigma"), self.duration_model))
        if self.time_scales != (1.0,):
            d["time_scales"] = {"factors": list(self.time_scales), "log_prior": list(self.time_scale_log_prior)}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Horizon":
        dm = d.get("duration_model")
        from intentd.daemon.limits import check_horizon_lengths

        # bounded before anything is sized by them (a length of 1e12 would be a 1e12-step recursion)
        ts = d.get("time_scales") or {"factors": [1.0], "log_prior": [0.0]}
        if not isinstance(ts, dict) or len(ts.get("factors", ())) > MAX_TIME_SCALES:
            raise ValueError(f"horizon.time_scales: an object of at most {MAX_TIME_SCALES} factors and their log prior")
        return cls(mode=d.get("mode", "hypotheses"), lengths=check_horizon_lengths(d.get("lengths", ())),
                   log_prior=tuple(float(x) for x in d.get("log_prior", ())),
                   duration_model=None if dm is None else (float(dm["a"]), float(dm["b"]), float(dm["sigma"])),
                   time_scales=tuple(float(x) for x in ts["factors"]),
                   time_scale_log_prior=tuple(float(x) for x in ts["log_prior"]))


@dataclass(frozen=True)
class Prior:
    """The model's own goal prior: ``uniform`` or ``distance`` (Gaurav eq. 17, ``beta`` in 1/m)."""

    kind: str = "uniform"
    beta: float = 0.0
    floor: float = 0.0

    def __post_init__(self):
        if self.kind not in ("uniform", "distance"):
            raise ValueError(f"prior must be 'uniform' or 'distance', got {self.kind!r}")
        if not (self.beta >= 0 and np.isfinite(self.beta)):
            raise ValueError("distance prior beta must be finite and >= 0")
        if not 0 <= self.floor < 1:
            raise ValueError("probability floor must be in [0, 1)")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "beta": self.beta, "floor": self.floor}

    @classmethod
    def from_dict(cls, d: dict) -> "Prior":
        return cls(kind=d.get("kind", "uniform"), beta=float(d.get("beta", 0.0)), floor=float(d.get("floor", 0.0)))


@dataclass
class Forecast:
    """Per-goal mean future hand path at the model's ``dt`` (G, S, 3), optional covariances
    (G, S, 3, 3), and the posterior-weighted mixture (S, 3). Row 0 is the current position."""

    means: np.ndarray
    mixture: np.ndarray
    cov: np.ndarray | None = None
    steps_to_go: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


class GoalPosterior:
    """P(goal | hand states so far), updated one model-grid state at a time."""

    def __init__(self, lqr: InverseLQR, goal_positions: np.ndarray, horizon: Horizon = Horizon("stationary"),
                 prior: Prior = Prior(), length: int | None = None, evidence: Evidence = Evidence(),
                 path: ForecastPath = ForecastPath()):
        path.check_horizon(horizon.mode)
        self.lqr = lqr
        self.horizon = horizon
        self.path = path
        self.prior = prior
        self.evidence = evidence
        self._const = -0.5 * N_ACTION * LOG_PI
        # one model per time-scale hypothesis (InverseLQR.time_scaled; the scale 1 is ``lqr`` itself)
        self._lqrs = [lqr.time_scaled(x) for x in horizon.time_scales]
        self._log_s = np.asarray(horizon.time_scale_log_prior, dtype=float)
        k_max = max(horizon.lengths) if horizon.mode == "hypotheses" else None
        self._caches = [m.cache(k_max) for m in self._lqrs]
        self._external_log_prior: np.ndarray | None = None
        self._cue_track = CueTrack() if evidence.cues is not None else None
        self._spread_next: float | None = None  # a subject's own goal spread (set_goal_spread)
        self._goal_offsets_next: np.ndarray | None = None  # and stopping points (set_goal_offsets)
        self._offsets_for = None
        self.reset(goal_positions, length=length)

    # -- life cycle -------------------------------------------------------------------------
    def reset(self, goal_positions: np.ndarray | None = None, length: int | None = None) -> None:
        """Start a new reach (optionally with a new goal set; the cached matrices are reused)."""
        if goal_positions is not None:
            goals = np.ascontiguousarray(np.asarray(goal_positions, dtype=float).reshape(-1, 3))
            if len(goals) == 0:
                raise ValueError("a goal set needs at least one goal")
            if self._external_log_prior is not None and len(self._external_log_prior) != len(goals):
                self._external_log_prior = None
            self.registered_goals = self.goals = goals
            self._offsets_for = None
        offsets = self._goal_offsets_next
        if offsets is not None and offsets.shape != self.registered_goals.shape:
            offsets = self._goal_offsets_next = None  # of another goal set: the goals as registered
        if offsets is None:
            self.goals = self.registered_goals
        elif self._offsets_for is not offsets:
            # a person's own stopping points (set_goal_offsets): a new array, so the goal-only
            # tables are rebuilt for them once
            self.goals = np.ascontiguousarray(self.registered_goals + offsets)
            self._offsets_for = offsets
        G = len(self.goals)
        mode = self.horizon.mode
        S = len(self._lqrs)
        # hypotheses are (time scale, length) pairs, scale-major: row j * H + h
        if mode == "known":
            if length is None or length < 2:
                raise ValueError("horizon mode 'known' needs the reach length (>= 2 states)")
            lengths, log_h = np.array([int(length)]), np.zeros(1)
            self._caches = [m.cache(int(length)) for m in self._lqrs]
        elif mode == "hypotheses":
            lengths = np.asarray(self.horizon.lengths, dtype=int)
            log_h = np.asarray(self.horizon.log_prior, dtype=float)
        else:
            lengths, log_h = np.zeros(1, dtype=int), np.zeros(1)
        H = len(lengths)
        self._lengths = np.tile(lengths, S)
        self._scale_of = np.repeat(np.arange(S), H)
        self._log_h = (self._log_s[:, None] + log_h[None, :]).reshape(-1, 1)  # (S H, 1); (S H, G) once a
        # duration model sees the reach's start
        if mode != "stationary" and getattr(self, "_tau_for", None) != tuple(self._lengths):
            self._index_by_step()
            self._goals_for = None
        if getattr(self, "_goals_for", None) is not self.goals:
            self._index_goals()
        self._loglik = np.zeros((len(self._lengths), G))
        spreads, self._spread_log_w = self.evidence.spread_components
        if self._spread_next is not None:
            spreads[0] = self._spread_next  # a person's own spread replaces the model's, the hedge stays
        self._spread_s2 = spreads ** 2
        self._spread_on = bool(spreads.max() > 0)
        if self._spread_on:  # the goal-linear and -quadratic sums (Goal spread)
            self._goal_lin = np.zeros((len(self._lengths), 3))
            self._goal_quad = np.zeros((len(self._lengths), 3, 3))
            self._spread_for = -1
        self._x_prev: np.ndarray | None = None
        self.steps = 0  # states seen
        self.exhausted = False  # the reach outlasted every horizon hypothesis (see Evidence.tail)
        self._position = None
        self._start: np.ndarray | None = None  # the reach's first position (the minimum-jerk timing)
        if self._cue_track is not None:
            self._cue_track.reset()
        self._dirty = True

    def set_goal_spread(self, sigma: float | None) -> None:
        """Serve this posterior with its own goal spread (m; a person's learnt end-point offset,
        ``daemon.model.adaptation``) from the next :meth:`reset` on, the sums it needs being
        accumulated from a reach's first state; None returns to the model's
        (``Evidence.goal_spread``). The same posterior as a model whose evidence has that spread."""
        if sigma is not None and not (np.isfinite(sigma) and 0.0 <= sigma <= MAX_GOAL_SPREAD_M):
            raise ValueError(f"goal spread must be in [0, {MAX_GOAL_SPREAD_M}] m, got {sigma!r}")
        self._spread_next = None if sigma is None else float(sigma)

    def set_goal_offsets(self, offsets: np.ndarray | None) -> None:
        """Read each goal at ``registered + offsets[g]`` (G, 3) from the next :meth:`reset` on (a
        person's learnt stopping points, ``daemon.model.adaptation``): the same posterior as one
        made over the shifted positions. None (or a goal set of another size) returns to the goals
        as registered, which ``reset(goal_positions)`` always sets."""
        if offsets is None:
            self._goal_offsets_next = None
            return
        offsets = np.array(offsets, dtype=float)
        if offsets.ndim != 2 or offsets.shape[1] != 3 or not np.all(np.isfinite(offsets)):
            raise ValueError("goal offsets must be a finite (G, 3) array")
        if self._goal_offsets_next is not None and np.array_equal(offsets, self._goal_offsets_next):
            return  # unchanged since the last reach: the shifted goals and their tables stay
        self._goal_offsets_next = offsets

    def _index_by_step(self) -> None:
        """Policy matrices of every hypothesis stacked by step ``tau`` (time-to-go
        ``T_h - 1 - tau``), so an update slices instead of gathering. A hypothesis whose time is
        up (time-to-go < 1) either dies (log-normaliser -inf; tail ``hold``) or, with the tail
        ``stationary``, goes on with the horizon-free DARE policy: the person arrived at T_h and
        holds there (or moves on at the policy's steady rate), so a quick reach that ended at its
        goal keeps the short hypotheses alive, and the hand resting at a goal keeps adding
        evidence for it and against the others. The stacks depend on the model and the horizon
        only: built once and shared by every posterior of the model (``InverseLQR.shared``)."""
        key = ("by-step", tuple(self.horizon.time_scales), tuple(int(x) for x in self._lengths),
               self.evidence.tail, float(self.evidence.temperature))
        self._step_key = key
        self._K_by_step, self._Hcat_by_step, self._KHK_by_step, self._norm_by_step = self.lqr.shared(
            key, self._build_by_step)
        self._tau_for = tuple(self._lengths)

    def _build_by_step(self) -> tuple:
        L = self._lengths
        n_steps = int(L.max()) - 1
        k = L[None, :] - 1 - np.arange(n_steps)[:, None]  # (steps, H)
        alive = k >= 1
        ka = np.where(alive, k, 1)
        H = len(L)
        K = np.empty((n_steps, H, N_ACTION, N_STATE))  # (steps, H, 3, 10)
        Kg = np.empty((n_steps, H, N_ACTION, 3))  # (steps, H, 3, 3)
        Huu = np.empty((n_steps, H, N_ACTION, N_ACTION))
        logdet = np.empty((n_steps, H))
        for j, c in enumerate(self._caches):
            cols = self._scale_of == j
            kj = ka[:, cols]
            K[:, cols], Kg[:, cols], Huu[:, cols], logdet[:, cols] = c.K[kj], c.K_goal[kj], c.Huu[kj], c.logdet_Huu[kj]
        norm = np.where(alive, 0.5 * logdet + self._const, -np.inf)
        if self.evidence.tail == "stationary":
            for j, m in enumerate(self._lqrs):
                st = m.stationary
                dead = ~alive & (self._scale_of == j)[None, :]
                K[dead], Kg[dead], Huu[dead] = st.K, st.K_goal, st.Huu
                norm[dead] = 0.5 * st.logdet_Huu + self._const
        K_by_step = np.ascontiguousarray(K.reshape(n_steps, H * 3, -1))  # one gemv per update
        # [Huu | -2 Huu K_goal]: one product gives a^T Huu and the goal-linear coefficients
        # (the temperature tau scales every term, so it costs nothing per step: Evidence)
        tau = self.evidence.temperature
        Hcat = np.ascontiguousarray(tau * np.concatenate([Huu, -2.0 * (Huu @ Kg)], axis=3))  # (steps, H, 3, 6)
        KHK = np.ascontiguousarray(Kg.transpose(0, 1, 3, 2) @ Huu @ Kg)  # K_goal^T Huu K_goal
        return K_by_step, Hcat, KHK, np.ascontiguousarray(norm[:, :, None])


    def _index_goals(self) -> None:
        """Goal-only terms of the quadratic form, once per goal set:
        ``(a - K g)^T H (a - K g) = a^T H a - 2 (a^T H K) g + g^T K^T H K g``."""
        g = self.goals
        self._goals_T = np.ascontiguousarray(g.T)
        # the goals' outer products (9, G): g^T Q g for any Q as one (. x 9)(9 x G) product
        self._goal_pairs = np.ascontiguousarray((g[:, :, None] * g[:, None, :]).reshape(len(g), 9).T)
        if self.horizon.mode == "stationary" or self.evidence.tail == "stationary":
            st = [m.stationary for m in self._lqrs]  # one DARE policy per time scale, stacked (S, ...)
            self._stat_K = np.stack([p.K for p in st])
            self._stat_Huu = np.stack([p.Huu for p in st])
            self._stat_norm = np.array([0.5 * p.logdet_Huu for p in st])[:, None] + self._const
            HK = self._stat_Huu @ np.stack([p.K_goal for p in st])
            self._stat_HK = HK
            self._stat_KHK = np.stack([p.K_goal.T for p in st]) @ HK  # (S, 3, 3)
            self._stat_Qg = np.einsum("gi,sij,gj->sg", g, self._stat_KHK, g)
        if self.horizon.mode != "stationary":
            # the normaliser minus the goal-only term, per step, hypothesis and goal: shared by the
            # posteriors of this model and horizon over the same goal positions
            def build():
                # g^T KHK g for every step, hypothesis and goal as one (steps H x 9)(9 x G)
                # product over the goals' outer products: a new goal set, or a person's own
                # stopping points, rebuild this (the einsum it replaces took 24 ms at 24 goals)
                KHK = self._KHK_by_step
                goal_terms = (KHK.reshape(-1, 9) @ self._goal_pairs).reshape(KHK.shape[0], KHK.shape[1], len(g))
                return (self.evidence.temperature * (self._norm_by_step - goal_terms),)

            (self._base_by_step,) = self.lqr.shared(("goals", self._step_key, g.tobytes()), build)
        self._goals_for = g

    def set_prior(self, prior: np.ndarray | None) -> None:
        """External prior over the current goals (e.g. the gaze prior), or None to drop it."""
        if prior is None:
            self._external_log_prior = None
        else:
            prior = np.asarray(prior, dtype=float)
            if prior.shape != (len(self.goals),) or np.any(prior < 0) or not np.all(np.isfinite(prior)):
                raise ValueError("external prior must be a finite non-negative vector, one entry per goal")
            with np.errstate(divide="ignore"):
                self._external_log_prior = np.log(prior / prior.sum())
        self._dirty = True

    # -- evidence -----------------------------------------------------------------------------
    def update(self, x: np.ndarray) -> np.ndarray:
        """Add one grid state ``x = [p, v, a, 1]``; returns the posterior (G,)."""
        x = np.asarray(x, dtype=float)
        if self._x_prev is None and self.horizon.mode == "hypotheses" and self.horizon.duration_model is not None:
            d = np.linalg.norm(self.goals - x[0:3], axis=1)
            lp = np.stack([self.horizon.goal_log_prior(d, s) for s in self.horizon.time_scales])  # (S, H, G)
            self._log_h = (self._log_s[:, None, None] + lp).reshape(-1, len(d))
        if self._x_prev is not None and not (self.exhausted and self.evidence.tail == "hold"):
            self._add_step(self._x_prev, x[3:6])
        if self._x_prev is None:
            self._start = x[0:3].copy()
        self._x_prev = x
        self._position = x[0:3]
        self.steps += 1
        self._dirty = True
        return self.probabilities

    def observe(self, t: float, p: np.ndarray) -> None:
        """The hand sample itself, before the grid states it completes (``update``): what the
        kinematic cues read (``Evidence.cues``); nothing for a posterior without them. The cues are
        read when the belief is next formed (a new state, or a new prior), not per sample: the
        belief moves at the model's rate, so a sample that completes no state leaves the published
        belief, and its encoded answer, as they were."""
        if self._cue_track is not None:
            self._cue_track.push(t, p)

    def end_reach(self) -> None:
        """The newest sample is the reach's known end (a sample marked ``reach: "end"``; an
        ended episode's last sample): the arrival's speed condition is waived at the next
        read-out (``cues.CueTrack.end``). Nothing for a posterior without an arrival."""
        if self._cue_track is not None and self.evidence.cues.arrival is not None:
            self._cue_track.end()
            self._dirty = True

    def _stationary_terms(self, x_prev: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``tau log pi_inf(u | z)`` per time scale and goal (S, G) under the DARE policy of each
        scale (Gaurav eq. 12, k -> inf)."""
        a = u + self._stat_K @ x_prev  # (S, 3)
        aH = (a[:, None, :] @ self._stat_Huu)[:, 0, :]
        aHK = (a[:, None, :] @ self._stat_HK)[:, 0, :]
        quad = (aH * a).sum(axis=1)[:, None] - 2.0 * (aHK @ self.goals.T) + self._stat_Qg
        return self.evidence.temperature * (self._stat_norm - quad)

    def _add_step(self, x_prev: np.ndarray, u: np.ndarray) -> None:
        """One ``log pi_k(u | z)`` per (hypothesis, goal). With ``a = u + K x`` (goal-free) and
        ``K z = K x - K_goal g``, the residual is ``a - K_goal g`` and its quadratic form splits
        into a goal-free part, one (H x 3)(3 x G) product and a per-goal-set constant."""
        tau = self.steps - 1  # index of the transition being added
        spread = self._spread_on
        if self.horizon.mode == "stationary":
            self._loglik += self._stationary_terms(x_prev, u)  # one hypothesis per time scale
            if spread:
                self._add_stationary_goal_terms(x_prev, u, None)
            return
        if tau >= len(self._K_by_step):
            self.exhausted = True
            if self.evidence.tail == "stationary":
                # past every hypothesis' end: each goes on with its scale's horizon-free policy
                terms = self._stationary_terms(x_prev, u)
                self._loglik += terms if len(terms) == 1 else terms[self._scale_of]
                if spread:
                    self._add_stationary_goal_terms(x_prev, u, self._scale_of)
            return
        H = self._loglik.shape[0]
        a = (self._K_by_step[tau] @ x_prev).reshape(H, 3) + u  # (H, 3)
        # [a^T Huu | -2 a^T Huu K_goal] per hypothesis: a stacked (1 x 3)(3 x 6) product (matmul
        # is about twice as fast as the equivalent einsum at these sizes)
        aH = (a[:, None, :] @ self._Hcat_by_step[tau])[:, 0, :]
        aHa = (aH[:, :3] * a).sum(axis=1)
        self._loglik += self._base_by_step[tau] - aHa[:, None] - aH[:, 3:] @ self._goals_T
        if spread:  # the same term's goal-linear coefficient and (tempered) quadratic form
            self._goal_lin -= aH[:, 3:]
            self._goal_quad += self.evidence.temperature * self._KHK_by_step[tau]

    def _add_stationary_goal_terms(self, x_prev: np.ndarray, u: np.ndarray, rows: np.ndarray | None) -> None:
        """The goal-linear coefficient ``2 tau a^T Huu K_goal`` and quadratic ``tau K_goal^T Huu
        K_goal`` of the DARE policy's term (``_stationary_terms``), per scale, onto the hypotheses'
        sums (``rows``: the scale of each hypothesis; None: one hypothesis per scale)."""
        a = u + self._stat_K @ x_prev  # (S, 3)
        lin = 2.0 * self.evidence.temperature * (a[:, None, :] @ self._stat_HK)[:, 0, :]
        quad = self.evidence.temperature * self._stat_KHK
        self._goal_lin += lin if rows is None else lin[rows]
        self._goal_quad += quad if rows is None else quad[rows]

    def _goal_spread_terms(self) -> np.ndarray:
        """``log sum_k w_k exp(1/2 s_k r^T (I + 2 s_k A)^{-1} r - 1/2 log det(I + 2 s_k A))`` per
        hypothesis and goal (H, G), ``s_k = sigma_k^2``, ``r = b - 2 A g`` (module docstring, Goal
        spread; one component ``w = 1`` without the hedge): what marginalising the end-point offset
        adds to each hypothesis' log evidence. Cached per step."""
        if self._spread_for == self.steps:
            return self._spread_terms
        s2 = self._spread_s2  # (K,)
        A, b = self._goal_quad, self._goal_lin
        # (2 A + I / sigma^2)^-1 = sigma^2 (I + 2 sigma^2 A)^-1: one 3 x 3 inverse per component
        # and hypothesis (positive definite, A being PSD), shared by every goal. r^T C^-1 r with
        # r = b - 2 A g is expanded so that the goals enter through two products (K H x 3)(3 x G)
        # and (K H x 9)(9 x G) instead of K H G small ones:
        # b^T C^-1 b - 4 (b^T C^-1 A) g + 4 g^T (A C^-1 A) g
        # C^-1 A and C^-1 b come from one product; b^T C^-1 A = (C^-1 b)^T A, C^-1 being symmetric
        AB = np.concatenate([A, b[:, :, None]], axis=2)  # (H, 3, 4)
        if len(s2) == 1:  # one spread: the same products without the component axis (20 us less at 4-10 goals)
            C_inv, det = inverse_3x3(np.eye(3) + 2.0 * s2[0] * A)
            CM = C_inv @ AB
            Cb = CM[..., 3]
            bCb = np.sum(b * Cb, axis=1)
            bCA = (Cb[:, None, :] @ A)[:, 0, :]
            ACA = (A @ CM[..., :3]).reshape(len(A), 9)
            quad = bCb[:, None] - 4.0 * (bCA @ self._goals_T) + 4.0 * (ACA @ self._goal_pairs)
            self._spread_terms = 0.5 * s2[0] * quad - 0.5 * np.log(det)[:, None]
            self._spread_parts, C_inv = None, C_inv[None]
        else:
            C_inv, det = inverse_3x3(np.eye(3) + 2.0 * s2[:, None, None, None] * A[None])  # (K, H, 3, 3)
            K, H = C_inv.shape[:2]
            CM = C_inv @ AB[None]
            Cb = CM[..., 3]
            bCb = np.sum(b[None] * Cb, axis=2)  # (K, H)
            bCA = (Cb[:, :, None, :] @ A[None]).reshape(K * H, 3)
            ACA = (A[None] @ CM[..., :3]).reshape(K * H, 9)
            quad = (bCb.reshape(K * H, 1) - 4.0 * (bCA @ self._goals_T)
                    + 4.0 * (ACA @ self._goal_pairs)).reshape(K, H, -1)
            # the scale mixture; its parts kept for the responsibilities (goal_targets). Every part
            # is finite (det >= 1), so the log-sum-exp needs no guards
            parts = 0.5 * s2[:, None, None] * quad + (self._spread_log_w[:, None] - 0.5 * np.log(det))[:, :, None]
            top = parts.max(axis=0)
            self._spread_parts = parts
            self._spread_terms = top + np.log(np.sum(np.exp(parts - top), axis=0))
        self._spread_C_inv = C_inv  # (K, H, 3, 3): the offset's posterior mean needs it too (goal_targets)
        self._spread_for = self.steps
        return self._spread_terms

    # -- reading --------------------------------------------------------------------------------
    def _model_log_prior(self) -> np.ndarray | float:
        if self.prior.kind == "distance" and self._position is not None and self.prior.beta > 0:
            d = np.sqrt(np.sum((self.goals - self._position) ** 2, axis=1))
            return -self.prior.beta * d
        return 0.0

    @property
    def log_prior(self) -> np.ndarray:
        """The goal log prior applied when the posterior is read (G,): the model's own (Gaurav
        eq. 17 at the current position, or uniform: zeros) plus the external one (Mitra eq. 1)."""
        lp = np.zeros(len(self.goals)) + self._model_log_prior()
        if self._external_log_prior is not None:
            lp = lp + self._external_log_prior
        return lp

    def _tempered(self) -> np.ndarray:
        """``tau log P(s | g, h) + log P(h | g)`` per hypothesis and goal (H, G): the accumulated
        terms carry the temperature already (it scales the per-step matrices)."""
        if self._spread_on:
            return self._loglik + self._log_h + self._goal_spread_terms()
        return self._loglik + self._log_h

    @property
    def log_likelihood(self) -> np.ndarray:
        """``log sum_h P(h) P(s | g, h)^tau`` per goal (G,) (tau = 1: the exact evidence; the
        model's own, without the cues: ``Evidence.cues`` enter at the read-out)."""
        return log_sum_exp(self._tempered(), axis=0)

    def cue_features(self) -> np.ndarray:
        """The kinematic cues of the reach so far against the goals (G, F) (``cues.CUE_FEATURES``)."""
        if self._cue_track is None:
            raise ValueError("this posterior does not track cues (its evidence has none)")
        return self._cue_track.features(self.goals)

    def _refresh(self) -> None:
        """The probabilities, Gaurav eq. 4 / Mitra eq. 2: ``p_g = sum_h exp(a_hg - M) / z`` with
        ``a`` the tempered evidence plus ``log P(h | g)`` (and the goal log prior), ``M`` its
        maximum and ``z`` the sum, so nothing is exponentiated and logged back (the published
        probabilities are the log posterior's exponentials, exact down to the smallest double).
        The log posterior itself is formed only when asked for (``log_probabilities``), by
        log-sum-exp with per-goal maxima, finite however far below the best goal a goal lies."""
        a = self._tempered()
        prior = self._external_log_prior is not None or self.prior.kind == "distance"
        cues = self.evidence.cues
        if self.evidence.tail == "hold" or prior or cues is not None:
            # dead hypotheses (-inf columns), a goal prior or the cues: through the log evidence
            # per goal
            ll = log_sum_exp(a, axis=0)
            if cues is not None:  # the pool of cues.py: w(rho) log L(g) + c(rho) . f(g)
                ll = pool(cues, self._cue_track, self.goals, ll)
            ll = ll + (self.log_prior if prior else 0.0)
            if not np.any(np.isfinite(ll)):  # every goal impossible (a zero external prior everywhere)
                ll = np.zeros_like(ll)
            a = ll[None, :]
        top = a.max()
        w = np.exp(a - top)
        w = w[0] if w.shape[0] == 1 else w.sum(axis=0)
        p = w / w.sum()
        floor = self.prior.floor
        if floor > 0:
            p = (1.0 - floor) * p + floor / len(p)
        self._read = a
        self._logp_current = None
        self._p_current_post = p
        self._dirty = False

    @property
    def probabilities(self) -> np.ndarray:
        if self._dirty:
            self._refresh()
        return self._p_current_post

    @property
    def log_probabilities(self) -> np.ndarray:
        """The log posterior itself (G,), not the log of the rounded probabilities: finite for every
        goal whose likelihood and prior are, however small (the floor as a log-space mixture
        ``log((1 - f) p + f / G)``)."""
        if self._dirty:
            self._refresh()
        if self._logp_current is None:
            ll = log_sum_exp(self._read, axis=0)
            logp = ll - log_sum_exp(ll)
            floor = self.prior.floor
            if floor > 0:
                logp = np.logaddexp(np.log1p(-floor) + logp, np.log(floor / len(logp)))
            self._logp_current = logp
        return self._logp_current

    # -- forecast ---------------------------------------------------------------------------------
    def steps_to_go(self) -> np.ndarray:
        """Per goal, the remaining steps under its most probable horizon hypothesis (G,)."""
        G = len(self.goals)
        if self.horizon.mode == "stationary":
            return np.full(G, -1)
        best = np.argmax(self._tempered(), axis=0)
        return np.maximum(self._lengths[best] - self.steps, 0)

    def time_scale_probabilities(self) -> np.ndarray:
        """``P(s | s_{1:n})`` over the time-scale hypotheses (S,): the within-reach estimate of the
        person's tempo relative to the training people (1 entry for a model without scales)."""
        a = self._tempered() + self.log_prior[None, :]
        S = len(self._lqrs)
        per_scale = log_sum_exp(a.reshape(S, -1), axis=1)
        return np.exp(per_scale - log_sum_exp(per_scale))

    def _best_scale(self) -> np.ndarray:
        """Per goal, the time scale (index) of its most probable hypothesis (G,)."""
        if len(self._lqrs) == 1:
            return np.zeros(len(self.goals), dtype=int)
        return self._scale_of[np.argmax(self._tempered(), axis=0)]

    def goal_targets(self) -> np.ndarray:
        """Where the hand is expected to end for each goal (G, 3): the goal's position, and with a
        goal spread its posterior mean under the goal's most probable hypothesis,
        ``g + sum_k P(k | s, g, h) (2 A_h + I / sigma_k^2)^{-1} r_h(g)`` (the end-point offset's
        Gaussian posterior given the reach so far, per spread component ``k`` weighed by its
        responsibility: module docstring, Goal spread)."""
        if not self._spread_on or self._x_prev is None:
            return self.goals
        best = np.argmax(self._tempered(), axis=0)  # (G,); also fills the read-out's C^-1
        r = self._goal_lin[best] - 2.0 * np.einsum("gij,gj->gi", self._goal_quad[best], self.goals)
        # (2 A + I / sigma^2)^-1 r = sigma^2 C^-1 r, C^-1 as the read-out computed it
        shift = np.einsum("kgij,gj->kgi", self._spread_C_inv[:, best], r) * self._spread_s2[:, None, None]
        if self._spread_parts is None:
            return self.goals + shift[0]
        cols = np.arange(len(best))
        resp = np.exp(self._spread_parts[:, best, cols] - self._spread_terms[best, cols])  # (K, G)
        return self.goals + np.einsum("kg,kgi->gi", resp, shift)

    def forecast(self, steps: int = 30, with_cov: bool = False, weights: np.ndarray | None = None) -> Forecast:
        """Mean future path per goal from the current state (``steps + 1`` rows, row 0 the current
        position), the kind of ``self.path`` (``daemon.model.paths``), with covariances
        ``S <- Acl S Acl^T + B Su B^T`` of the closed loop; the mixture weighs the paths by
        ``weights`` (G,), by default this posterior's probabilities."""
        if self._x_prev is None:
            raise ValueError("no state yet")
        targets = self.goal_targets()
        if self.path.kind == "minimum_jerk":
            means, cov, togo = self._minimum_jerk_paths(targets, steps, with_cov)
        else:
            means, cov, togo = self._closed_loop_paths(targets, steps, with_cov)
        G = len(self.goals)
        weights = self.probabilities if weights is None else weights
        mixture = (weights @ means.reshape(G, -1)).reshape(means.shape[1], 3)
        return Forecast(means=means, mixture=mixture, cov=cov, steps_to_go=togo)

    def _closed_loop_paths(self, targets: np.ndarray, steps: int, with_cov: bool) -> tuple:
        """``z <- (A - B K_k) z`` down each goal's most probable remaining time-to-go (stationary:
        the DARE gain), back in world coordinates by adding ``x_g``. Once time-to-go is 0 the path
        holds still under the ``hold`` tail and follows the DARE policy under the ``stationary``
        one, as the evidence scores those steps.

        Both are linear in the current state, so they come from per-model tables of the
        closed-loop transitions (``ForecastTables``): one gather and one product per call."""
        togo = self.steps_to_go()
        stationary = self.horizon.mode == "stationary"
        G = len(self.goals)
        k = np.zeros(G, dtype=int) if stationary else togo
        # past its time, a hypothesis goes on with the DARE policy (Evidence.tail "stationary")
        past = np.zeros(G, bool) if stationary or self.evidence.tail != "stationary" else togo == 0
        z = np.repeat(self._x_prev[None, :], G, axis=0)
        z[:, 0:3] -= targets
        scale = self._best_scale()
        means = np.empty((G, steps + 1, 3))
        cov = np.empty((G, steps + 1, 3, 3)) if with_cov else None
        for j in np.unique(scale):
            # each goal's path under the time scale of its most probable hypothesis
            for on_dare in (False, True):
                gi = np.nonzero((scale == j) & (past == on_dare))[0]
                if len(gi) == 0:
                    continue
                if on_dare or stationary:
                    tables, kj = self._lqrs[j].forecast_tables(steps, stationary=True), np.zeros(len(gi), int)
                else:
                    tables = self._lqrs[j].forecast_tables(steps, k_max=int(togo.max()) if len(togo) else 1)
                    kj = k[gi]
                if (kj == kj[0]).all():
                    # one time-to-go for these goals (one hypothesis leads them, or stationary): one
                    # (G x n)(n x 3S) product instead of a gather of G tables
                    table = tables.position[kj[0]]  # (S, 3, n)
                    means[gi] = (z[gi] @ table.reshape(-1, table.shape[-1]).T).reshape(len(gi), table.shape[0], 3)
                else:
                    means[gi] = np.einsum("gsij,gj->gsi", tables.position[kj], z[gi])
                if with_cov:
                    cov[gi] = tables.covariance[kj]
        means += targets[:, None, :]
        return means, cov, togo

    def _remaining_states(self) -> np.ndarray:
        """Per goal, the states still to come (G,), from the training durations alone
        (``paths.remaining_states``; ``known``: the reach's own length), capped at the longest
        horizon length (the tables' extent)."""
        if self.horizon.mode == "known":
            return np.full(len(self.goals), max(int(self._lengths[0]) - self.steps, 1))
        h = self.horizon
        left = remaining_states(np.asarray(h.lengths), np.asarray(h.log_prior), h.duration_model,
                                np.linalg.norm(self.goals - self._start, axis=1), self.steps)
        return np.minimum(left, int(self._lengths.max()))

    def _minimum_jerk_paths(self, targets: np.ndarray, steps: int, with_cov: bool) -> tuple:
        """The quintic to each goal's expected end point over its remaining time (module
        ``paths``), covariances of the trained closed loop at that time-to-go."""
        togo = self._remaining_states()
        x = self._x_prev
        dt = self.lqr.dt
        means = minimum_jerk(x[0:3], x[3:6], x[6:9], targets, togo * dt, dt * np.arange(steps + 1))
        cov = None
        if with_cov:
            tables = self.lqr.forecast_tables(steps, k_max=int(self._lengths.max()))
            cov = tables.covariance[togo]
        return means, cov, togo
