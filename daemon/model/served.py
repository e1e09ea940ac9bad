"""The served-model interface: what the daemon's runtime asks of a goal model, and nothing else.

Every model kind the daemon serves implements :class:`ServedModel`; the runtime knows models only
through it (no probing of attributes). A served model makes two per-subject objects:

- a :class:`ServedTrack`, turning timed hand positions into the model's states
  (``push(t, p) -> [(t_k, state_k), ...]``, zero or more per sample);
- a :class:`ServedPosterior` over a goal set of ``G`` goals, updated once per state.

Per subject the runtime runs exactly what ``predict_proba`` runs for an episode: at reach onset
``track.reset(); posterior.reset()``; for each sample ``for (t_k, x) in track.push(t, p):
posterior.update(x)``, after ``posterior.observe(t, p)``; the answer to that sample carries
``posterior.probabilities``.

The loop's tick (staleness, status, the watchdog) is the daemon's own (``[daemon] tick_hz``):
a model's time step, where it has one, is the step of its states and forecasts only.

Implementations: :class:`ServedInverseLQR` here (``kind = "inverse-lqr"``, Gaurav eq. 12-17),
:class:`~.grid_predictor.ServedGridModel` (``"grid"``, ``"medirl"``, Mitra eq. 2 and 8) and
:class:`~.pooled.ServedPooled` (``"pooled"``: one of those stacked with the reach shape).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol

import numpy as np

from intentd.daemon.model.posterior import Forecast, Prior

__all__ = ["ServedModel", "ServedPosterior", "ServedTrack", "ServedInverseLQR", "served_model"]


class ServedTrack(Protocol):
    """A subject's stream of hand samples as model states."""

    def reset(self) -> None: ...

    def push(self, t: float, p: np.ndarray) -> list[tuple[float, Any]]:
        """The states that sample ``(t, p)`` completes, each with its time (possibly none)."""
        ...


class ServedPosterior(Protocol):
    """The belief over one goal set. Shapes: ``G`` goals; ``probabilities``, ``log_likelihood``
    and ``log_prior`` are (G,); ``probabilities`` sums to one."""

    steps: int  # states absorbed since the last reset
    prior: Prior  # the model's own goal prior (its ``floor`` is applied at readout)

    @property
    def probabilities(self) -> np.ndarray: ...

    @property
    def log_likelihood(self) -> np.ndarray: ...

    @property
    def log_prior(self) -> np.ndarray: ...

    def reset(self, goal_positions: np.ndarray | None = None) -> None: ...

    def update(self, state: Any) -> np.ndarray: ...

    def observe(self, t: float, p: np.ndarray) -> None:
        """The hand sample itself, before the states it completes (what sample-level cues read;
        nothing for a model without them)."""
        ...

    def end_reach(self) -> None:
        """The newest sample is the reach's known end (a sample marked ``reach: "end"``): the
        arrival reads where the hand is, whatever its speed (``cues``, Arrival)."""
        ...

    def set_prior(self, prior: np.ndarray | None) -> None:
        """An external goal prior (the gaze prior, Mitra eq. 1), fused by Bayes (Mitra eq. 2);
        None returns to the model's own."""
        ...

    def forecast(self, steps: int = 30, with_cov: bool = False, weights: np.ndarray | None = None) -> Forecast:
        """Per-goal mean hand paths (G, steps, 3), their mixture by ``weights`` and optionally
        the spread (G, steps, 3, 3), at :attr:`ServedModel.forecast_step_s`."""
        ...


class ServedModel(ABC):
    """A goal model as the daemon serves it."""

    kind: str  # the model file's kind
    forecasts: bool = True  # whether its posteriors forecast the hand's path

    @abstractmethod
    def new_track(self) -> ServedTrack: ...

    @abstractmethod
    def new_posterior(self, goal_positions: np.ndarray) -> ServedPosterior: ...

    @property
    @abstractmethod
    def forecast_step_s(self) -> float:
        """Seconds between two points of a forecast path (the message's ``dt``)."""

    @property
    def state_step_s(self) -> float | None:
        """Seconds between two model states, when the model resamples the stream (serving limits
        bound it); None when every sample is a state."""
        return None

    @property
    def horizon_mode(self) -> str:
        return "?"

    @property
    def forecast_path(self) -> str:
        """What the forecast's mean paths are (the status reports it): the model's own kind of path."""
        return "?"

    @property
    def horizon_lengths(self) -> tuple[int, ...]:
        """The horizon hypotheses' lengths in states (serving limits bound them); () if none."""
        return ()

    @property
    def hypotheses(self) -> int:
        """Hypotheses each state updates per goal (serving limits bound their cost): one per
        horizon length, at least one."""
        return max(1, len(self.horizon_lengths))

    @property
    def grid_cells(self) -> int:
        """Cells of the model's grid (serving limits bound them); 0 without a grid."""
        return 0

    @property
    def adapts(self) -> bool:
        """Whether a subject's time scale can adapt (:meth:`expected_duration` is known)."""
        return False

    def expected_duration(self, start: np.ndarray, goal: np.ndarray) -> float | None:
        """Seconds the training people typically take from ``start`` to ``goal`` (adaptation's
        reference; asked only when :attr:`adapts`); None for a model without such a duration
        (a grid model's walk has no time of its own)."""
        return None

    def forecast_spread(self, posterior: ServedPosterior, forecast: Forecast) -> np.ndarray | None:
        """The covariances (G, S, 3, 3) to serve with ``forecast`` (made by ``posterior``): the
        model's own unless it carries a calibration; None when the forecast has none."""
        return forecast.cov

    @property
    def end_offset_reference(self) -> tuple[float, float] | None:
        """``(model goal spread (m), training people's mean squared end-point offset per axis
        (m^2))`` when a person's own offset can widen the spread (adaptation: the posterior's
        ``set_goal_spread``); None when it cannot."""
        return None

    def warm_up(self, forecast_steps: int) -> None:
        """Build what every subject shares (tables, caches) before serving, so that the first
        subject's first reach costs what later ones do; by default nothing to build."""


class ServedInverseLQR(ServedModel):
    """An :class:`~.inverse_lqr.InverseLQRPredictor` served: the soft-LQR posterior (Gaurav eq.
    12-17) over :class:`~intentd.daemon.estimation.HandTrack` states on the model's grid."""

    kind = "inverse-lqr"

    def __init__(self, predictor):
        self.predictor = predictor

    def new_track(self):
        return self.predictor.new_track()

    def new_posterior(self, goal_positions: np.ndarray):
        return self.predictor.new_posterior(goal_positions)

    @property
    def forecast_step_s(self) -> float:
        return float(self.predictor.dt)

    @property
    def state_step_s(self) -> float:
        return float(self.predictor.dt)

    @property
    def horizon_mode(self) -> str:
        return self.predictor.horizon.mode

    @property
    def forecast_path(self) -> str:
        return self.predictor.forecast_path.kind

    @property
    def horizon_lengths(self) -> tuple[int, ...]:
        return tuple(self.predictor.horizon.lengths or ())

    @property
    def hypotheses(self) -> int:
        """One per (time scale, length) pair (``Horizon.time_scales``)."""
        return max(1, len(self.horizon_lengths)) * len(self.predictor.horizon.time_scales)

    @property
    def adapts(self) -> bool:
        return True

    def expected_duration(self, start: np.ndarray, goal: np.ndarray) -> float:
        return self.predictor.expected_duration(start, goal)

    def warm_up(self, forecast_steps: int) -> None:
        """The posterior's per-step tables (shared by every posterior of the model) and every time
        scale's forecast tables for ``forecast_steps``."""
        self.new_posterior(np.zeros((1, 3)))
        horizon = self.predictor.horizon
        k_max = max(horizon.lengths) if horizon.lengths else 1
        for s in horizon.time_scales:
            lqr = self.predictor.lqr.time_scaled(s)
            lqr.forecast_tables(forecast_steps, stationary=True)
            if horizon.mode == "hypotheses":
                for k in sorted(set(horizon.lengths)):
                    lqr.forecast_tables(forecast_steps, k_max=int(k))

    @property
    def end_offset_reference(self) -> tuple[float, float] | None:
        ms = self.predictor.training_end_offset_ms
        return None if ms is None else (float(self.predictor.evidence.goal_spread), ms)

    def forecast_spread(self, posterior, forecast: Forecast) -> np.ndarray | None:
        """Calibrated by the model's ``forecast_spread`` when it has one (``daemon.model.spread``),
        binned by the reach progress of the posterior that made the forecast."""
        spread = self.predictor.spread
        if forecast.cov is None or spread is None:
            return forecast.cov
        return spread.for_posterior(posterior, forecast)


def served_model(model, *, forecast_step_s: float | None = None) -> ServedModel:
    """The model as the daemon serves it: a :class:`ServedModel` as it is; an inverse-LQR
    predictor through :class:`ServedInverseLQR`; a grid or MEDIRL model through
    :class:`~.grid_predictor.ServedGridModel` (forecast points ``forecast_step_s`` apart, by
    default :data:`~.grid_predictor.ServedGridModel.FORECAST_STEP_S`)."""
    if isinstance(model, ServedModel):
        return model
    from intentd.daemon.model.grid_predictor import GridGoalModel, ServedGridModel
    from intentd.daemon.model.inverse_lqr import InverseLQRPredictor

    if isinstance(model, InverseLQRPredictor):
        return ServedInverseLQR(model)
    if isinstance(model, GridGoalModel):
        return ServedGridModel(model, forecast_step_s=forecast_step_s)
    from intentd.daemon.model.pooled import PooledGoalModel, ServedPooled

    if isinstance(model, PooledGoalModel):
        return ServedPooled(model)
    raise ValueError(f"a {type(model).__name__} cannot be served incrementally")
