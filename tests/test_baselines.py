"""Baseline goal predictors: the estimator contract, proper posteriors, causality, prior fusion,
transfer to moved and differently sized goal sets, and being right at the end of separable reaches."""
from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone

from intentd.daemon.model.predictor import GoalPredictor
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools import baselines as b

BASELINES = [
    b.NearestGoalBaseline(),
    b.NearestGoalBaseline(temperature=None),
    b.DirectionBaseline(),
    b.DirectionBaseline(temperature=0.0),
    b.HeadingRayBaseline(),
    b.HeadingRayBaseline(temperature=0.0),
    b.LogisticRegressionBaseline(),
    b.MarkovBaseline(),
]
IDS = ["nearest_hard", "nearest_soft", "direction_soft", "direction_hard", "ray_soft", "ray_hard", "logit", "markov"]


def reach(rng, name, goal_set: GoalSet, goal_index, *, start=(0.0, 0.0, 0.0), rate=30.0, noise=0.003):
    """A minimum-jerk reach from `start` to a goal, ending 2 cm short, with tracker noise."""
    duration = rng.uniform(0.8, 1.2)
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate) + rng.uniform(0, 5)
    s = (t - t[0]) / (t[-1] - t[0])
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    start = np.asarray(start) + rng.normal(0, 0.01, 3)
    end = goal_set.positions[goal_index] + rng.normal(0, 0.005, 3) - 0.02
    hand = start + shape[:, None] * (end - start) + rng.normal(0, noise, (len(t), 3))
    return Episode(name, goal_set.name, goal_set.ids[goal_index], t, hand, subject="s0")


def toy_dataset(seed=0, n=24, goal_sets=None, start=(0.0, 0.0, 0.0)) -> Dataset:
    rng = np.random.default_rng(seed)
    if goal_sets is None:
        goal_sets = [GoalSet("table", ("a", "b", "c"), np.array([[0.5, -0.3, 0.1], [0.6, 0.0, 0.1], [0.5, 0.3, 0.1]]))]
    episodes = []
    for i in range(n):
        gs = goal_sets[i % len(goal_sets)]
        episodes.append(reach(rng, f"e{i}", gs, i % len(gs.ids), start=start))
    return Dataset("toy", {gs.name: gs for gs in goal_sets}, episodes)


@pytest.fixture(scope="module")
def train():
    return toy_dataset(seed=0)


@pytest.fixture(scope="module")
def test_set():
    return toy_dataset(seed=1, n=12)


@pytest.mark.parametrize("estimator", BASELINES, ids=IDS)
def test_fit_returns_self_and_learns_underscore_attributes(estimator, train):
    fitted = clone(estimator)
    assert fitted.fit(train.episodes, train) is fitted
    learnt = [k for k in vars(fitted) if k.endswith("_") and not k.startswith("_")]
    assert learnt, "fit must set learnt attributes ending in '_'"
    assert isinstance(fitted, GoalPredictor) and fitted.kind in b.BASELINES


@pytest.mark.parametrize("estimator", BASELINES, ids=IDS)
def test_posteriors_are_distributions_and_right_at_the_end(estimator, train, test_set):
    model = clone(estimator).fit(train.episodes, train)
    for e in test_set.episodes:
        goals = test_set.goals_of(e)
        p = model.predict_proba(e, goals)
        assert p.shape == (len(e.t), len(goals.ids))
        assert np.all(p >= 0) and np.allclose(p.sum(axis=1), 1.0)
        assert np.argmax(p[-1]) == goals.index(e.goal), (e.episode, p[-1])
        assert p[-1, goals.index(e.goal)] > 0.5


@pytest.mark.parametrize("estimator", BASELINES, ids=IDS)
def test_row_i_depends_only_on_samples_up_to_i(estimator, train, test_set):
    model = clone(estimator).fit(train.episodes, train)
    e = test_set.episodes[0]
    goals = test_set.goals_of(e)
    full = model.predict_proba(e, goals)
    cut = len(e.t) // 2
    partial = Episode(e.episode, e.goal_set, e.goal, e.t[:cut], e.hand[:cut])
    np.testing.assert_allclose(model.predict_proba(partial, goals), full[:cut], atol=1e-12)


@pytest.mark.parametrize("estimator", BASELINES, ids=IDS)
def test_transfers_to_moved_goals_and_a_larger_goal_set(estimator, train):
    moved = GoalSet(
        "shelf",
        ("w", "x", "y", "z"),
        np.array([[0.3, 0.6, 0.4], [0.7, 0.2, 0.5], [0.6, -0.4, 0.3], [0.2, -0.7, 0.2]]),
    )
    test = toy_dataset(seed=5, n=8, goal_sets=[moved], start=(0.1, 0.0, 0.2))
    model = clone(estimator).fit(train.episodes, train)
    finals = [model.predict_proba(e, moved)[-1] for e in test.episodes]
    right = [np.argmax(p) == moved.index(e.goal) for p, e in zip(finals, test.episodes)]
    assert all(right)


def test_the_hard_nearest_goal_shares_ties_and_the_first_row_is_uniform_for_direction(train):
    goals = GoalSet("pair", ("l", "r"), np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]))
    t = np.array([0.0, 0.1, 0.2])
    hand = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.2, 0.0]])  # equidistant, then right
    e = Episode("tie", "pair", "r", t, hand)
    p = b.NearestGoalBaseline().fit(train.episodes, train).predict_proba(e, goals)
    np.testing.assert_allclose(p, [[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]])
    d = b.DirectionBaseline().fit(train.episodes, train)
    np.testing.assert_allclose(d.predict_proba(e, goals)[0], [0.5, 0.5])
    assert 0 < d.temperature_ < 1e3


def test_the_heading_ray_reads_where_the_hand_heads_now_and_a_still_hand_as_the_nearest_goal():
    """Goals ahead score by their perpendicular distance from the ray, goals behind by their
    distance from the hand; a hand that turned towards a goal reads as heading there although
    its displacement since the start points elsewhere."""
    from intentd.tools.forecast_eval import heading_goal

    goals = GoalSet("three", ("ahead", "side", "behind"),
                    np.array([[1.0, 0.1, 0.0], [0.3, 0.6, 0.0], [-0.2, 0.0, 0.0]]))
    t = np.array([0.0, 0.05, 0.1, 0.15, 0.2])
    hand = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.1, 0.0, 0.0], [0.15, 0.0, 0.0], [0.2, 0.0, 0.0]])
    kin = b.Kinematics(Episode("x", "three", "ahead", t, hand), goals)
    scale = kin.scale
    np.testing.assert_allclose(kin.ray_distance[-1] * scale, [0.1, 0.6, 0.4], atol=1e-12)
    np.testing.assert_allclose(kin.ray_distance[0], kin.distance[0])  # still: the distance to the hand
    # the hand turns towards the side goal: the ray follows, the displacement's cosine lags
    turn_t = np.concatenate([t, [0.25, 0.3, 0.35]])
    turn = np.concatenate([hand, [[0.21, 0.05, 0.0], [0.22, 0.1, 0.0], [0.23, 0.15, 0.0]]])
    e = Episode("turn", "three", "side", turn_t, turn)
    ray = b.HeadingRayBaseline(temperature=0.0).fit([e], Dataset("d", {"three": goals}, [e]))
    direction = b.DirectionBaseline(temperature=0.0).fit([e], Dataset("d", {"three": goals}, [e]))
    assert np.argmax(ray.predict_proba(e, goals)[-1]) == 1
    assert np.argmax(direction.predict_proba(e, goals)[-1]) == 0
    # the hard rule is the forecast's heading goal wherever the hand moves faster than 5 cm/s
    v = b.causal_velocity(turn_t, turn)[-1]
    assert heading_goal(turn[-1], v, goals.positions) == 1


def test_a_prior_is_fused_by_bayes(train, test_set):
    model = b.MarkovBaseline().fit(train.episodes, train)
    e = test_set.episodes[0]
    goals = test_set.goals_of(e)
    plain = model.predict_proba(e, goals)
    prior = np.array([0.7, 0.2, 0.1])
    fused = model.predict_proba(e, goals, prior=prior)
    expected = plain * prior
    np.testing.assert_allclose(fused, expected / expected.sum(axis=1, keepdims=True), rtol=1e-9)
    per_sample = np.tile(prior, (len(e.t), 1))
    np.testing.assert_allclose(model.predict_proba(e, goals, prior=per_sample), fused)
    with pytest.raises(ValueError, match="prior must be"):
        model.predict_proba(e, goals, prior=np.ones(4))
    with pytest.raises(ValueError, match="mass"):
        model.predict_proba(e, goals, prior=np.zeros(3))
    hard = b.NearestGoalBaseline().fit(train.episodes, train)
    assert np.allclose(hard.predict_proba(e, goals, prior=prior).sum(axis=1), 1.0)


def test_markov_counts_every_transition_and_its_tables_are_distributions(train):
    alpha = 0.5
    model = b.MarkovBaseline(alpha=alpha).fit(train.episodes, train)
    n_goals = len(train.goal_sets["table"].ids)
    steps = sum(len(e.t) - 1 for e in train.episodes)
    assert model.counts_[0].sum() == steps  # relative to the true goal
    assert model.counts_[1].sum() == steps * (n_goals - 1)  # relative to the others
    # rebuild both transition tables from the counts: every row a distribution; the ratio matches
    s = model.n_states
    tables = (model.counts_ + alpha) / (model.counts_.sum(axis=2, keepdims=True) + s * alpha)
    np.testing.assert_allclose(tables.sum(axis=2), 1.0)
    np.testing.assert_allclose(model.log_ratio_, np.log(tables[0] / tables[1]))


def test_logistic_regression_learns_to_favour_the_goal_it_heads_for(train):
    model = b.LogisticRegressionBaseline().fit(train.episodes, train)
    assert model.coef_.shape == (len(b.FEATURE_NAMES),)
    assert model.coef_[b.FEATURE_NAMES.index("distance")] < 0  # nearer goals score higher
    assert clone(model).get_params() == {"C": 1.0, "random_state": 0}


def test_bad_training_input_is_refused_clearly(train):
    e = train.episodes[0]
    wrong = Episode("bad", e.goal_set, "nowhere", e.t, e.hand)
    with pytest.raises(ValueError, match="not in goal set"):
        b.MarkovBaseline().fit([wrong], train)
    with pytest.raises(ValueError, match="at least one"):
        b.LogisticRegressionBaseline().fit([], train)
    with pytest.raises(ValueError, match="hand must be"):
        b.DirectionBaseline().predict_proba(Episode("x", "table", "a", e.t, e.hand[:, :2]), train.goal_sets["table"])
