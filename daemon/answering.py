"""Answering: a subject's belief as a prediction message, within the sample's budget.

Budget (per sample, from its arrival): after the posterior update, the forecast is computed only
if what is left of ``budget_ms`` holds the forecast's expected cost (a running mean of its
measured cost) and ``forecast_reserve_ms`` for publishing; the posterior itself is never skipped.
A sample answered after its budget is an overrun (counted, and flagged in the prediction).

Cost: the per-goal forecast paths change only with a new model state, so between two states a
forecast is the cached paths re-weighted by the current belief; and a prediction whose belief has
not moved re-uses its encoded template (``PredictionTemplate``), costing the per-sample fields only.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, Protocol

import numpy as np

from intentd.daemon.config import Config
from intentd.daemon.counters import Counters, LatencyRing
from intentd.daemon.model.served import ServedModel
from intentd.daemon.reporting import ErrorReporter
from intentd.daemon.subject import Subject
from intentd.protocol import messages as m

__all__ = ["Answerer", "PredictionSink"]

log = logging.getLogger("intentd.runtime")


class PredictionSink(Protocol):
    def publish_prediction(self, subject: str, payload: bytes) -> None: ...


class Answerer:
    """Builds, encodes and publishes the predictions of every subject."""

    def __init__(self, cfg: Config, model: ServedModel, reporter: ErrorReporter, sink: PredictionSink,
                 latency: LatencyRing, clock: Callable[[], float] = time.perf_counter, forecast_cost_s: float = 0.0):
        self.cfg = cfg
        self.model = model
        self.reporter = reporter
        self.counters: Counters = reporter.counters
        self.sink = sink
        self.latency = latency
        self.clock = clock
        self.forecasts = cfg.posterior.forecast and model.forecasts
        self.forecast_step_s = model.forecast_step_s
        self.budget_s = cfg.daemon.budget_ms / 1e3
        self.forecast_deadline_s = (cfg.daemon.budget_ms - cfg.daemon.forecast_reserve_ms) / 1e3
        self.forecast_cost_s = forecast_cost_s  # running mean of the forecast's measured cost

    def answer(self, subject: Subject, arrived: float) -> None:
        """Forecast if the budget allows, then publish the prediction answering the last sample."""
        prob = subject.probabilities()
        subject.last_prob = prob
        weights = prob.tolist()
        cache, extra = subject.answer, self.counters.extra
        if not (self.forecasts and subject.posterior.steps > 0):
            cache.last_forecast = None
        else:
            cached = cache.forecast_cache
            if cached is not None and cached[0] == subject.posterior.steps:
                # no new state since the last forecast: the same per-goal paths (they depend on
                # the state and the horizon evidence only), re-weighted by the current posterior --
                # or, when the posterior has not moved either, the very same forecast
                if cache.last_forecast is None or cache.forecast_weights != weights:
                    cache.last_forecast = self._reweighted_forecast(prob, cached)
                    cache.forecast_weights = weights
                extra["forecasts_reused"] += 1
            else:
                cache.last_forecast = None
                # measured before the forecast: what is left of the budget must hold the forecast's
                # expected cost and the reserve for publishing
                start = self.clock()
                if start - arrived + self.forecast_cost_s <= self.forecast_deadline_s:
                    cache.last_forecast = self._forecast(subject, prob)
                    cache.forecast_weights = weights
                    cost = min(self.clock() - start, self.budget_s)
                    self.forecast_cost_s += 0.1 * (cost - self.forecast_cost_s)
                    extra["forecasts"] += 1
                else:
                    extra["forecasts_skipped"] += 1
                    # forget a slow spell (a first call, a noisy neighbour) so forecasts resume
                    self.forecast_cost_s *= 0.98
        self.publish(subject, state="reaching", arrived=arrived, weights=weights)

    def _forecast(self, subject: Subject, prob: np.ndarray) -> m.Forecast | None:
        steps = self.cfg.posterior.forecast_steps
        fc = subject.posterior.forecast(steps=steps, with_cov=self.cfg.posterior.forecast_covariance, weights=prob)
        cov = self.model.forecast_spread(subject.posterior, fc)  # calibrated when the model carries one
        cov = None if cov is None else 0.5 * (cov + np.swapaxes(cov, -1, -2))
        message = self._forecast_message(fc.means, fc.mixture, cov)
        subject.answer.forecast_cache = (subject.posterior.steps, fc.means, cov, message)
        return message

    def _reweighted_forecast(self, prob: np.ndarray, cache: tuple) -> m.Forecast | None:
        """The cached forecast's paths with the mixture of the current posterior: only the mixture
        is new, so only it is checked (``Forecast.reweighted``); a refused forecast is rebuilt and
        refused (and counted) again, as a fresh one would be."""
        _, means, cov, validated = cache
        if validated is None:
            return self._forecast_message(means, mixture(prob, means), cov)
        try:
            return validated.reweighted(mixture(prob, validated.mean))
        except m.MessageError as exc:
            self.counters.count("forecast-invalid")
            log.debug("forecast dropped: %s", exc)
            return None

    def _forecast_message(self, means: np.ndarray, mix: np.ndarray, cov: np.ndarray | None) -> m.Forecast | None:
        """The forecast message of per-goal paths and their mixture ``sum_g P(g) mean_g``."""
        try:
            return m.Forecast(dt=self.forecast_step_s, mean=means, mixture=mix, cov=cov)
        except m.MessageError as exc:  # e.g. a diverging path beyond the position bound
            self.counters.count("forecast-invalid")
            log.debug("forecast dropped: %s", exc)
            return None

    def publish(self, subject: Subject, state: str, arrived: float | None = None, weights: list | None = None) -> None:
        """Publish the subject's current belief answering its last sample (``weights``: the
        belief's probabilities as a list, when the caller has them)."""
        t, seq = subject.last_sample
        cache = subject.answer
        if state == "idle" or subject.last_prob is None:
            G = len(subject.goal_set.ids)
            prob = np.full(G, 1.0 / G)
        else:
            prob = subject.last_prob
        if arrived is not None:
            proc_s = self.clock() - arrived
            cache.last_proc_us, cache.last_overrun = proc_s * 1e6, proc_s > self.budget_s
        forecast = cache.last_forecast if state == "reaching" else None
        goal_set = subject.goal_set
        if weights is None or prob is not subject.last_prob:
            weights = prob.tolist()
        stamp = self.reporter.wall_time()
        try:
            template = cache.template
            if (template is None or cache.template_for[0] is not goal_set or cache.template_for[1] != state
                    or cache.template_for[2] is not forecast or cache.template_for[3] != weights):
                # the belief moved: encode its fields once (PredictionTemplate); until it moves
                # again, an answer costs the five per-sample fields only
                if cache.checked_goal_set is goal_set:
                    # names and ids were checked with this goal set; t and seq come from a decoded
                    # sample; prob is checked, map and entropy derived from it (Prediction.trusted)
                    msg = m.Prediction.trusted(
                        t=t, seq=seq, subject=subject.name, goal_set=goal_set.name, ids=goal_set.ids, prob=prob,
                        state=state, forecast=forecast, proc_us=proc_us(cache.last_proc_us),
                        overrun=cache.last_overrun, stamp=stamp)
                else:
                    msg = self.prediction(m.Prediction, subject, prob, state)
                    cache.checked_goal_set = goal_set
                template = cache.template = m.PredictionTemplate(msg, dtype=self.cfg.posterior.forecast_dtype)
                cache.template_for = (goal_set, state, forecast, weights)
            else:
                self.counters.extra["answers_reused"] += 1
            payload = template.encode(t=t, seq=seq, proc_us=proc_us(cache.last_proc_us),
                                      overrun=cache.last_overrun, stamp=stamp)
        except m.MessageError as exc:
            self.counters.count("internal-error")
            log.error("prediction for %s not encodable: %s", subject.name, exc)
            return
        self.sink.publish_prediction(subject.name, payload)
        self.counters.predictions += 1
        if arrived is not None:
            # latency and overrun are measured at publication, the end of the sample's way
            proc_s = self.clock() - arrived
            self.latency.add(proc_s * 1e6)
            if proc_s > self.budget_s:
                self.counters.overruns += 1

    def prediction(self, cls, subject: Subject, prob: np.ndarray, state: str, **extra):
        """A validated ``Prediction`` (or ``Belief``: ``cls``) of ``prob`` for the subject's last sample."""
        t, seq = subject.last_sample
        ids = subject.goal_set.ids
        best = int(np.argmax(prob))
        cache = subject.answer
        return cls(t=t, seq=seq, subject=subject.name, goal_set=subject.goal_set.name, ids=ids,
                   prob=prob, map=ids[best], entropy=m.entropy_nats(prob), state=state,
                   forecast=cache.last_forecast if state == "reaching" else None,
                   proc_us=proc_us(cache.last_proc_us), overrun=cache.last_overrun,
                   stamp=self.reporter.wall_time(), **extra)

    def belief(self, subject: Subject) -> m.Belief | None:
        """The subject's current belief (``{prefix}/{subject}/belief``), or None before any sample."""
        if subject.goal_set is None or subject.last_sample is None:
            return None
        if subject.reaching and subject.last_prob is not None:
            prob, state = subject.last_prob, "reaching"
        else:
            G = len(subject.goal_set.ids)
            prob, state = np.full(G, 1.0 / G), "idle"
        log_prob = np.log(np.maximum(prob, 1e-300))
        return self.prediction(m.Belief, subject, prob, state,
                               steps=subject.samples_in_reach if state == "reaching" else 0, log_prob=log_prob)


def mixture(prob: np.ndarray, means: np.ndarray) -> np.ndarray:
    """The mixture path ``sum_g P(g) mean_g`` (S, 3) of per-goal paths (G, S, 3): one (G) x (G, 3S)
    product."""
    return (prob @ means.reshape(len(prob), -1)).reshape(means.shape[1], 3)


def proc_us(value: float) -> float:
    """A processing time as the contract bounds it: [0, MAX_PROC_US] us."""
    return min(max(value, 0.0), m.MAX_PROC_US)
