"""Stacked goal predictors: a log-linear pool of several methods' posteriors, its weights learnt on
people none of the methods trained on.

    log P(g | s_0:i) = sum_k w_k(rho_i) log P_k(g | s_0:i) + log prior(g) - log Z_i          (1)
    w_k(rho) = (1 - r) exp(u_k) + r exp(v_k),   r = min(rho, RHO_MAX) / RHO_MAX              (2)
    rho_i = (distance travelled by sample i) / scale                                         (3)

with ``P_k`` the k-th component's posterior under a uniform prior (the prior enters once, by Bayes:
Mitra eq. 2), ``scale`` the mean distance from the reach's first sample to the goals and
``RHO_MAX`` the cue pool's (``intentd.daemon.model.cues``): the same progress measure that moves the
cue pool's weights, known live. Each weight is positive and moves linearly from ``exp(u_k)`` at the
reach's start to ``exp(v_k)`` once the hand has travelled ``RHO_MAX`` scales, so how much each
component is trusted can change as the reach unfolds (the reach shape is weak in its first
centimetres and strong in its middle; the inverse-LQR model's arrival is strong at the end). It is a
product of experts (Hinton 2002) whose weights are a conditional logit's; ``u_k = v_k = 0`` for one
component alone is that component's posterior, exactly.

The weights are fitted as scikit-learn's ``StackingClassifier`` fits its final estimator (stacked
generalisation, Wolpert 1992): each component is trained on the training people without the
validation people, choosing its own settings (early stopping, temperatures) on one of those
training people as it will on the validation people when it is trained again, the weights
minimise the log loss of the true goal on the validation people's reaches at ``POOL_FRACTIONS`` of
each (the gradient is analytic, eq. 4), and then each component is trained again on everyone, as
its own method is in the evaluation. The weights are thus learnt on people the components never
saw, which is what a new person in front of the robot is.

    d NLL / d w_k(rho_i) = -(log P_k(y_i | .) - sum_g P(g | .) log P_k(g | .))                   (4)

A component's probability of exactly zero is read as the smallest normal double's logarithm
(about -708), so that one component's certainty cannot veto the others' evidence with an infinity.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize
from scipy.special import log_softmax

from intentd.daemon.model.cues import RHO_MAX
from intentd.daemon.model.predictor import person_rest_kwargs
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools.baselines import Kinematics, fuse_prior
from intentd.tools.metrics import fraction_rows
from intentd.tools.train import held_out_person

__all__ = ["POOL_FRACTIONS", "PooledPredictor", "pool_weights", "progress_share"]

#: The cut points of each validation reach whose true goal the weights are fitted to predict.
POOL_FRACTIONS = np.linspace(0.1, 1.0, 10)
#: log of the smallest normal double: a component's zero probability, read as a finite evidence.
_LOG_TINY = math.log(np.finfo(float).tiny)

#: ``fit(train_episodes, dataset, seed, valid_episodes=None) -> predictor``, as ``intentd eval``'s
#: methods are fitted.
ComponentFit = Callable[..., object]


def progress_share(episode: Episode, goals: GoalSet) -> np.ndarray:
    """(T,) ``r`` of eq. 2: the distance travelled in scales (eq. 3), capped at ``RHO_MAX``, over it."""
    return np.minimum(Kinematics(episode, goals).path_length, RHO_MAX) / RHO_MAX


def pool_weights(theta: np.ndarray, share: np.ndarray) -> np.ndarray:
    """(N, K) weights of eq. 2 at progress shares (N,), from ``theta`` = (u_1..u_K, v_1..v_K)."""
    u, v = np.split(np.asarray(theta, dtype=float), 2)
    share = np.asarray(share, dtype=float)[:, None]
    return (1.0 - share) * np.exp(u)[None, :] + share * np.exp(v)[None, :]


def pooled_log_loss(theta: np.ndarray, log_proba: np.ndarray, share: np.ndarray, mask: np.ndarray,
                    truth: np.ndarray) -> tuple[float, np.ndarray]:
    """(mean negative log-likelihood of the true goals, its gradient in ``theta``) under eq. 1.

    ``log_proba`` (N, K, G): each component's log posterior per row (rows of different goal sets
    are padded to G, ``mask`` (N, G) False on the padding); ``share`` (N,) eq. 2's r; ``truth`` (N,)."""
    weights = pool_weights(theta, share)  # (N, K)
    score = np.einsum("nk,nkg->ng", weights, log_proba)
    log_post = log_softmax(np.where(mask, score, -np.inf), axis=1)
    rows = np.arange(len(truth))
    loss = -float(np.mean(log_post[rows, truth]))
    post = np.where(mask, np.exp(log_post), 0.0)
    # eq. 4, then the chain rule through eq. 2
    d_weight = -(log_proba[rows, :, truth] - np.einsum("ng,nkg->nk", post, np.where(mask[:, None, :], log_proba, 0.0)))
    d_weight /= len(truth)
    u, v = np.split(np.asarray(theta, dtype=float), 2)
    grad = np.concatenate([np.exp(u) * (d_weight * (1.0 - share)[:, None]).sum(axis=0),
                           np.exp(v) * (d_weight * share[:, None]).sum(axis=0)])
    return loss, grad


class PooledPredictor:
    """scikit-learn's estimator contract: ``fit(train_episodes, dataset, valid_episodes)``, learnt
    attributes end in ``_``, ``predict_proba(episode, goals, *, prior=None)`` the (T, G) causal
    posterior of eq. 1. ``components`` maps a name to how that method is fitted
    (:data:`ComponentFit`)."""

    kind = "pooled"

    def __init__(self, components: dict[str, ComponentFit], seed: int = 0, progress=None):
        if len(components) < 2:
            raise ValueError("a pool needs at least two components")
        self.components = dict(components)
        self.seed = seed
        self.progress = progress

    def fit(self, episodes: list[Episode], dataset: Dataset, valid_episodes: list[Episode] | None = None
            ) -> "PooledPredictor":
        """Weights on ``valid_episodes`` by components trained on ``episodes`` alone, then the
        components trained again on both (module docstring). Without validation episodes a
        stride of the training episodes stands in for them (one person: their own other reaches)."""
        episodes = list(episodes)
        valid = list(valid_episodes or [])
        if not valid:
            episodes, valid = _split_off_validation(episodes)
        if not episodes:
            raise ValueError("a pool needs training episodes besides its validation ones")
        # trained as they will be trained again below: on some people, choosing on another
        inner_train, inner_valid = _split_off_validation(episodes)
        held_out = {name: self._fit_component(name, fit, inner_train, dataset, inner_valid)
                    for name, fit in self.components.items()}
        self.theta_, self.valid_log_loss_ = self._fit_weights(held_out, valid, dataset)
        self.components_ = {name: self._fit_component(name, fit, episodes, dataset, valid)
                            for name, fit in self.components.items()}
        # the evaluation (and a replay) hands a person's rest to the pool when a component takes it
        self.anchor = "person" if any(_takes_rest(c) for c in self.components_.values()) else None
        return self

    def _fit_component(self, name: str, fit: ComponentFit, episodes, dataset, valid):
        self._say(f"pool: fitting {name} on {len(episodes)} + {len(valid or [])} episodes")
        return fit(episodes, dataset, self.seed, valid_episodes=valid)

    def _fit_weights(self, fitted: dict, valid: list[Episode], dataset: Dataset) -> tuple[np.ndarray, float]:
        n_goals = max(len(dataset.goals_of(e).ids) for e in valid)
        blocks, shares, masks, truth = [], [], [], []
        valid = [e.whole() for e in valid]
        rests = {name: person_rest_kwargs(c, valid) for name, c in fitted.items()}  # in the reaches' order
        for i, e in enumerate(valid):
            goals = dataset.goals_of(e)
            rows = fraction_rows(e.t, POOL_FRACTIONS)
            log_p = np.stack([_log_rows(c.predict_proba(e, goals, **rests[name][i]))[rows]
                              for name, c in fitted.items()], axis=1)
            pad = n_goals - log_p.shape[2]
            blocks.append(np.pad(log_p, ((0, 0), (0, 0), (0, pad))))
            masks.append(np.repeat(np.arange(n_goals)[None, :] < log_p.shape[2], len(rows), axis=0))
            shares.append(progress_share(e, goals)[rows])
            truth.append(np.full(len(rows), goals.index(e.goal)))
        data = (np.concatenate(blocks), np.concatenate(shares), np.concatenate(masks), np.concatenate(truth))
        k = len(fitted)
        result = minimize(pooled_log_loss, np.zeros(2 * k), args=data, jac=True, method="L-BFGS-B",
                          bounds=[(-6.0, 3.0)] * (2 * k))
        theta = np.asarray(result.x, dtype=float)
        self._say("pool: weights " + ", ".join(
            f"{name} {a:.2f} -> {b:.2f}" for name, a, b in zip(fitted, *pool_weights(theta, np.array([0.0, 1.0])))))
        return theta, float(result.fun)

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None,
                      **person) -> np.ndarray:
        """(T, G): row i is eq. 1 after hand samples 0..i. ``person`` (a person's rest) reaches the
        components that take it."""
        log_p = np.stack([_log_rows(c.predict_proba(episode, goals, **(person if _takes_rest(c) else {})))
                          for c in self.components_.values()], axis=1)  # (T, K, G)
        weights = pool_weights(self.theta_, progress_share(episode, goals))
        return fuse_prior(np.einsum("tk,tkg->tg", weights, log_p), prior)

    def _say(self, line: str) -> None:
        if self.progress is not None:
            self.progress(line)


def _split_off_validation(episodes: list[Episode]) -> tuple[list[Episode], list[Episode]]:
    """(train, valid): one person held out whole when there are several (the one
    ``held_out_person`` picks), else every eighth reach of the one person."""
    train, valid = held_out_person(episodes)
    if valid:
        return train, valid
    valid = episodes[3::8] or episodes[:1]
    held = {e.episode for e in valid}
    return [e for e in episodes if e.episode not in held], valid


def _takes_rest(component) -> bool:
    return getattr(component, "anchor", None) == "person"


def _log_rows(proba) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.maximum(np.log(np.asarray(proba, dtype=float)), _LOG_TINY)
