"""The one interface every goal model offers to the tools, the evaluation and the daemon.

A predictor turns a partial hand trajectory into a posterior over a goal set, sample by sample.
Offline estimators (``intentd.tools``) learn one with scikit-learn's contract: ``fit(...)`` returns
the estimator, learnt attributes end in ``_``, and ``predict_proba`` is the method below.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from intentd.protocol.dataset import Episode, GoalSet


@runtime_checkable
class GoalPredictor(Protocol):
    kind: str  # model-file kind: "inverse-lqr", "grid", "medirl", or a baseline's name

    def predict_proba(
        self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None
    ) -> np.ndarray:
        """Posterior over ``goals`` after each hand sample of ``episode``.

        Returns an array of shape (len(episode.t), len(goals.ids)); row i is
        P(g | hand samples 0..i), each row sums to one. ``prior`` is None (the model's own
        prior), a (G,) vector, or a (T, G) array of per-sample priors (the gaze prior of
        Mitra eq. 1 evaluated at each hand sample's time), fused by Bayes (Mitra eq. 2).

        A model whose ``anchor`` is ``"person"`` (the grid models' detour anchor) also takes
        ``rest=`` (3,), the person's rest: :func:`person_rest_kwargs` gives it.
        """
        ...


def running_rests(episodes) -> list[np.ndarray]:
    """(3,) per episode: the mean first hand sample of its subject's episodes up to and including
    it, in the given order (a person's rest as a daemon serving them in that order knows it)."""
    sums: dict[str, tuple[np.ndarray, int]] = {}
    out = []
    for e in episodes:
        total, n = sums.get(e.subject, (np.zeros(3), 0))
        total, n = total + np.asarray(e.hand[0], dtype=float), n + 1
        sums[e.subject] = (total, n)
        out.append(total / n)
    return out


def person_rest_kwargs(predictor, episodes) -> list[dict]:
    """Per episode, the keyword arguments of ``predictor.predict_proba`` that carry its person's
    rest (:func:`running_rests`, in the given order) when the predictor anchors the detour on the
    person; empty for any other predictor."""
    if getattr(predictor, "anchor", None) != "person":
        return [{} for _ in episodes]
    return [{"rest": r} for r in running_rests(episodes)]


def normalise_log(logp: np.ndarray, axis: int = -1) -> np.ndarray:
    """Probabilities from unnormalised log-probabilities, stably (log-sum-exp)."""
    m = np.max(logp, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    p = np.exp(logp - m)
    return p / np.sum(p, axis=axis, keepdims=True)


def fuse_prior(log_likelihood: np.ndarray, prior: np.ndarray | None) -> np.ndarray:
    """Posterior rows from (T, G) log-likelihoods and a prior (None, (G,) or (T, G)), Mitra eq. 2,
    in log space; the prior is checked (finite, non-negative, some mass in every row)."""
    if prior is None:
        return normalise_log(log_likelihood)
    prior = np.asarray(prior, dtype=float)
    if prior.shape not in (log_likelihood.shape[1:], log_likelihood.shape):
        raise ValueError(
            f"prior must be None, ({log_likelihood.shape[1]},) or {log_likelihood.shape}, got {prior.shape}"
        )
    if not np.all(np.isfinite(prior)) or np.any(prior < 0):
        raise ValueError("prior must be finite and non-negative")
    if np.any(np.broadcast_to(prior, log_likelihood.shape).sum(axis=1) <= 0):
        raise ValueError("every prior row needs some mass")
    with np.errstate(divide="ignore"):
        return normalise_log(log_likelihood + np.log(prior))
