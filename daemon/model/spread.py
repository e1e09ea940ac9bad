"""The calibrated spread of the hand-path forecast: what the model's covariances mean, fitted.

The inverse-LQR forecast's covariance (``GoalPosterior.forecast(with_cov=True)``) is the policy's
own noise propagated down the remaining horizon; measured against held-out people it is too narrow
early in a reach and too wide late (README, "The hand-path forecast"). The calibration is

    Sigma_gj <- s_{b,j}^2 (Sigma_gj + eps^2 I)

with a scale ``s`` per look-ahead step ``j`` and per bin ``b`` of the model's reach progress
``n / (n + k)`` (:func:`reach_progress`: n model steps seen, k to go for the MAP goal's most
probable horizon hypothesis, known live), and ``eps`` = :data:`COVARIANCE_FLOOR_M` so that a
degenerate covariance still has a spread. The scales are fitted on held-out people
(``intentd.tools.forecast_eval.fit_spread_calibration``) in one of two ways, recorded as ``fit``:

- ``"coverage"`` (``level`` alpha, 0.9 by default): ``s_{b,j}`` is the smallest scale at which
  the mixture's highest-density region of probability alpha holds ``ceil(alpha n)`` of the
  ``n`` calibration truths of bin b at step j -- the empirical alpha-quantile of each truth's
  critical scale (``fit_spread_coverage``). People's deviations from the mean path are
  heavier-tailed than a Gaussian, so no single scale makes every level right: this one makes the
  alpha region (what the robot's capture rule uses) mean what it says; lower levels over-cover.
- ``"likelihood"``: ``s_{b,j}`` maximises the calibration truths' mixture likelihood
  (``fit_spread_scale``); under-covers the 90% region. A model file whose ``forecast_spread``
  has no ``fit`` key was fitted so and is served unchanged.

This module only applies the scales, so the daemon serves exactly what the evaluation measured.
(Our extension of the seeds: neither fits the forecast's spread.)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SpreadCalibration", "calibrated", "reach_progress", "COVARIANCE_FLOOR_M"]

COVARIANCE_FLOOR_M = 1e-3


def reach_progress(states_seen: int, steps_to_go: np.ndarray, weights: np.ndarray) -> float:
    """``n / (n + k)``: the share of the reach done by the MAP goal's most probable horizon
    hypothesis (n grid steps seen, k to go); NaN without hypotheses (stationary policy)."""
    k = int(np.asarray(steps_to_go)[int(np.argmax(weights))])
    n = max(int(states_seen) - 1, 0)
    return math.nan if k < 0 else n / max(n + k, 1)


@dataclass(frozen=True)
class SpreadCalibration:
    """``Sigma_gj <- s_{b,j}^2 (Sigma_gj + eps^2 I)``: a scale per look-ahead step j and per bin b
    of the model's reach progress (:func:`reach_progress`, known live), bins at the calibration
    set's quartiles. Early in a reach the mean path is worst and the raw spread narrowest, late the
    reverse; one scale per step alone over-covers late and under-covers early. Within a bin the
    per-step scales are fitted to the coverage of the mixture's ``level`` region (``fit`` =
    ``"coverage"``, ``tools.forecast_eval.fit_spread_coverage``) or by likelihood (``"likelihood"``,
    ``tools.forecast_eval.fit_spread_scale``; model files from before the coverage fit). (A factor
    on top of the likelihood scales aimed at 90% coverage of the MAP ellipsoid, or of the nearest
    likely goal's, was tried on the synthetic handover set and made coverage worse at some
    fractions: not kept; the coverage fit targets the mixture's own region instead.)

    ``edges`` (B + 1,) progress bin edges (outer ones infinite), ``scale`` (B, J); ``fit`` and
    ``level`` say how the scales were fitted (applying them does not depend on it)."""

    edges: np.ndarray
    scale: np.ndarray
    fit: str = "likelihood"  # how the scales were fitted (a model file without the key: likelihood)
    level: float | None = None  # the region's probability a coverage fit matched

    def bin(self, progress: float) -> int:
        if not math.isfinite(progress):
            return len(self.scale) // 2
        return int(np.clip(np.searchsorted(self.edges, progress, side="right") - 1, 0, len(self.scale) - 1))

    def apply(self, cov: np.ndarray, progress: float) -> np.ndarray:
        """Calibrated covariances of steps 1..J (G, J, 3, 3)."""
        return calibrated(cov, self.scale[self.bin(progress)][: cov.shape[1]])

    def for_forecast(self, cov: np.ndarray, progress: float) -> np.ndarray:
        """The same for a served forecast (G, S, 3, 3) whose row 0 is the current position: row
        j >= 1 takes step j's scale (row 0 the first's; steps past the fitted ones the last's)."""
        scale = self.scale[self.bin(progress)]
        return calibrated(cov, scale[np.clip(np.arange(cov.shape[1]) - 1, 0, len(scale) - 1)])

    def for_posterior(self, posterior, forecast) -> np.ndarray:
        """The handover's ``spread``: a served forecast's calibrated covariances, binned by the
        progress of the posterior that made it."""
        progress = reach_progress(posterior.steps, forecast.steps_to_go, posterior.probabilities)
        return self.for_forecast(forecast.cov, progress)

    def to_dict(self) -> dict:
        return {"progress_edges": [float(e) if math.isfinite(e) else None for e in self.edges],
                "scale": self.scale.tolist(), "fit": self.fit,
                **({} if self.level is None else {"level": float(self.level)})}

    @classmethod
    def from_dict(cls, d: dict) -> "SpreadCalibration":
        """From a model file's ``forecast_spread``; ValueError naming what is wrong."""
        if not isinstance(d, dict):
            raise ValueError("forecast_spread must be an object")
        edges = [(-math.inf if i == 0 else math.inf) if e is None else e
                 for i, e in enumerate(d.get("progress_edges") or [])]
        scale = np.asarray(d.get("scale"), dtype=float)
        edges = np.asarray(edges, dtype=float)
        if edges.ndim != 1 or len(edges) < 2 or scale.ndim != 2 or scale.shape[0] != len(edges) - 1 or scale.shape[1] < 1:
            raise ValueError(f"forecast_spread: {len(edges)} edges for scale of shape {list(scale.shape)}")
        if not (np.all(np.isfinite(scale)) and np.all(scale > 0) and np.all(scale <= 1e3)):
            raise ValueError("forecast_spread.scale: every scale must be finite, > 0 and <= 1000")
        if not (np.all(np.diff(edges) > 0) and np.all(np.isfinite(edges[1:-1]))):
            raise ValueError("forecast_spread.progress_edges must increase, only the outer ones infinite")
        fit, level = d.get("fit", "likelihood"), d.get("level")
        if fit not in ("likelihood", "coverage"):
            raise ValueError(f"forecast_spread.fit must be 'likelihood' or 'coverage', not {fit!r}")
        if level is not None and not (isinstance(level, (int, float)) and 0.0 < level < 1.0):
            raise ValueError(f"forecast_spread.level must lie in (0, 1), not {level!r}")
        return cls(edges, scale, fit, None if level is None else float(level))


def calibrated(cov: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``s_j^2 (C + eps^2 I)`` per step (module docstring); cov (G, J, 3, 3), scale (J,)."""
    return (scale ** 2)[None, :, None, None] * (cov + COVARIANCE_FLOOR_M ** 2 * np.eye(3))
