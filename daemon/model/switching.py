"""The intent-switch filter: a person may change their mind mid-reach.

Intent-switch hazard ``h`` (off by default): a person may change their mind. With per-step
switching probability ``h`` to a uniformly chosen goal the goal is a hidden Markov chain, and the
forward filter over goals is

    b_t(g) ∝ l_t(g) [(1 - h) b_{t-1}(g) + h / G],     l_t(g) = P(s_t | s_{1:t-1}, g)

(an HMM forward step on top of Gaurav eq. 12's per-step policy likelihood; ``l_t`` is taken as the
increment of the posterior's horizon-marginal log likelihood, exact for the stationary horizon and
an approximation under horizon hypotheses, whose horizon belief is not reset at a switch). The
goal prior (Gaurav eq. 17 / Mitra eq. 1) is applied at readout as in the posterior:
``p(g) ∝ prior(g) b_t(g)`` (Mitra eq. 2). With ``h = 0`` the posterior's own probabilities are used
unchanged. Without the hazard a likelihood ratio accumulated early can make a goal practically
impossible for the rest of the reach; with it no goal falls below ``h/G`` before the evidence of
the current step, so a wrong early belief can recover.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["IntentSwitchFilter"]


class IntentSwitchFilter:
    """Forward filter over goals with a per-step switching hazard (module docstring):
    ``b_t(g) ∝ l_t(g) [(1 - h) b_{t-1}(g) + h / G]`` in log space."""

    def __init__(self, hazard: float, n_goals: int):
        if not 0.0 <= hazard < 1.0:
            raise ValueError("hazard must be in [0, 1)")
        self.hazard = float(hazard)
        self.reset(n_goals)

    def reset(self, n_goals: int) -> None:
        self.log_b = np.full(n_goals, -math.log(n_goals))
        self._prev_loglik: np.ndarray | None = None

    def step(self, loglik: np.ndarray) -> None:
        """One grid state absorbed; ``loglik`` is the posterior's log likelihood per goal so far."""
        if self._prev_loglik is None:
            increment = loglik
        else:
            with np.errstate(invalid="ignore"):
                increment = loglik - self._prev_loglik
            increment = np.where(np.isfinite(increment), increment, np.where(np.isneginf(loglik), -np.inf, 0.0))
        self._prev_loglik = loglik.copy()
        b = np.exp(self.log_b)
        mixed = (1.0 - self.hazard) * b + self.hazard / len(b)  # the switching step
        with np.errstate(divide="ignore"):
            log_b = np.log(mixed) + increment
        top = np.max(log_b)
        if not np.isfinite(top):  # no goal explains the step: keep the mixed belief
            log_b = np.log(mixed)
            top = np.max(log_b)
        log_b -= top + math.log(np.sum(np.exp(log_b - top)))
        self.log_b = log_b

    def probabilities(self, log_prior: np.ndarray | float, floor: float = 0.0) -> np.ndarray:
        """``p(g) ∝ prior(g) b_t(g)`` (Mitra eq. 2), then the posterior's uniform floor."""
        logp = self.log_b + log_prior
        top = np.max(logp)
        if not np.isfinite(top):
            logp = self.log_b
            top = np.max(logp)
        p = np.exp(logp - top)
        p /= p.sum()
        if floor > 0:
            p = (1.0 - floor) * p + floor / len(p)
        return p
