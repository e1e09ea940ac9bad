"""The forecast's mean path (daemon/model/paths.py): the minimum-jerk quintic and its timing, the
closed loop past its hypothesis' time, the model-file field and the training choice."""
import json

import numpy as np
import pytest
from scipy.stats import lognorm

from test_posterior import DT, lqr, reach  # noqa: F401 (the model fixture and the reach of those tests)
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.lqr import goal_states
from intentd.daemon.model.paths import ForecastPath, minimum_jerk, remaining_states
from intentd.daemon.model.posterior import Evidence, GoalPosterior, Horizon
from intentd.protocol.modelfile import read_model_file, write_model_file

GOALS = np.array([[0.3, 0.5, 0.0], [-0.2, 0.45, 0.05], [0.05, 0.6, -0.1]])
LENGTHS, LOG_PRIOR = (12, 18, 25), tuple(np.log([0.3, 0.4, 0.3]))


def test_the_quintic_meets_its_end_conditions_for_every_goal_at_once() -> None:
    p0, v0, a0 = np.array([0.1, 0.2, 0.0]), np.array([0.5, -0.2, 0.1]), np.array([1.0, 0.0, -2.0])
    T = np.array([0.7, 0.25, 1.3])
    h = 1e-6
    for g in range(3):
        taus = np.array([0.0, h, 2 * h, T[g] - 2 * h, T[g] - h, T[g], T[g] + 0.3])
        x = minimum_jerk(p0, v0, a0, GOALS, T, taus)[g]
        np.testing.assert_allclose(x[0], p0, atol=1e-12)
        np.testing.assert_allclose((x[1] - x[0]) / h, v0, atol=1e-3)
        np.testing.assert_allclose((x[2] - 2 * x[1] + x[0]) / h ** 2, a0, atol=5e-3)
        np.testing.assert_allclose(x[5], GOALS[g], atol=1e-12)
        np.testing.assert_allclose((x[5] - x[4]) / h, 0.0, atol=1e-3)  # at rest at the target
        np.testing.assert_allclose((x[5] - 2 * x[4] + x[3]) / h ** 2, 0.0, atol=5e-3)
        np.testing.assert_allclose(x[6], GOALS[g], atol=1e-12)  # and held after T
    # one contiguous block, as the forecast message encodes it without another copy
    assert minimum_jerk(p0, v0, a0, GOALS, T, np.linspace(0.0, 1.5, 31)).flags.c_contiguous
    with pytest.raises(ValueError, match="positive"):
        minimum_jerk(p0, v0, a0, GOALS, np.array([0.5, 0.0, 0.5]), np.zeros(1))


def test_the_quintic_has_less_jerk_than_any_path_with_the_same_end_conditions(rng) -> None:
    """Flash & Hogan: among paths with these end conditions the quintic minimises the integral of
    squared jerk; adding a perturbation that keeps them (vanishing with its first two
    derivatives at both ends) can only add jerk."""
    T, p0, v0, a0 = 0.6, np.zeros(3), np.array([0.4, 0.1, 0.0]), np.array([-1.0, 0.5, 0.0])
    t = np.linspace(0.0, T, 4001)
    x = minimum_jerk(p0, v0, a0, GOALS[:1], np.array([T]), t)[0]

    def jerk_energy(path):
        j = np.gradient(np.gradient(np.gradient(path, t, axis=0), t, axis=0), t, axis=0)
        return float(np.sum(j[5:-5] ** 2) * (t[1] - t[0]))

    s = t / T
    bump = (s * (1 - s)) ** 3  # zero with its first two derivatives at 0 and T
    for _ in range(5):
        assert jerk_energy(x + np.outer(bump, rng.normal(scale=0.05, size=3))) > jerk_energy(x)


def test_remaining_time_is_the_median_of_the_duration_given_what_was_seen() -> None:
    a, b, sigma = 3.2, 0.5, 0.3
    d = np.array([0.2, 0.5])
    mu = a + b * np.log(d)
    for seen in (1, 10, 25, 60):
        left = remaining_states((), (), (a, b, sigma), d, seen)
        for g in range(2):
            dist = lognorm(s=sigma, scale=np.exp(mu[g]))
            # the median of T | T >= seen: half the surviving mass lies beyond it
            total = dist.isf(0.5 * dist.sf(seen))
            assert left[g] == max(int(np.rint(total - seen)), 1)
    assert np.all(remaining_states((), (), (a, b, sigma), d, 10_000) >= 1)  # never 0: the hand is still going


def test_remaining_time_without_a_duration_model_is_the_lengths_prior_median_beyond_what_was_seen() -> None:
    lengths, log_prior = (25, 12, 18), np.log([0.3, 0.3, 0.4])  # unsorted on purpose
    d = np.zeros(2)
    np.testing.assert_array_equal(remaining_states(lengths, log_prior, None, d, 5), 18 - 5)  # median of 12/18/25
    np.testing.assert_array_equal(remaining_states(lengths, log_prior, None, d, 15), 18 - 15)  # 18 (4/7), 25 (3/7)
    np.testing.assert_array_equal(remaining_states(lengths, log_prior, None, d, 20), 25 - 20)
    np.testing.assert_array_equal(remaining_states(lengths, log_prior, None, d, 30), 1)  # past them all


@pytest.mark.parametrize("horizon", [Horizon("hypotheses", LENGTHS, LOG_PRIOR),
                                     Horizon("hypotheses", LENGTHS, LOG_PRIOR, duration_model=(3.0, 0.6, 0.2))])
def test_a_minimum_jerk_forecast_is_the_quintic_to_each_target_over_the_remaining_time(rng, lqr, horizon):
    X = reach(rng, 16, GOALS[1])
    post = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(goal_spread=0.02),
                         path=ForecastPath("minimum_jerk"))
    for x in X[:7]:
        post.update(x)
    fc = post.forecast(steps=30, with_cov=True)
    d = np.linalg.norm(GOALS - X[0, :3], axis=1)
    left = remaining_states(horizon.lengths, horizon.log_prior, horizon.duration_model, d, 7)
    np.testing.assert_array_equal(fc.steps_to_go, left)
    targets = post.goal_targets()
    assert not np.allclose(targets, GOALS)  # the expected end points, not the registered goals
    taus = DT * np.arange(31)
    for g in range(len(GOALS)):
        np.testing.assert_allclose(fc.means[g], minimum_jerk(X[6, :3], X[6, 3:6], X[6, 6:9], targets[g:g + 1],
                                                             left[g:g + 1] * DT, taus)[0], atol=1e-12)
        np.testing.assert_allclose(fc.means[g, left[g]:], np.broadcast_to(targets[g], (31 - left[g], 3)), atol=1e-12)
    tables = lqr.forecast_tables(30, k_max=max(LENGTHS))
    np.testing.assert_allclose(fc.cov, tables.covariance[left])
    np.testing.assert_allclose(fc.mixture, np.einsum("g,gsi->si", post.probabilities, fc.means))


def test_past_its_time_the_closed_loop_follows_the_dare_policy_under_the_stationary_tail(rng, lqr):
    """The evidence scores the steps past a hypothesis' length with the DARE policy (the hand
    moves on at its steady rate); the forecast from there does the same, not hold still. Under
    the seed's ``hold`` tail it holds."""
    X = reach(rng, 30, GOALS[0])
    paths = {}
    for tail in ("stationary", "hold"):
        post = GoalPosterior(lqr, GOALS, Horizon("hypotheses", LENGTHS, LOG_PRIOR), evidence=Evidence(tail=tail))
        for x in X[:28]:  # past every length
            post.update(x)
        fc = post.forecast(steps=10, with_cov=True)
        np.testing.assert_array_equal(fc.steps_to_go, 0)
        paths[tail] = fc
    np.testing.assert_allclose(paths["hold"].means, np.broadcast_to(X[27, :3], (3, 11, 3)))
    B = lqr.B
    Acl = lqr.A - B @ lqr.stationary.K
    BSB = B @ np.linalg.inv(2 * lqr.stationary.Huu) @ B.T
    for gi, g in enumerate(GOALS):
        z, S = X[27] - goal_states(g)[0], np.zeros((10, 10))
        for j in range(1, 11):
            z, S = Acl @ z, Acl @ S @ Acl.T + BSB
            np.testing.assert_allclose(paths["stationary"].means[gi, j], z[:3] + g, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(paths["stationary"].cov[gi, j], S[:3, :3], rtol=1e-9, atol=1e-14)
    assert np.linalg.norm(paths["stationary"].means[0, -1] - X[27, :3]) > 1e-4  # it moves


def test_the_path_kind_is_a_model_file_field_and_a_file_without_it_serves_the_closed_loop(rng, lqr, tmp_path):
    model = InverseLQRPredictor(lqr=lqr, horizon=Horizon("hypotheses", LENGTHS, LOG_PRIOR))
    assert model.forecast_path.kind == "closed_loop"
    path = tmp_path / "m.json"
    write_model_file(path, model.with_settings(forecast_path=ForecastPath("minimum_jerk")).to_dict())
    back = InverseLQRPredictor.from_dict(read_model_file(path))
    assert back.forecast_path.kind == "minimum_jerk"
    assert back.new_posterior(GOALS).path.kind == "minimum_jerk"
    d = json.loads(path.read_text())
    del d["forecast_path"]
    assert InverseLQRPredictor.from_dict(d).forecast_path.kind == "closed_loop"
    d["forecast_path"] = {"kind": "straight_line"}
    with pytest.raises(ValueError, match="forecast path must be one of"):
        InverseLQRPredictor.from_dict(d)
    with pytest.raises(ValueError, match="needs horizon lengths"):
        InverseLQRPredictor(lqr=lqr, horizon=Horizon("stationary"), forecast_path=ForecastPath("minimum_jerk"))
    # re-served without horizon lengths (intentd predict --horizon stationary), the closed loop
    assert back.with_settings(horizon=Horizon("stationary")).forecast_path.kind == "closed_loop"
    assert back.with_settings(horizon=Horizon("known")).forecast_path.kind == "minimum_jerk"
    with pytest.raises(ValueError, match="needs horizon lengths"):
        back.with_settings(horizon=Horizon("stationary"), forecast_path=ForecastPath("minimum_jerk"))


def test_training_serves_the_path_of_lower_validation_ade(small_inverse_lqr):
    from intentd.tools.forecast_eval import mixture_ade
    from intentd.tools.train import TrainOptions, choose_forecast_path, split_for_training

    data, model = small_inverse_lqr
    _, valid = split_for_training(data)
    chosen, report = choose_forecast_path(model, data, valid, TrainOptions(progress=False))
    ade = {k: mixture_ade(model.with_settings(forecast_path=ForecastPath(k)), data, valid)
           for k in ("closed_loop", "minimum_jerk")}
    assert report["validation_ade_m"] == pytest.approx(ade)
    assert chosen.forecast_path.kind == report["value"] == min(ade, key=ade.get)
    given, report = choose_forecast_path(model, data, valid, TrainOptions(forecast_path="closed_loop", progress=False))
    assert given.forecast_path.kind == "closed_loop" and report["how"] == "given"
