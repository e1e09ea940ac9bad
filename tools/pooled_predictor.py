"""Stacked goal predictors: a log-linear pool of several methods' posteriors, its weights learnt on
people none of the methods trained on.

    log P(g | s_0:i) = sum_k w_k(rho_i) log P_k(g | s_0:i) + log prior(g) - log Z_i          (1)
    w_k(rho) = sum_j b_j(r) exp(u_jk),           r = min(rho, RHO_MAX) / RHO_MAX             (2)
    rho_i = (distance travelled by sample i) / scale                                         (3)

with ``P_k`` the k-th component's posterior under a uniform prior (the prior enters once, by Bayes:
Mitra eq. 2), ``scale`` the mean distance from the reach's first sample to the goals and
``RHO_MAX`` the cue pool's (``intentd.daemon.model.cues``): the same progress measure that moves the
cue pool's weights, known live, and ``b_j`` the hat functions of linear interpolation over the knots ``r_j``
(``KNOTS``). Each weight is positive and moves piecewise linearly from ``exp(u_0k)`` at the
reach's start through the knots to ``exp(u_Jk)`` once the hand has travelled ``RHO_MAX`` scales,
so how much each component is trusted can change as the reach unfolds (the reach shape is weak in its first
centimetres and strong in its middle; the inverse-LQR model's arrival is strong at the end). It is a
product of experts (Hinton 2002) whose weights are a conditional logit's; ``u_jk = 0`` at every
knot for one component alone is that component's posterior, exactly.

The weights are fitted as in stacked generalisation (Wolpert 1992; scikit-learn's
``StackingClassifier`` fits its final estimator on held-out predictions the same way): each
component is trained on the training people without the validation people, choosing its own
settings (early stopping, temperatures) on one of those training people, and the weights minimise
the log loss of the true goal on the validation people's reaches at ``POOL_FRACTIONS`` of each
(the gradient is analytic, eq. 4). The weights are thus learnt on people the components never saw,
which is what a new person in front of the robot is. Unlike ``StackingClassifier`` the components
are not trained again on everyone afterwards: a component's temperature, chosen again on other
people, would no longer be the one the weights were fitted on (they multiply its tempered
log-likelihood), so the components served are the ones the weights were learnt with.

    d NLL / d w_k(rho_i) = -(log P_k(y_i | .) - sum_g P(g | .) log P_k(g | .))                   (4)
    d NLL / d u_jk = exp(u_jk) sum_i b_j(r_i) d NLL / d w_k(rho_i)

**One training person.** With no validation person besides the people the components trained on
(one training person, or no subject labels: every reach counts as one person's), the weights are
not fitted: each is ``1 / K`` at every knot, the geometric mean of the components' posteriors.
Weights fitted on a person's own other reaches learn how far the components hold within that
person: on the synthetic handover (another set's people, ``intentd synth --scene handover
--episodes 600 --subjects 8 --seed 1``; each of s01, s03 and s05 trained alone, scored on 200
reaches of the others) they put all but nothing on one component late in the reach and sharpened
the other 6-12 fold (which one, by person), with a log loss of 0.86-1.54 at 40% of the reach
where the geometric mean had 0.57-0.88 (README, "The reach shape stacked with the model").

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
from intentd.daemon.model.pooled import KNOTS, PooledGoalModel, check_knots, knot_basis, log_floored, pool_weights
from intentd.daemon.model.predictor import person_rest_kwargs
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools.baselines import Kinematics, fuse_prior
from intentd.tools.metrics import fraction_rows
from intentd.tools.train import held_out_split

__all__ = ["KNOTS", "POOL_FRACTIONS", "PooledPredictor", "knot_basis", "pool_weights", "progress_share"]

#: The cut points of each validation reach whose true goal the weights are fitted to predict.
POOL_FRACTIONS = np.linspace(0.1, 1.0, 10)
#: The bounds of each log weight: from about 0.0025 (a component all but left out) to about 20.
LOG_WEIGHT_MIN, LOG_WEIGHT_MAX = -6.0, 3.0

#: ``fit(train_episodes, dataset, seed, valid_episodes=None) -> predictor``, as ``intentd eval``'s
#: methods are fitted.
ComponentFit = Callable[..., object]


def progress_share(episode: Episode, goals: GoalSet) -> np.ndarray:
    """(T,) ``r`` of eq. 2: the distance travelled in scales (eq. 3), capped at ``RHO_MAX``, over it."""
    return np.minimum(Kinematics(episode, goals).path_length, RHO_MAX) / RHO_MAX


def pooled_log_loss(theta: np.ndarray, log_proba: np.ndarray, share: np.ndarray, mask: np.ndarray,
                    truth: np.ndarray, knots: tuple[float, ...] = KNOTS) -> tuple[float, np.ndarray]:
    """(mean negative log-likelihood of the true goals, its gradient in ``theta``) under eq. 1.

    ``log_proba`` (N, K, G): each component's log posterior per row (rows of different goal sets
    are padded to G, ``mask`` (N, G) False on the padding); ``share`` (N,) eq. 2's r; ``truth`` (N,)."""
    basis = knot_basis(share, knots)  # (N, J)
    log_w = np.asarray(theta, dtype=float).reshape(len(knots), -1)  # (J, K)
    weights = basis @ np.exp(log_w)  # (N, K)
    score = np.einsum("nk,nkg->ng", weights, log_proba)
    log_post = log_softmax(np.where(mask, score, -np.inf), axis=1)
    rows = np.arange(len(truth))
    loss = -float(np.mean(log_post[rows, truth]))
    post = np.where(mask, np.exp(log_post), 0.0)
    # eq. 4, then the chain rule through eq. 2
    d_weight = -(log_proba[rows, :, truth] - np.einsum("ng,nkg->nk", post, np.where(mask[:, None, :], log_proba, 0.0)))
    d_weight /= len(truth)
    return loss, (np.exp(log_w) * (basis.T @ d_weight)).ravel()


class PooledPredictor:
    """scikit-learn's estimator contract: ``fit(train_episodes, dataset, valid_episodes)``, learnt
    attributes end in ``_``, ``predict_proba(episode, goals, *, prior=None)`` the (T, G) causal
    posterior of eq. 1. ``components`` maps a name to how that method is fitted
    (:data:`ComponentFit`)."""

    kind = "pooled"

    def __init__(self, components: dict[str, ComponentFit], knots: tuple[float, ...] = KNOTS,
                 fractions: tuple[float, ...] = tuple(POOL_FRACTIONS), seed: int = 0, progress=None):
        if len(components) < 2:
            raise ValueError("a pool needs at least two components")
        self.components = dict(components)
        self.knots = check_knots(knots)
        self.fractions = tuple(float(f) for f in fractions)
        self.seed = seed
        self.progress = progress

    def fit(self, episodes: list[Episode], dataset: Dataset, valid_episodes: list[Episode] | None = None
            ) -> "PooledPredictor":
        """Components trained on ``episodes`` alone, their weights learnt on ``valid_episodes``
        (module docstring). Without validation episodes, one training person (or, with one, a
        stride of their reaches) stands in for them; a validation set of the training people
        themselves gives the geometric mean (module docstring, "One training person")."""
        episodes = list(episodes)
        valid = list(valid_episodes or [])
        if not valid:
            episodes, valid = held_out_split(episodes)
        if not episodes:
            raise ValueError("a pool needs training episodes besides its validation ones")
        # on some people, choosing their own settings on another
        inner_train, inner_valid = held_out_split(episodes)
        self.components_ = {name: self._fit_component(name, fit, inner_train, dataset, inner_valid)
                            for name, fit in self.components.items()}
        if {e.subject for e in valid} <= {e.subject for e in episodes}:
            # one person: weights fitted on their own other reaches learn how far the components
            # hold within that person, not on the next one (module docstring, "One training person")
            self.theta_ = np.full(len(self.knots) * len(self.components_), -math.log(len(self.components_)))
            self.valid_log_loss_ = pooled_log_loss(self.theta_, *self.validation_rows(self.components_, valid, dataset),
                                                   self.knots)[0]
            self.weights_source_ = "the geometric mean: no validation person besides the training people"
        else:
            self.theta_, self.valid_log_loss_ = self._fit_weights(self.components_, valid, dataset)
            self.weights_source_ = "fitted on the validation people"
        self._say(f"pool: weights {self.weights_source_}")
        # the evaluation (and a replay) hands a person's rest to the pool when a component takes it
        self.anchor = "person" if any(_takes_rest(c) for c in self.components_.values()) else None
        return self

    def _fit_component(self, name: str, fit: ComponentFit, episodes, dataset, valid):
        self._say(f"pool: fitting {name} on {len(episodes)} + {len(valid or [])} episodes")
        return fit(episodes, dataset, self.seed, valid_episodes=valid)

    def _fit_weights(self, fitted: dict, valid: list[Episode], dataset: Dataset) -> tuple[np.ndarray, float]:
        data = self.validation_rows(fitted, valid, dataset)
        size = len(self.knots) * len(fitted)
        result = minimize(pooled_log_loss, np.zeros(size), args=(*data, self.knots), jac=True, method="L-BFGS-B",
                          bounds=[(LOG_WEIGHT_MIN, LOG_WEIGHT_MAX)] * size)
        theta = np.asarray(result.x, dtype=float)
        at_knots = np.exp(theta.reshape(len(self.knots), -1))
        self._say("pool: weights at the knots " + ", ".join(
            f"{name} " + " / ".join(f"{w:.2f}" for w in at_knots[:, k]) for k, name in enumerate(fitted)))
        return theta, float(result.fun)

    def validation_rows(self, fitted: dict, valid: list[Episode], dataset: Dataset) -> tuple[np.ndarray, ...]:
        """(log_proba, share, mask, truth) of :func:`pooled_log_loss`: the components' rows at
        ``fractions`` of each validation reach (scored whole, so its last sample is its end)."""
        n_goals = max(len(dataset.goals_of(e).ids) for e in valid)
        blocks, shares, masks, truth = [], [], [], []
        valid = [e.whole() for e in valid]
        rests = {name: person_rest_kwargs(c, valid) for name, c in fitted.items()}  # in the reaches' order
        for i, e in enumerate(valid):
            goals = dataset.goals_of(e)
            rows = fraction_rows(e.t, np.asarray(self.fractions))
            log_p = np.stack([log_floored(c.predict_proba(e, goals, **rests[name][i]))[rows]
                              for name, c in fitted.items()], axis=1)
            pad = n_goals - log_p.shape[2]
            blocks.append(np.pad(log_p, ((0, 0), (0, 0), (0, pad))))
            masks.append(np.repeat(np.arange(n_goals)[None, :] < log_p.shape[2], len(rows), axis=0))
            shares.append(progress_share(e, goals)[rows])
            truth.append(np.full(len(rows), goals.index(e.goal)))
        return np.concatenate(blocks), np.concatenate(shares), np.concatenate(masks), np.concatenate(truth)

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None,
                      **person) -> np.ndarray:
        """(T, G): row i is eq. 1 after hand samples 0..i. ``person`` (a person's rest) reaches the
        components that take it."""
        log_p = np.stack([log_floored(c.predict_proba(episode, goals, **(person if _takes_rest(c) else {})))
                          for c in self.components_.values()], axis=1)  # (T, K, G)
        weights = pool_weights(self.theta_, progress_share(episode, goals), self.knots)
        return fuse_prior(np.einsum("tk,tkg->tg", weights, log_p), prior)

    def to_model(self) -> PooledGoalModel:
        """The fitted pool as a model file stores and the daemon serves it (``kind = "pooled"``):
        a pool of a servable model (inverse LQR, grid, MEDIRL) and the reach shape."""
        from intentd.tools.reach_shape_predictor import ReachShapePredictor

        names = list(self.components_)
        shapes = [n for n in names if isinstance(self.components_[n], ReachShapePredictor)]
        bases = [n for n in names if n not in shapes and hasattr(self.components_[n], "to_dict")]
        if len(names) != 2 or len(shapes) != 1 or len(bases) != 1:
            raise ValueError(f"only a pool of one servable model and the reach shape is served, not of {names}")
        order = [names.index(bases[0]), names.index(shapes[0])]
        theta = np.asarray(self.theta_, dtype=float).reshape(len(self.knots), -1)[:, order].ravel()
        training = {"components": [bases[0], shapes[0]], "weights": self.weights_source_,
                    "valid_log_loss": float(self.valid_log_loss_), "fractions": list(self.fractions),
                    "seed": self.seed}
        return PooledGoalModel(self.components_[bases[0]], self.components_[shapes[0]].to_model(), self.knots,
                               theta, training)

    def _say(self, line: str) -> None:
        if self.progress is not None:
            self.progress(line)


def _takes_rest(component) -> bool:
    return getattr(component, "anchor", None) == "person"


#: The methods of ``intentd eval`` that ``intentd train --kind pooled`` can stack with the reach
#: shape (``--pool-base``): the servable ones.
POOL_BASES = ("goal_likelihood", "medirl")


def train_pooled(dataset: Dataset, base: str = "goal_likelihood", validate: str = "subject", seed: int = 0,
                 progress=None) -> PooledGoalModel:
    """``intentd train --kind pooled``: ``base`` (one of :data:`POOL_BASES`, trained by ``intentd
    eval``'s own recipe) stacked with the reach shape, exactly as ``intentd eval --methods
    {base}+reach_shape`` fits it: the weights learnt on the validation person (``validate``, as
    ``intentd train`` splits), by components that trained on the other people."""
    from intentd.protocol.dataset import dataset_hash
    from intentd.tools.evaluate import METHODS
    from intentd.tools.forecast_eval import fit_model_spread, forecaster_of, spread_inflation
    from intentd.tools.train import split_for_training

    if base not in POOL_BASES:
        raise ValueError(f"a pool's base must be one of {', '.join(POOL_BASES)}, not {base!r}")
    train, valid = split_for_training(dataset, validate)
    if {e.episode for e in valid} <= {e.episode for e in train}:
        valid = []  # no held-out reaches: the pool holds out a person (or a stride) itself
    pool = PooledPredictor({base: METHODS[base].fit, "reach_shape": METHODS["reach_shape"].fit}, seed=seed,
                           progress=progress).fit(train, dataset, valid or None)
    model = pool.to_model()
    model.training.update(method=f"{base}+reach_shape", dataset=dataset.name, dataset_hash=dataset_hash(dataset),
                          train_episodes=len(train), valid_episodes=len(valid),
                          valid_subjects=sorted({e.subject for e in valid}))
    if forecaster_of(model) is not None and valid:
        # the forecast's spread for the pool's own weights, on the person the weights were learnt on
        # (the base's own calibration, if any, was for the base's weights)
        model.spread = fit_model_spread(model, dataset, valid, inflation=spread_inflation(train, valid))
        model.training["forecast_spread"] = {"how": "fitted on the validation person with the pool's weights",
                                             "fit": model.spread.fit, "level": model.spread.level}
    return model
