"""The goal spread: the evidence marginalised over a per-reach offset of where the hand ends.

``P(s | g, h) = int N(d; 0, sigma^2 I) P(s | g + d, h) dd`` in closed form (daemon/model/posterior.py,
"Goal spread"), checked against Gauss-Hermite quadrature of the posterior's own evidence at
shifted goal positions, in every horizon mode and past the hypotheses' end."""
import numpy as np
import pytest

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


def test_training_chooses_the_spread_on_the_held_out_person():
    from intentd.tools.synth import synthesise
    from intentd.tools.train import (DEFAULT_GOAL_SPREAD, GOAL_SPREAD_CANDIDATES, TrainOptions, held_out_person,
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
    # served as chosen; a refitted temperature may only lower the held-out person's loss
    assert validation_log_loss(model, data, valid) <= losses[chosen] + 1e-9
    # given: served as given; one training person: the default
    given = train_inverse_lqr(data, train, valid, TrainOptions(**{**opts.__dict__, "goal_spread": 0.03}))
    assert given.evidence.goal_spread == 0.03 and given.training["goal_spread"]["how"] == "given"
    alone = [e for e in train if e.subject == train[0].subject]
    single = train_inverse_lqr(data, alone, alone, opts)
    assert single.evidence.goal_spread == DEFAULT_GOAL_SPREAD
    assert single.training["goal_spread"]["how"].startswith("default")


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
