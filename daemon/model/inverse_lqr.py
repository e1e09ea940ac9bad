"""The inverse-LQR goal model as a predictor: parameters, horizon, prior and smoothing together.

This is what a model file of kind ``inverse-lqr`` holds and what the daemon serves. Prediction
for an episode runs exactly the per-sample path of the daemon: ``HandTrack`` (resample, smooth,
states) feeding a ``GoalPosterior``; row i of ``predict_proba`` is the posterior once hand sample i
has arrived.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from intentd.daemon.estimation import HandTrack, Smoothing, track_episode
from intentd.daemon.model.lqr import InverseLQR, dynamics
from intentd.daemon.model.posterior import Evidence, GoalPosterior, Horizon, Prior
from intentd.daemon.model.paths import ForecastPath
from intentd.daemon.model.spread import SpreadCalibration
from intentd.protocol.dataset import Episode, GoalSet

KIND = "inverse-lqr"


@dataclass
class InverseLQRPredictor:
    """A trained inverse-LQR goal model (a ``GoalPredictor``)."""

    lqr: InverseLQR
    horizon: Horizon
    prior: Prior = Prior()
    smoothing: Smoothing = Smoothing()
    training: dict = field(default_factory=dict)
    kind: str = KIND
    evidence: Evidence = Evidence()
    spread: SpreadCalibration | None = None  # the forecast covariance's calibration, when fitted
    # the forecast's mean path (daemon.model.paths); a file without one: the closed loop
    forecast_path: ForecastPath = ForecastPath()

    def __post_init__(self):
        self.forecast_path.check_horizon(self.horizon.mode)

    @property
    def dt(self) -> float:
        return self.lqr.dt

    def with_settings(self, *, horizon: Horizon | None = None, prior: Prior | None = None,
                      smoothing: Smoothing | None = None, evidence: Evidence | None = None,
                      forecast_path: ForecastPath | None = None) -> "InverseLQRPredictor":
        """A copy with other run-time settings (same parameters and cache). A horizon without
        lengths (``stationary``) serves the closed loop, the one path it has, unless another is
        asked for (an error)."""
        horizon = horizon or self.horizon
        if forecast_path is None:
            forecast_path = ForecastPath() if horizon.mode == "stationary" else self.forecast_path
        return replace(self, horizon=horizon, prior=prior or self.prior, smoothing=smoothing or self.smoothing,
                       evidence=evidence or self.evidence, forecast_path=forecast_path)

    def new_posterior(self, goal_positions: np.ndarray, length: int | None = None) -> GoalPosterior:
        return GoalPosterior(self.lqr, goal_positions, self.horizon, self.prior, length=length,
                             evidence=self.evidence, path=self.forecast_path)

    def new_track(self) -> HandTrack:
        return HandTrack(self.dt, self.smoothing)

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        """Posterior after each hand sample (GoalPredictor protocol). With horizon ``known`` the
        length is the episode's own number of grid states. An ``ended`` episode's last row
        knows the reach ended there (``GoalPosterior.end_reach``), as the daemon's answer to a
        sample marked ``reach: "end"`` does."""
        _, states, due = track_episode(episode.t, episode.hand, self.dt, self.smoothing)
        length = max(2, len(states)) if self.horizon.mode == "known" else None
        post = self.new_posterior(goals.positions, length=length)
        G = len(goals.ids)
        out = np.empty((len(episode.t), G))
        if prior is not None:
            prior = np.asarray(prior, dtype=float)
            per_sample = prior.ndim == 2
        fed = 0
        for i in range(len(episode.t)):
            post.observe(episode.t[i], episode.hand[i])
            while fed < due[i]:
                post.update(states[fed])
                fed += 1
            if episode.ended and i == len(episode.t) - 1:
                post.end_reach()
            if prior is not None:
                post.set_prior(prior[i] if per_sample else prior)
            out[i] = post.probabilities
        return out

    @property
    def training_end_offset_ms(self) -> float | None:
        """The training people's mean squared end-point offset per axis (m^2; the model file's
        ``training.end_offset``): the reference a person's own offset is learnt against
        (``daemon.model.adaptation``); None for a file written before it was recorded."""
        value = self.training.get("end_offset", {}).get("mean_square_per_axis_m2")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
            return None
        return float(value)

    def expected_duration(self, start: np.ndarray, goal: np.ndarray) -> float:
        """Seconds the training people typically take from ``start`` to ``goal`` (the horizon's
        expected length, ``(T - 1) dt``): the reference of a person's time scale (adaptation)."""
        length = self.horizon.expected_length(float(np.linalg.norm(np.asarray(goal) - np.asarray(start))))
        return max(length - 1.0, 1.0) * self.dt

    # -- model file v1 -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        A, B = dynamics(self.dt)
        return {
            "format": "intentd-model",
            "version": 1,
            "kind": KIND,
            "dt": self.dt,
            "A": A,
            "B": B,
            "M": self.lqr.M,
            "Mf": self.lqr.Mf,
            "horizon": self.horizon.to_dict(),
            "prior": self.prior.to_dict(),
            "smoothing": self.smoothing.to_dict(),
            "evidence": self.evidence.to_dict(),
            "training": self.training,
            "forecast_path": self.forecast_path.to_dict(),
            **({} if self.spread is None else {"forecast_spread": self.spread.to_dict()}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "InverseLQRPredictor":
        """From a parsed model file (matrices as arrays or nested lists); explains what is wrong."""
        if d.get("kind") != KIND:
            raise ValueError(f"not an inverse-lqr model (kind {d.get('kind')!r})")
        dt = float(d["dt"])
        A, B = dynamics(dt)
        for name, ref in (("A", A), ("B", B)):
            got = np.asarray(d[name], dtype=float)
            if got.shape != ref.shape or not np.allclose(got, ref, rtol=1e-12, atol=1e-12):
                raise ValueError(f"{name}: does not match the dynamics of dt={dt} (x = [p, v, a, 1], u = next velocity)")
        horizon = Horizon.from_dict(d.get("horizon", {}))
        k_max = max(horizon.lengths) if horizon.lengths else 120
        lqr = InverseLQR(np.asarray(d["M"], dtype=float), np.asarray(d["Mf"], dtype=float), dt, k_max=k_max)
        return cls(lqr=lqr, horizon=horizon, prior=Prior.from_dict(d.get("prior", {})),
                   smoothing=Smoothing.from_dict(d.get("smoothing")), training=dict(d.get("training", {})),
                   evidence=Evidence.from_dict(d.get("evidence")),
                   spread=SpreadCalibration.from_dict(d["forecast_spread"]) if d.get("forecast_spread") is not None else None,
                   forecast_path=ForecastPath.from_dict(d.get("forecast_path")))
