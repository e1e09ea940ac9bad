"""The stacked pool of goal predictors (tools/pooled_predictor.py)."""
from __future__ import annotations

import numpy as np
import pytest

from intentd.tools import synth
from intentd.tools.baselines import BASELINES
from intentd.tools.evaluate import METHODS, cut_episode
from intentd.tools.metrics import fraction_rows
from intentd.tools.pooled_predictor import LOG_WEIGHT_MIN, PooledPredictor, pool_weights, pooled_log_loss, progress_share


def _rows(seed: int = 0, n: int = 40, k: int = 3, g: int = 5):
    rng = np.random.default_rng(seed)
    log_p = rng.normal(size=(n, k, g))
    log_p -= np.log(np.exp(log_p).sum(axis=2, keepdims=True))
    mask = np.ones((n, g), dtype=bool)
    mask[::3, 3:] = False  # some rows from a goal set of three goals, padded
    log_p[~np.repeat(mask[:, None, :], k, axis=1)] = 0.0
    truth = rng.integers(0, 3, size=n)
    return log_p, rng.uniform(0, 1, size=n), mask, truth


@pytest.mark.parametrize("knots", [(0.0, 1.0), (0.0, 0.2, 0.5, 1.0)])
def test_the_weights_gradient_is_the_finite_difference(knots) -> None:
    log_p, share, mask, truth = _rows()
    theta = np.random.default_rng(1).normal(scale=0.5, size=3 * len(knots))
    loss, grad = pooled_log_loss(theta, log_p, share, mask, truth, knots)
    h = 1e-6
    numeric = np.array([(pooled_log_loss(theta + h * e, log_p, share, mask, truth, knots)[0]
                         - pooled_log_loss(theta - h * e, log_p, share, mask, truth, knots)[0]) / (2 * h)
                        for e in np.eye(len(theta))])
    assert np.isfinite(loss)
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-8)


def test_the_weights_move_linearly_from_the_start_to_rho_max() -> None:
    theta = np.log([1.0, 2.0, 3.0, 0.5])
    w = pool_weights(theta, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(w, [[1.0, 2.0], [2.0, 1.25], [3.0, 0.5]])
    # three knots: the middle one is reached exactly, the ends are held past their shares
    theta3 = np.log([1.0, 2.0, 5.0, 4.0, 3.0, 0.5])
    w3 = pool_weights(theta3, np.array([0.0, 0.25, 0.5, 1.0]), (0.0, 0.5, 1.0))
    np.testing.assert_allclose(w3, [[1.0, 2.0], [3.0, 3.0], [5.0, 4.0], [3.0, 0.5]])


@pytest.fixture(scope="module")
def people():
    data = synth.synthesise("handover", 60, 5, seed=7)
    by = lambda *s: [e for e in data.episodes if e.subject in s]  # noqa: E731
    return data, by("s01", "s02", "s03"), by("s04"), by("s05")


def _recording(name: str, seen: list):
    """A real method's fit that records which episodes each of its fits saw."""
    def fit(train, dataset, seed, valid_episodes=None):
        seen.append((name, {e.episode for e in train}, {e.episode for e in valid_episodes or []}))
        return METHODS[name].fit(train, dataset, seed, valid_episodes=valid_episodes)
    return fit


def test_the_weights_are_learnt_by_components_that_never_saw_the_validation_people(people) -> None:
    data, train, valid, test = people
    seen: list = []
    pool = PooledPredictor({n: _recording(n, seen) for n in ("direction", "heading_ray")}).fit(train, data, valid)
    valid_ids = {e.episode for e in valid}
    assert len(seen) == 2  # the components served are the ones the weights were learnt with
    for _, trained, validated in seen:
        # ... which chose their own settings on a training person, never on the validation people
        assert validated and not trained & validated
        assert not trained & valid_ids and not validated & valid_ids
    # the fitted weights score the validation rows at least as well as either component alone
    # (each alone is a corner of the weights' box)
    rows = pool.validation_rows(pool.components_, valid, data)
    for alone in (np.array([0.0, LOG_WEIGHT_MIN] * 2), np.array([LOG_WEIGHT_MIN, 0.0] * 2)):
        assert pool.valid_log_loss_ <= pooled_log_loss(alone, *rows)[0] + 1e-9
    for e in test[:5]:
        goals = data.goals_of(e)
        proba = pool.predict_proba(e, goals)
        np.testing.assert_allclose(proba.sum(axis=1), 1.0, atol=1e-12)
        cut = cut_episode(e, float(e.t[len(e.t) // 2]))
        np.testing.assert_allclose(pool.predict_proba(cut, goals)[-1], proba[len(cut.t) - 1], atol=1e-12)


def test_a_pool_of_one_model_with_weights_summing_to_one_is_that_model(people) -> None:
    data, train, _, test = people
    model = BASELINES["direction"]().fit(train, data)
    pool = PooledPredictor({"a": None, "b": None})
    pool.components_ = {"a": model, "b": model}
    pool.theta_ = np.log([0.25, 0.75, 0.6, 0.4])  # (u_a, u_b, v_a, v_b): weights summing to 1 at both ends
    for e in test[:5]:
        goals = data.goals_of(e)
        np.testing.assert_allclose(pool.predict_proba(e, goals), model.predict_proba(e, goals), atol=1e-12)
        assert np.all(np.diff(progress_share(e, goals)) >= 0)


def test_the_evaluation_scores_a_pool_causally_on_new_people(people) -> None:
    from intentd.tools import evaluate as ev

    data, train, valid, test = people
    registry = {"pool": ev.Method("pool", ev._pooled("direction", "heading_ray"), "two baselines pooled")}
    result = ev.evaluate(data, train, data, test, ["pool"], (0.2, 0.5, 1.0), valid_episodes=valid,
                         registry=registry, forecast=False)
    assert not result.failed and "pool" in result.scores
    scores = result.scores["pool"]
    assert scores.causality_gap <= 1e-9
    # the evaluation scored the pool the registry names, fitted as the pool fits (both components
    # are deterministic): its accuracy at each fraction is this pool's, reach by reach
    pool = PooledPredictor({n: METHODS[n].fit for n in ("direction", "heading_ray")}).fit(train, data, valid)
    for f, fraction in enumerate((0.2, 0.5, 1.0)):
        right = []
        for e in test:
            goals = data.goals_of(e)
            row = pool.predict_proba(e.whole(), goals)[fraction_rows(e.t, np.array([fraction]))[0]]
            right.append(float(np.argmax(row) == goals.index(e.goal)))
        assert scores.measures["accuracy"][f] == pytest.approx(np.mean(right), abs=1e-12)


def test_one_training_person_gets_the_geometric_mean_of_the_components(people) -> None:
    data, train, _, test = people
    one = [e for e in train if e.subject == "s01"]
    pool = PooledPredictor({n: METHODS[n].fit for n in ("direction", "heading_ray")}).fit(one, data)
    assert "geometric mean" in pool.weights_source_
    np.testing.assert_allclose(np.exp(pool.theta_), 0.5)
    a, b = pool.components_.values()
    for e in test[:3]:
        goals = data.goals_of(e)
        mean = np.sqrt(a.predict_proba(e, goals) * b.predict_proba(e, goals))
        np.testing.assert_allclose(pool.predict_proba(e, goals), mean / mean.sum(axis=1, keepdims=True), atol=1e-12)
