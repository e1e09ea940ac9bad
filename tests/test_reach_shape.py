"""The reach-shape model: its per-axis factorisation equals the dense Gaussian, and the predictor
learnt from it is a causal posterior that does not depend on the frame or the units."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import solve_triangular
from scipy.special import log_softmax
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from intentd.daemon.model import reach_shape
from intentd.daemon.model.reach_shape import HabitNodes, TrialSpreads
from intentd.protocol.dataset import Dataset, GoalSet
from intentd.tools import synth
from intentd.tools.baselines import DirectionBaseline
from intentd.tools.metrics import fraction_rows
from intentd.daemon.model.reach_shape_model import thinned_indices
from intentd.tools.reach_shape_predictor import ReachShapePredictor, goal_plane_normal


def _nodes(count: int = 3) -> HabitNodes:
    j = np.arange(count)
    return HabitNodes(np.log(np.full(count, 1.0 / count)), 0.6 + 0.2 * j, 0.8 + 0.2 * j, 0.05 - 0.04 * j,
                      np.full(count, 0.02**2), 0.03 + 0.01 * j, np.full(count, 0.01**2), np.full(count, 0.03**2),
                      np.full(count, 0.003**2))


def test_the_per_axis_factorisation_equals_the_dense_gaussian_on_every_prefix() -> None:
    """An up that is not z, an aim offset and an aim spread that differs along up: the prefix log
    density from the three per-axis factors equals scipy's dense multivariate normal."""
    rng = np.random.default_rng(3)
    up = np.array([0.2, 0.9, -0.3]) / np.linalg.norm([0.2, 0.9, -0.3])
    spreads = TrialSpreads(0.008, 0.006, 0.012, 0.03, 0.01, (0.01, -0.02, 0.015))
    start, goal = np.array([0.1, 0.2, 0.3]), np.array([0.5, 0.4, 0.1])
    nodes = _nodes()
    t = np.sort(rng.uniform(0.0, 1.0, 14))
    t[0] = 0.0
    x = start + np.outer(reach_shape.minimum_jerk_profile(np.minimum(t / 0.8, 1.0)), goal - start) + rng.normal(0, 0.01, (14, 3))
    rows = reach_shape.node_log_likelihood(nodes, t, x, start, goal, spreads, up)
    mean, dense = reach_shape.reach_moments(nodes, t, start, goal, spreads, up)
    for j in range(len(nodes)):
        for k in (1, 5, 14):
            expected = nodes.log_weight[j] + multivariate_normal(mean[j, :k].ravel(), dense[j, :3 * k, :3 * k]).logpdf(x[:k].ravel())
            assert rows[j, k - 1] == pytest.approx(expected, abs=1e-8)
    total = reach_shape.prefix_log_likelihood(nodes, t, x, start, goal, spreads, up, chunk=2)
    np.testing.assert_allclose(total, np.logaddexp.reduce(rows, axis=0), atol=1e-10)


def test_forward_substitution_is_the_triangular_solve() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(2, 3, 9, 9))
    factor = np.linalg.cholesky(a @ np.swapaxes(a, -1, -2) + 9 * np.eye(9))
    b = rng.normal(size=(2, 3, 9))
    expected = np.array([[solve_triangular(factor[i, j], b[i, j], lower=True) for j in range(3)] for i in range(2)])
    np.testing.assert_allclose(reach_shape.forward_substitute(factor, b), expected, atol=1e-12)


def test_the_reach_frame_is_orthonormal_with_its_lateral_to_the_right() -> None:
    up = np.array([0.0, 1.0, 0.0])
    chord, distance, lateral = reach_shape.reach_frame(np.zeros(3), np.array([0.0, 0.0, 0.5]), up)
    assert distance == pytest.approx(0.5)
    assert np.linalg.norm(lateral) == pytest.approx(1.0) and abs(lateral @ up) < 1e-12 and abs(lateral @ chord) < 1e-12
    # along z with z up: x, as the generator has always drawn a vertical reach's bump
    np.testing.assert_array_equal(reach_shape.reach_frame(np.zeros(3), np.array([0, 0, 0.3]))[2], [1.0, 0.0, 0.0])


def test_prefix_rows_read_a_prefix_of_the_last_reach_and_score_anything_else() -> None:
    calls = []

    def score(t, x):
        calls.append(len(t))
        return np.column_stack([t, x[:, 0]])

    cache = reach_shape.PrefixRows()
    t, x = np.arange(6.0), np.arange(18.0).reshape(6, 3)
    whole = cache.rows(("e1",), t, x, score)
    np.testing.assert_array_equal(cache.rows(("e1",), t[:4], x[:4], score), whole[:4])
    assert calls == [6]  # the prefix was read
    cache.rows(("e2",), t[:4], x[:4], score)  # another reach, or the same one moved, is scored
    moved = x.copy()
    moved[2] += 1.0
    cache.rows(("e2",), t[:4], moved[:4], score)
    assert calls == [6, 4, 4]
    returned = cache.rows(("e2",), t[:3], moved[:3], score)
    returned[0, 0] = 99.0  # what it returns is a copy: the kept rows stay
    assert cache.rows(("e2",), t[:3], moved[:3], score)[0, 0] == 0.0 and calls == [6, 4, 4]


def test_thinning_is_causal_and_keeps_the_first_sample() -> None:
    t = np.cumsum(np.r_[0.0, np.full(40, 0.011)])
    kept = thinned_indices(t, 0.03)
    assert kept[0] == 0 and np.all(np.diff(t[kept]) >= 0.03 - 1e-6)
    for n in (5, 17, 30):  # a prefix thins to the prefix of the thinning
        np.testing.assert_array_equal(thinned_indices(t[:n], 0.03), kept[kept < n])


@pytest.fixture(scope="module")
def people():
    """Training people s01-s04 and new people s05-s06 of the synthetic handover."""
    data = synth.synthesise("handover", 96, 6, seed=4)
    train = [e for e in data.episodes if e.subject in ("s01", "s02", "s03", "s04")]
    test = [e for e in data.episodes if e.subject in ("s05", "s06")]
    return data, train, test


@pytest.fixture(scope="module")
def fitted(people):
    data, train, _ = people
    return ReachShapePredictor(fit_reaches=8, fit_evaluations=80).fit(train, data)


def test_it_learns_the_generators_jitter_and_no_aim_offset(fitted) -> None:
    """The generator's tracker jitter is 2-4 mm and its aim has no offset from the goal."""
    jitter = np.exp(fitted.theta_[5])
    assert 0.0015 < jitter < 0.006
    assert np.all(np.abs(fitted.theta_[7:10]) < 0.01)
    np.testing.assert_allclose(np.abs(fitted.up_), [0, 0, 1], atol=1e-9)


def test_its_posterior_is_causal_sums_to_one_and_beats_direction_on_new_people(fitted, people) -> None:
    data, _, test = people
    fractions = np.array([0.4, 0.6])
    loss = {"reach_shape": [], "direction": []}
    direction = DirectionBaseline().fit(people[1], data)
    for e in test:
        goals = data.goals_of(e)
        cut = replace(e, t=e.t[:9], hand=e.hand[:9])
        p_cut = fitted.predict_proba(cut, goals)  # scored first, so neither is read from the other
        p = fitted.predict_proba(e, goals)
        np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
        assert np.all(np.isfinite(fitted.log_likelihood(e, goals)))  # no goal is impossible
        np.testing.assert_allclose(p_cut, p[:9], atol=1e-12)
        rows, true = fraction_rows(e.t, fractions), goals.index(e.goal)
        loss["reach_shape"].append(-np.log(np.maximum(p[rows, true], 1e-15)))  # the evaluation's floor
        loss["direction"].append(-np.log(np.maximum(direction.predict_proba(e, goals)[rows, true], 1e-15)))
    assert np.mean(loss["reach_shape"]) < np.mean(loss["direction"]) - 0.2


def test_it_does_not_depend_on_the_frame_or_the_units(people) -> None:
    """Every position rotated and given in millimetres: the same fitted moments (in the new units)
    and the same posterior, since the frame comes from the goals and every start is scale-relative."""
    data, train, test = people
    rotation = Rotation.from_euler("xyz", [30, -50, 70], degrees=True).as_matrix()

    def moved(ds: Dataset) -> Dataset:
        goal_sets = {n: GoalSet(g.name, g.ids, 1000.0 * g.positions @ rotation.T) for n, g in ds.goal_sets.items()}
        episodes = [replace(e, hand=1000.0 * e.hand @ rotation.T) for e in ds.episodes]
        return replace(ds, goal_sets=goal_sets, episodes=episodes)

    other = moved(data)
    small = dict(fit_reaches=6, fit_evaluations=40)
    a = ReachShapePredictor(**small).fit(train, data)
    b = ReachShapePredictor(**small).fit([e for e in other.episodes if e.subject in ("s01", "s02", "s03", "s04")], other)
    assert b.theta_[5] == pytest.approx(a.theta_[5] + np.log(1000.0), abs=1e-6)
    for e in [e for e in other.episodes if e.subject == "s05"][:4]:
        original = next(o for o in test if o.episode == e.episode)
        np.testing.assert_allclose(b.predict_proba(e, other.goals_of(e)), a.predict_proba(original, data.goals_of(original)),
                                   atol=1e-6)


def test_goal_plane_normal_is_the_least_variance_direction() -> None:
    goals = np.array([[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0], [1, 1, 1.0]])
    np.testing.assert_allclose(np.abs(goal_plane_normal([goals, goals + 3.0])), [0, 0, 1], atol=1e-12)


def test_early_stopping_on_validation_people_keeps_what_scores_best_on_them(people) -> None:
    """The moments and temperature kept score at least as well on the validation people as the
    fit run to its end (the same Nelder-Mead path: the validation checks do not steer it), and
    the kept temperature is the best one for them."""
    data, train, test = people
    valid = [e for e in test if e.subject == "s05"][:6]
    options = dict(fit_reaches=6, fit_evaluations=40, check_every=10, valid_reaches=6)
    stopped = ReachShapePredictor(**options).fit(train, data, valid_episodes=valid)
    plain = ReachShapePredictor(**options).fit(train, data)
    valid_set = stopped._labelled(valid, 6, data, np.random.default_rng(0))  # all six, as the fit took them
    loss_stopped, best_temperature = stopped._tempered_log_loss(stopped.theta_, valid_set)
    assert best_temperature == pytest.approx(stopped.temperature_, rel=1e-6)

    def loss_at(model) -> float:
        """The model as served (its moments, its temperature) on the validation reaches."""
        losses = []
        for t, x, g, true in valid_set:
            rows = fraction_rows(t, np.array([0.2, 0.4, 0.6, 0.8]))
            log_lik = np.stack([model._goal_log_likelihood(model.theta_, t, x, goal) for goal in g], axis=1)
            losses.append(-log_softmax(log_lik[rows] / model.temperature_, axis=1)[:, true])
        return float(np.mean(np.concatenate(losses)))

    assert loss_at(stopped) == pytest.approx(stopped.valid_log_loss_, rel=1e-9)
    assert loss_at(stopped) <= loss_at(plain) + 1e-12


def test_the_stream_equals_the_batch_on_every_prefix() -> None:
    """Sample by sample, the stream's log-likelihoods equal the batch's on every prefix, for every
    goal: an up that is not z, an aim offset, a goal straight above the start (the frame's fallback
    lateral), irregular times, samples past the longest node's duration (the motor grid's end) and
    more samples than the stream's first capacity (it grows)."""
    rng = np.random.default_rng(5)
    up = np.array([0.1, -0.2, 0.95]) / np.linalg.norm([0.1, -0.2, 0.95])
    spreads = TrialSpreads(0.006, 0.008, 0.01, 0.04, 0.012, (0.01, 0.005, -0.01))
    start = np.array([0.0, 0.1, 0.2])
    goals = np.array([[0.4, 0.3, 0.1], [0.3, -0.2, 0.25], start + 0.3 * up])
    nodes = _nodes(4)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.02, 0.07, 29))])
    assert t[-1] > nodes.duration.max()
    x = start + np.outer(reach_shape.minimum_jerk_profile(np.minimum(t / 0.9, 1.0)), goals[0] - start)
    x += rng.normal(0, 0.004, x.shape)
    batch = np.stack([reach_shape.prefix_log_likelihood(nodes, t, x, x[0], g, spreads, up) for g in goals], axis=1)
    stream = reach_shape.PrefixStream(nodes, spreads, up, x[0], goals, capacity=4, prune_nats=None)
    assert np.array_equal(stream.log_likelihood, np.zeros(3))
    streamed = np.array([stream.push(ti, xi) for ti, xi in zip(t, x)])
    np.testing.assert_allclose(streamed, batch, rtol=1e-12, atol=1e-9)
    assert stream.n == len(t)


def test_pruning_keeps_the_posterior_and_drops_most_pairs() -> None:
    """The served stream drops (goal, node) pairs 40 nats below their goal's best: on synthetic
    reaches the goal posterior equals the exact stream's to 1e-9 at every sample, while fewer than
    a fifth of the pairs are still scored at the reach's end."""
    from dataclasses import replace as replace_model

    from intentd.daemon.model.reach_shape_model import ReachShapeModel

    data = synth.synthesise("handover", 12, 2, seed=11)
    model = ReachShapeModel(theta=(np.log(0.01), np.log(0.05), 0.02, np.log(0.02), np.log(0.05), np.log(0.003), 0.05,
                                   0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), duration_range=(0.3, 2.0), sample_period=0.03,
                            temperature=1.0)
    exact = replace_model(model, prune_nats=None)
    for e in data.episodes[:6]:
        goals = np.asarray(data.goals_of(e).positions, dtype=float)
        pruned_scorer, exact_scorer = model.new_scorer(goals), exact.new_scorer(goals)
        pruned = pruned_scorer.rows(e.t, e.hand)
        whole = exact_scorer.rows(e.t, e.hand)
        np.testing.assert_allclose(np.exp(log_softmax(pruned, axis=1)), np.exp(log_softmax(whole, axis=1)), atol=1e-9)
        assert pruned_scorer.pairs < 0.2 * exact_scorer.pairs
