"""The goal spread: the evidence marginalised over a per-reach offset of where the hand ends.

``P(s | g, h) = int N(d; 0, sigma^2 I) P(s | g + d, h) dd`` in closed form (daemon/model/posterior.py,
"Goal spread"), checked against Gauss-Hermite quadrature of the posterior's own evidence at
shifted goal positions, in every horizon mode and past the hypotheses' end."""
from dataclasses import replace

import numpy as np
import pytest
from scipy.special import logsumexp

from conftest import random_psd
from intentd.daemon.estimation import states_from_positions
from intentd.daemon.model.lqr import InverseLQR
from intentd.daemon.model.posterior import Evidence, GoalPosterior, Horizon

DT = 1 / 30
GOALS = np.array([[0.3, 0.5, 0.0], [-0.2, 0.45, 0.05], [0.05, 0.6, -0.1]])


@pytest.fixture
def lqr(rng):
    return InverseLQR(random_psd(rng, 13, 0.5), random_psd(rng, 10, 2.0), DT, k_max=40)


def reach(rng, T, goal, offset=(0.0, 0.0, 0.0)):
    s = np.linspace(0, 1, T)[:, None]
    mj = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    return states_from_positions(mj * (goal + np.asarray(offset)) + rng.normal(scale=0.003, size=(T, 3)), DT)


def quadrature(lqr, horizon, evidence, X, goals, sigma, n=24):
    """``log int N(d; 0, sigma^2 I) exp(log L(g + d)) dd`` by an n^3-point tensor Gauss-Hermite
    rule, ``log L`` the posterior's evidence without the spread at the shifted goals."""
    x, w = np.polynomial.hermite_e.hermegauss(n)  # weight exp(-x^2 / 2)
    w = w / w.sum()
    D = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3) * sigma
    W = np.einsum("i,j,k->ijk", w, w, w).ravel()
    post = GoalPosterior(lqr, (goals[:, None, :] + D[None]).reshape(-1, 3), horizon, evidence=evidence)
    for s in X:
        post.update(s)
    L = post.log_likelihood.reshape(len(goals), -1)
    top = L.max(axis=1, keepdims=True)
    return top[:, 0] + np.log(np.sum(np.exp(L - top) * W, axis=1))


HORIZONS = {
    "hypotheses": Horizon("hypotheses", (6, 9, 14), tuple(np.log([0.3, 0.4, 0.3]))),
    "stationary": Horizon("stationary"),
    "time scales": Horizon("hypotheses", (6, 9, 14), tuple(np.log([0.3, 0.4, 0.3]))).with_time_scales(3, 2.0),
}


@pytest.mark.parametrize("name", sorted(HORIZONS))
@pytest.mark.parametrize("steps", [4, 12])  # within the hypotheses, and past the shortest's end
def test_closed_form_equals_quadrature(rng, lqr, name, steps):
    horizon = HORIZONS[name]
    X = reach(rng, 12, GOALS[1], offset=(0.01, -0.005, 0.0))[:steps]
    sigma = 0.004
    plain = Evidence(temperature=0.7)
    post = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(temperature=0.7, goal_spread=sigma))
    for s in X:
        post.update(s)
    ref = quadrature(lqr, horizon, plain, X, GOALS, sigma)
    np.testing.assert_allclose(post.log_likelihood, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(post.probabilities.sum(), 1.0, rtol=1e-12)


def test_past_every_hypothesis_the_stationary_tail_is_marginalised_too(rng, lqr):
    horizon = Horizon("hypotheses", (4, 5), tuple(np.log([0.5, 0.5])))
    X = reach(rng, 9, GOALS[0])
    sigma = 0.003
    post = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(goal_spread=sigma))
    for s in X:
        post.update(s)
    assert post.exhausted
    np.testing.assert_allclose(post.log_likelihood, quadrature(lqr, horizon, Evidence(), X, GOALS, sigma),
                               rtol=1e-9, atol=1e-9)


def test_zero_spread_is_the_posterior_without_it_exactly(rng, lqr):
    horizon = HORIZONS["hypotheses"]
    X = reach(rng, 12, GOALS[2])
    a = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence())
    b = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(goal_spread=0.0))
    for s in X:
        a.update(s), b.update(s)
        assert np.array_equal(a.log_likelihood, b.log_likelihood)
        assert np.array_equal(a.probabilities, b.probabilities)


def test_a_small_spread_tends_to_the_posterior_without_it(rng, lqr):
    horizon = HORIZONS["hypotheses"]
    X = reach(rng, 12, GOALS[0])
    ref = GoalPosterior(lqr, GOALS, horizon)
    tiny = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(goal_spread=1e-7))
    for s in X:
        ref.update(s), tiny.update(s)
    np.testing.assert_allclose(tiny.log_likelihood, ref.log_likelihood, rtol=0, atol=1e-6)


def test_forecast_heads_for_the_posterior_mean_end_point(rng, lqr):
    """With one hypothesis (stationary) the expected end point is ``g + E[d | s, g]``, the
    quadrature's weighted mean offset, and the forecast's paths start from it."""
    horizon = HORIZONS["stationary"]
    X = reach(rng, 10, GOALS[1], offset=(0.01, 0.0, -0.005))
    sigma = 0.004
    post = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(goal_spread=sigma))
    for s in X:
        post.update(s)
    x, w = np.polynomial.hermite_e.hermegauss(24)
    w = w / w.sum()
    D = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3) * sigma
    W = np.einsum("i,j,k->ijk", w, w, w).ravel()
    shifted = GoalPosterior(lqr, (GOALS[:, None, :] + D[None]).reshape(-1, 3), horizon)
    for s in X:
        shifted.update(s)
    L = shifted.log_likelihood.reshape(len(GOALS), -1)
    q = np.exp(L - L.max(axis=1, keepdims=True)) * W
    mean_offset = (q @ D) / q.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(post.goal_targets(), GOALS + mean_offset, rtol=0, atol=1e-10)
    plain = GoalPosterior(lqr, post.goal_targets(), horizon)
    for s in X:
        plain.update(s)
    np.testing.assert_allclose(post.forecast(8).means, plain.forecast(8).means, rtol=0, atol=1e-12)
    assert not np.allclose(post.goal_targets(), GOALS, atol=1e-4)


def test_evidence_round_trip_and_validation():
    ev = Evidence(temperature=0.5, goal_spread=0.02)
    assert Evidence.from_dict(ev.to_dict()) == ev
    assert "goal_spread" not in Evidence(temperature=0.5).to_dict()  # a file without it reads as 0
    assert Evidence.from_dict({"temperature": 0.5, "tail": "stationary"}).goal_spread == 0.0
    for bad in (-0.01, float("nan"), float("inf"), 2.0):
        with pytest.raises(ValueError, match="goal_spread"):
            Evidence(goal_spread=bad)


def test_training_chooses_the_spread_and_its_hedge_on_the_held_out_person():
    from intentd.tools.synth import synthesise
    from intentd.tools.train import (DEFAULT_GOAL_SPREAD, DEFAULT_SPREAD_HEDGE, GOAL_SPREAD_CANDIDATES,
                                     SPREAD_HEDGE_CANDIDATES, SPREAD_HEDGE_TOLERANCE, TrainOptions, held_out_person,
                                     train_inverse_lqr, validation_log_loss)

    data = synthesise("handover", episodes=60, subjects=3, seed=5)
    train, valid = held_out_person(data.episodes)
    opts = TrainOptions(objective="trajectory", steps_trajectory=15, time_scales=1, cues=False, progress=False)
    model = train_inverse_lqr(data, train, valid, opts)
    record = model.training["goal_spread"]
    assert record["how"] == "chosen on held-out people"
    losses = {float(k): v for k, v in record["validation_log_loss"].items()}
    assert set(losses) == set(GOAL_SPREAD_CANDIDATES)
    chosen = min(losses, key=losses.get)
    assert record["value"] == chosen == model.evidence.goal_spread
    # the training people's end-point offsets, the reference a served person's are learnt against
    end = model.training["end_offset"]
    assert end["reaches"] == len(train) and model.training_end_offset_ms == end["mean_square_per_axis_m2"] > 0
    # served as chosen; a refitted temperature may only lower the held-out person's loss (the
    # hedge, chosen last, served off here)
    unhedged = model.with_settings(evidence=replace(model.evidence, spread_hedge=0.0))
    assert validation_log_loss(unhedged, data, valid) <= losses[chosen] + 1e-9
    # the hedge: the largest candidate within the tolerance of the lowest held-out loss, as served
    hedge = model.training["spread_hedge"]
    assert hedge["how"].startswith("chosen on held-out people")
    hedge_losses = {float(k): v for k, v in hedge["validation_log_loss"].items()}
    assert set(hedge_losses) == set(SPREAD_HEDGE_CANDIDATES)
    within = [e for e, v in hedge_losses.items() if v <= min(hedge_losses.values()) + SPREAD_HEDGE_TOLERANCE]
    assert hedge["value"] == max(within) == model.evidence.spread_hedge
    assert validation_log_loss(model, data, valid) == pytest.approx(hedge_losses[hedge["value"]], abs=1e-12)
    # given: served as given; one training person: the defaults
    given = train_inverse_lqr(data, train, valid, TrainOptions(**{**opts.__dict__, "goal_spread": 0.03,
                                                                  "spread_hedge": 0.3}))
    assert given.evidence.goal_spread == 0.03 and given.training["goal_spread"]["how"] == "given"
    assert given.evidence.spread_hedge == 0.3 and given.training["spread_hedge"]["how"] == "given"
    alone = [e for e in train if e.subject == train[0].subject]
    single = train_inverse_lqr(data, alone, alone, opts)
    assert single.evidence.goal_spread == DEFAULT_GOAL_SPREAD
    assert single.training["goal_spread"]["how"].startswith("default")
    assert single.evidence.spread_hedge == DEFAULT_SPREAD_HEDGE
    assert single.training["spread_hedge"]["how"].startswith("default")


def test_inverse_3x3_is_the_inverse(rng):
    from intentd.daemon.model.posterior import inverse_3x3

    A = rng.normal(size=(7, 3, 3))
    C = np.eye(3) + A @ A.transpose(0, 2, 1)
    inv, det = inverse_3x3(C)
    np.testing.assert_allclose(inv, np.linalg.inv(C), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(det, np.linalg.det(C), rtol=1e-12)


def test_the_ablation_re_serves_the_fit_without_its_spread(lqr):
    from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
    from intentd.tools.evaluate import ablations

    model = InverseLQRPredictor(lqr, HORIZONS["hypotheses"], evidence=Evidence(temperature=0.7, goal_spread=0.02))
    undone = ablations(model)["no_goal_spread"]
    assert undone.evidence == Evidence(temperature=0.7, goal_spread=0.0) and undone.lqr is model.lqr
    assert "no_goal_spread" not in ablations(undone)  # nothing to undo without one


# -- the spread hedge: a scale mixture over the goal spread ------------------------------------
HEDGED = Evidence(temperature=0.7, goal_spread=0.004, spread_hedge=0.3, hedge_spreads=(0.01, 0.03))


def _component(evidence: Evidence, sigma: float) -> Evidence:
    return Evidence(temperature=evidence.temperature, tail=evidence.tail, goal_spread=sigma)


@pytest.mark.parametrize("name", sorted(HORIZONS))
@pytest.mark.parametrize("steps", [4, 12])
def test_the_hedge_is_the_mixture_of_its_spreads(rng, lqr, name, steps):
    """``P(s | g) = sum_h P(h) sum_k w_k P(s | g, h, sigma_k)``: the hedged evidence is the
    weighted log-sum of posteriors each served with one spread alone (the single-spread closed
    form being checked against quadrature above)."""
    horizon = HORIZONS[name]
    X = reach(rng, 12, GOALS[1], offset=(0.02, -0.01, 0.0))[:steps]
    sigmas, log_w = HEDGED.spread_components
    assert np.allclose(sigmas, (0.004, 0.01, 0.03)) and np.isclose(logsumexp(log_w), 0.0)
    posts = [GoalPosterior(lqr, GOALS, horizon, evidence=e)
             for e in [HEDGED] + [_component(HEDGED, s) for s in sigmas]]
    for s in X:
        for p in posts:
            p.update(s)
    parts = np.stack([p.log_likelihood for p in posts[1:]])
    expected = logsumexp(log_w[:, None] + parts, axis=0)
    np.testing.assert_allclose(posts[0].log_likelihood, expected, rtol=0, atol=1e-10)
    np.testing.assert_allclose(posts[0].probabilities.sum(), 1.0, atol=1e-12)
    # no hedge is the single spread exactly
    plain = GoalPosterior(lqr, GOALS, horizon, evidence=replace(HEDGED, spread_hedge=0.0))
    for s in X:
        plain.update(s)
    np.testing.assert_array_equal(plain.log_likelihood, posts[1].log_likelihood)


def test_the_hedged_end_point_is_the_components_weighed_by_their_responsibility(rng, lqr):
    """With one hypothesis (stationary) the expected end point is ``sum_k P(k | s, g) (g + E[d | s,
    g, sigma_k])``, ``P(k | s, g)`` proportional to ``w_k P(s | g, sigma_k)``."""
    horizon = HORIZONS["stationary"]
    X = reach(rng, 10, GOALS[1], offset=(0.02, 0.0, -0.01))
    sigmas, log_w = HEDGED.spread_components
    posts = [GoalPosterior(lqr, GOALS, horizon, evidence=e)
             for e in [HEDGED] + [_component(HEDGED, s) for s in sigmas]]
    for s in X:
        for p in posts:
            p.update(s)
    ll = np.stack([p.log_likelihood for p in posts[1:]]) + log_w[:, None]  # (K, G)
    resp = np.exp(ll - ll.max(axis=0))
    resp /= resp.sum(axis=0)
    targets = np.stack([p.goal_targets() for p in posts[1:]])  # (K, G, 3)
    np.testing.assert_allclose(posts[0].goal_targets(), np.einsum("kg,kgi->gi", resp, targets), rtol=0, atol=1e-12)
    assert np.all(resp[1:].sum(axis=0) > 1e-3)  # the hedge takes part for some goals


def test_a_person_s_own_spread_replaces_the_model_s_and_keeps_the_hedge(rng, lqr):
    horizon = HORIZONS["time scales"]
    X = reach(rng, 12, GOALS[0], offset=(0.03, 0.0, 0.0))
    adapted = GoalPosterior(lqr, GOALS, horizon, evidence=HEDGED)
    adapted.set_goal_spread(0.02)
    adapted.reset()
    built = GoalPosterior(lqr, GOALS, horizon, evidence=replace(HEDGED, goal_spread=0.02))
    for s in X:
        adapted.update(s)
        built.update(s)
    np.testing.assert_array_equal(adapted.log_likelihood, built.log_likelihood)


def test_the_hedge_lets_a_hand_that_stops_beside_a_goal_keep_it(rng):
    """The case it is for: a model that pins the goals sharply (a heavy final cost on position),
    a hand stopping 3 cm beside goal 1: the hedge lifts that goal's evidence, and never lowers any
    goal's by more than ``log(1 - eps)`` (the narrow component alone is a lower bound)."""
    M = random_psd(rng, 13, 0.5)
    M[3:6, 3:6] += 50.0 * np.eye(3)
    sharp = InverseLQR(M, random_psd(rng, 10, 2.0) + np.diag([1e4] * 3 + [0.0] * 7), DT, k_max=40)
    horizon = HORIZONS["hypotheses"]
    X = reach(rng, 14, GOALS[1], offset=(0.03, 0.0, 0.0))
    narrow = GoalPosterior(sharp, GOALS, horizon, evidence=replace(HEDGED, spread_hedge=0.0))
    hedged = GoalPosterior(sharp, GOALS, horizon, evidence=HEDGED)
    for s in X:
        narrow.update(s)
        hedged.update(s)
    assert hedged.log_likelihood[1] - narrow.log_likelihood[1] > 1.0
    assert np.all(hedged.log_likelihood >= narrow.log_likelihood + np.log1p(-HEDGED.spread_hedge) - 1e-9)


def test_hedge_round_trip_and_validation():
    assert Evidence.from_dict(HEDGED.to_dict()) == HEDGED
    assert "spread_hedge" not in Evidence(goal_spread=0.01).to_dict()
    assert Evidence.from_dict({"temperature": 0.5, "tail": "stationary"}).spread_hedge == 0.0
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="spread_hedge"):
            Evidence(spread_hedge=bad)
    for spreads in ((), (0.0,), (-0.01,), (2.0,), (float("inf"),), (0.01,) * 5):
        with pytest.raises(ValueError, match="hedge_spreads"):
            Evidence(spread_hedge=0.1, hedge_spreads=spreads)
    for bad in ({"weight": 0.1, "spreads": [0.01] * 100}, {"weight": 0.1, "spreads": "0.01"}, [0.1]):
        with pytest.raises(ValueError, match="spread_hedge"):
            Evidence.from_dict({"temperature": 0.5, "spread_hedge": bad})


def test_the_ablation_re_serves_the_fit_without_its_hedge(lqr):
    from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
    from intentd.tools.evaluate import ablations

    model = InverseLQRPredictor(lqr, HORIZONS["hypotheses"], evidence=HEDGED)
    undone = ablations(model)["no_spread_hedge"]
    assert undone.evidence == replace(HEDGED, spread_hedge=0.0) and undone.lqr is model.lqr
    assert "no_spread_hedge" not in ablations(undone)
