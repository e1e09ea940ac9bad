"""Forecast scores: displacement errors, mixture density, highest-density coverage, the spread
calibration, the baselines, and the ``forecast`` block of ``intentd eval``."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import chi2, multivariate_normal

from intentd.daemon.estimation import NO_SMOOTHING
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools import forecast_eval as fe


@pytest.fixture(scope="module")
def learnt(small_inverse_lqr):
    return small_inverse_lqr


def line_dataset(velocity=(0.3, 0.2, 0.0), duration=1.2, rate=60.0) -> Dataset:
    """One straight reach at constant velocity towards goal "a" (goal "b" off to the side)."""
    goals = GoalSet("s", ("a", "b"), np.array([[0.36, 0.24, 0.0], [-0.4, 0.3, 0.0]]))
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    hand = np.asarray(velocity)[None] * t[:, None]
    episode = Episode("e0", "s", "a", t, hand, subject="p", split="test")
    return Dataset("line", {"s": goals}, [episode])


def test_minimum_jerk_meets_its_boundary_conditions() -> None:
    p0, v0, a0, goal, T = np.array([0.1, 0.2, 0.0]), np.array([0.5, -0.2, 0.1]), np.array([1.0, 0.0, -2.0]), \
        np.array([0.5, 0.6, 0.05]), 0.7
    h = 1e-5
    taus = np.array([0.0, h, 2 * h, T - 2 * h, T - h, T, T + 0.3])
    x = fe.minimum_jerk(p0, v0, a0, goal, T, taus)
    np.testing.assert_allclose(x[0], p0, atol=1e-12)
    np.testing.assert_allclose((x[1] - x[0]) / h, v0, atol=1e-3)
    np.testing.assert_allclose((x[2] - 2 * x[1] + x[0]) / h**2, a0, atol=1e-2)
    np.testing.assert_allclose(x[5], goal, atol=1e-12)
    np.testing.assert_allclose((x[5] - x[4]) / h, 0.0, atol=1e-3)
    np.testing.assert_allclose(x[6], goal, atol=1e-12)  # held after T


def test_heading_goal_is_the_goal_along_the_ray() -> None:
    goals = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-0.1, 0.0, 0.0]])
    assert fe.heading_goal(np.zeros(3), np.array([1.0, 0.1, 0.0]), goals) == 0
    assert fe.heading_goal(np.zeros(3), np.array([0.1, 1.0, 0.0]), goals) == 1
    assert fe.heading_goal(np.zeros(3), np.zeros(3), goals) == 2  # still: the nearest goal
    assert fe.heading_goal(np.zeros(3), np.array([0.0, 0.0, -1.0]), goals) == 2  # nothing ahead


def test_mixture_logpdf_matches_scipy(rng) -> None:
    G, J = 3, 4
    means = rng.normal(size=(G, J, 3))
    A = rng.normal(size=(G, J, 3, 3))
    cov = A @ A.transpose(0, 1, 3, 2) + 0.1 * np.eye(3)
    w = np.array([0.2, 0.5, 0.3])
    y = rng.normal(size=(J, 3))
    got = fe.mixture_logpdf(y, w, means, cov)
    want = [math.log(sum(w[g] * multivariate_normal(means[g, j], cov[g, j]).pdf(y[j]) for g in range(G)))
            for j in range(J)]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    # a goal of probability 0 changes nothing
    np.testing.assert_allclose(fe.mixture_logpdf(y, np.array([0.0, 1.0, 0.0]), means, cov),
                               [multivariate_normal(means[1, j], cov[1, j]).logpdf(y[j]) for j in range(J)])


def test_hpd_level_is_uniform_for_draws_from_the_forecast(rng) -> None:
    """The truth drawn from the predicted distribution itself lands inside the alpha region with
    probability alpha: the coverage measure is right for a calibrated forecaster (one Gaussian:
    exact chi-square; a two-goal mixture: Monte Carlo)."""
    J = 1
    cov = np.array([[[[0.04, 0.01, 0.0], [0.01, 0.02, 0.0], [0.0, 0.0, 0.01]]]] * 2).reshape(2, J, 3, 3)
    means = np.array([[[0.0, 0.0, 0.0]], [[0.5, 0.1, 0.0]]])
    for w in (np.array([1.0, 0.0]), np.array([0.6, 0.4])):
        levels = []
        for _ in range(300):
            g = rng.choice(2, p=w)
            y = rng.multivariate_normal(means[g, 0], cov[g, 0])[None]
            levels.append(fe.hpd_level(y, w, means, cov)[0])
        levels = np.asarray(levels)
        for alpha in (0.5, 0.9):
            assert abs(np.mean(levels <= alpha) - alpha) < 0.08, (w, alpha, np.mean(levels <= alpha))
    # a single Gaussian is exactly the chi-square ellipsoid
    y = np.array([[0.1, -0.05, 0.02]])
    d2 = float((y[0] @ np.linalg.solve(cov[0, 0], y[0])))
    assert fe.hpd_level(y, np.array([1.0, 0.0]), means, cov)[0] == pytest.approx(chi2.cdf(d2, 3))


def test_spread_scale_recovers_a_known_scale(rng) -> None:
    """Truths drawn from s^2 C around the mean: the likelihood fit finds s."""
    steps, true_scale = 3, np.array([0.5, 2.0, 4.0])
    C = np.diag([4e-4, 1e-4, 2e-4])
    queries, predictions = [], []
    for _ in range(400):
        means = rng.normal(size=(1, steps, 3))
        truth = np.stack([rng.multivariate_normal(means[0, j], true_scale[j] ** 2 * (C + 1e-6 * np.eye(3)))
                          for j in range(steps)])
        queries.append(fe.Query(None, None, 0, None, None, 0.0, truth, np.ones(steps, bool)))
        predictions.append(fe.Prediction(np.ones(1), means, np.broadcast_to(C, (1, steps, 3, 3)).copy()))
    scale = fe.fit_spread_scale(queries, predictions, steps)
    np.testing.assert_allclose(scale, true_scale, rtol=0.1)
    # a step no query covers takes the nearest fitted one's
    for q in queries:
        q.covered[2] = False
    assert fe.fit_spread_scale(queries, predictions, steps)[2] == pytest.approx(scale[1], rel=1e-6)


def heavy_tailed_draws(rng, n: int, steps: int, C: np.ndarray, weights: np.ndarray, offsets: np.ndarray):
    """Queries whose truths deviate from a goal's mean path heavier-tailed than a Gaussian: the
    goal drawn by ``weights``, then ``N(0, C)`` for 70% of them and ``N(0, 25 C)`` for 30% (a scale
    mixture, as when some people's timing is far off) -- and the predictions that claim ``N(m, C)``."""
    queries, predictions = [], []
    G = len(weights)
    for _ in range(n):
        means = rng.normal(size=(1, steps, 3)) + offsets[:, None, :]  # (G, steps, 3)
        g = rng.choice(G, p=weights)
        wide = 5.0 if rng.random() < 0.3 else 1.0
        truth = means[g] + wide * rng.multivariate_normal(np.zeros(3), C, size=steps)
        queries.append(fe.Query(None, None, 0, None, None, 0.0, truth, np.ones(steps, bool)))
        predictions.append(fe.Prediction(weights.copy(), means, np.broadcast_to(C, (G, steps, 3, 3)).copy()))
    return queries, predictions


def stacked(queries, predictions, calibration=None, scale=None):
    """The queries' points as one long forecast (their goal weights are the same), for one
    :func:`hpd_level` call: y (Q J, 3), means (G, Q J, 3), calibrated cov (G, Q J, 3, 3)."""
    y = np.concatenate([q.truth for q in queries])
    means = np.concatenate([p.means for p in predictions], axis=1)
    cov = np.concatenate([calibration.apply(p.cov, p.progress) if scale is None else fe.calibrated(p.cov, scale)
                          for p in predictions], axis=1)
    return y, predictions[0].weights, means, cov


def held_out_coverage(calibration, queries, predictions, level: float) -> float:
    return float(np.mean(fe.hpd_level(*stacked(queries, predictions, calibration)) <= level))


@pytest.mark.parametrize("weights", [np.array([1.0]), np.array([0.6, 0.4])], ids=["one goal", "two goals"])
def test_coverage_fit_makes_the_90_region_cover_90_percent_of_new_heavy_tailed_draws(rng, weights) -> None:
    """The spread fitted to coverage covers 90% of fresh truths whose errors are heavier-tailed
    than a Gaussian; the likelihood fit, on the same calibration set, under-covers them."""
    steps, C = 2, np.diag([4e-4, 1e-4, 2e-4])
    offsets = np.array([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0]])[: len(weights)]
    calib = heavy_tailed_draws(rng, 400, steps, C, weights, offsets)
    test = heavy_tailed_draws(rng, 600, steps, C, weights, offsets)
    fitted = fe.fit_spread_calibration(*calib, steps)
    assert fitted.fit == "coverage" and fitted.level == 0.9 and fitted.scale.shape == (1, steps)
    assert abs(held_out_coverage(fitted, *test, 0.9) - 0.9) < 0.03
    by_likelihood = fe.fit_spread_calibration(*calib, steps, fit="likelihood")
    assert by_likelihood.fit == "likelihood" and by_likelihood.level is None
    assert held_out_coverage(by_likelihood, *test, 0.9) < 0.86
    # on the calibration set itself the fitted region holds ceil(0.9 n) truths per step, and a
    # slightly smaller scale fewer: the smallest such scale
    for j in range(steps):
        def inside(scale):
            step = [fe.Query(None, None, 0, None, None, 0.0, q.truth[j:j + 1], q.covered[j:j + 1]) for q in calib[0]]
            cut = [fe.Prediction(p.weights, p.means[:, j:j + 1], p.cov[:, j:j + 1]) for p in calib[1]]
            return int(np.sum(fe.hpd_level(*stacked(step, cut, scale=np.array([scale]))) <= 0.9))
        s = fitted.scale[0, j]
        assert inside(s) >= math.ceil(0.9 * 400) > inside(s * 0.999)
    with pytest.raises(ValueError, match="fit"):
        fe.fit_spread_calibration(*calib, steps, fit="quantile")


def test_the_coverage_fit_scores_levels_exactly_as_the_evaluation(rng) -> None:
    """The fit's fast level at any per-step scale is :func:`hpd_level` of the scaled covariances."""
    steps = 4
    for G in (1, 3):
        weights = np.array([1.0]) if G == 1 else np.array([0.5, 0.3, 0.2])
        A = rng.normal(size=(G, steps, 3, 3)) * 0.02
        cov = A @ np.swapaxes(A, -1, -2)
        p = fe.Prediction(weights, rng.normal(size=(G, steps, 3)) * 0.05, cov)
        q = fe.Query(None, None, 0, None, None, 0.0, rng.normal(size=(steps, 3)) * 0.05,
                     np.array([True, True, False, True]))
        s = np.array([0.5, 2.0, 3.0])
        want = fe.hpd_level(q.truth[q.covered], weights, p.means[:, q.covered],
                            fe.calibrated(p.cov[:, q.covered], s))
        np.testing.assert_allclose(fe._levels_at(fe._level_terms(q, p, steps), s), want, atol=1e-12)


def test_constant_velocity_is_exact_on_a_straight_constant_speed_reach() -> None:
    data = line_dataset()
    queries = fe.make_queries(data, data.episodes, (0.5,), 1 / 30, NO_SMOOTHING, 30)
    (q,) = queries
    assert q.covered.sum() == pytest.approx((1.2 - (q.t0 - 0.0)) * 30, abs=1)  # cut at the reach's end
    paths = fe.baseline_paths(q, 1 / 30, 30, (0.0, 0.0))
    np.testing.assert_allclose(paths["constant_velocity"][q.covered], q.truth[q.covered], atol=1e-9)
    np.testing.assert_allclose(paths["constant_acceleration"][q.covered], q.truth[q.covered], atol=1e-6)
    # the oracle reference stops where and when the reach does: held at its last position after
    oracle = fe.reference_paths(q, 1 / 30, 30)["oracle_minimum_jerk"]
    assert not q.covered.all()
    np.testing.assert_allclose(oracle[~q.covered], np.broadcast_to(q.episode.hand[-1], oracle[~q.covered].shape),
                               atol=1e-12)
    np.testing.assert_allclose(oracle[0], minimum_jerk_first_step(q), atol=1e-12)


def minimum_jerk_first_step(q):
    x, e = q.states[-1], q.episode
    return fe.minimum_jerk(x[0:3], x[3:6], x[6:9], e.hand[-1], float(e.t[-1]) - q.t0, np.array([1 / 30]))[0]


def test_model_forecast_at_a_cut_ignores_the_future(learnt) -> None:
    """Changing every hand sample after the cut leaves the scored forecast unchanged."""
    data, model = learnt
    e = data.split("test")[0]
    later = e.t > e.t[0] + 0.4 * (e.t[-1] - e.t[0])
    moved = Episode(e.episode, e.goal_set, e.goal, e.t, e.hand + later[:, None] * 0.2, subject=e.subject,
                    split=e.split)
    one = Dataset("a", data.goal_sets, [e])
    two = Dataset("b", data.goal_sets, [moved])
    (qa,) = fe.make_queries(one, one.episodes, (0.4,), model.dt, model.smoothing, 30)
    (qb,) = fe.make_queries(two, two.episodes, (0.4,), model.dt, model.smoothing, 30)
    pa, pb = fe.model_prediction(model, qa, 30), fe.model_prediction(model, qb, 30)
    np.testing.assert_array_equal(pa.means, pb.means)
    np.testing.assert_array_equal(pa.weights, pb.weights)
    assert not np.allclose(qa.truth, qb.truth)  # the truth did change
    assert pa.means.shape == (len(qa.goal_positions), 30, 3) and 0 <= pa.progress <= 1


def test_eval_writes_a_forecast_block_report_and_plot(learnt, tmp_path) -> None:
    from intentd.tools import evaluate as ev

    from intentd.daemon.model.paths import ForecastPath

    data, model = learnt
    model = model.with_settings(forecast_path=ForecastPath("minimum_jerk"))
    registry = {"lqr": ev.Method("lqr", lambda *a, **k: model, "the small model"),
                "direction": ev.METHODS["direction"]}
    result = ev.evaluate(data, data.split("train"), data, data.split("test"), ["lqr", "direction"],
                         valid_episodes=data.split("valid"), registry=registry)
    block = result.forecast
    # the direction baseline makes no forecast; the path the model does not serve (the closed loop)
    # is scored beside the one it does
    assert set(block["methods"]) == {"lqr", "lqr~closed_loop_path"}
    assert block["methods"]["lqr"]["ade_m"]["0.5"] != block["methods"]["lqr~closed_loop_path"]["ade_m"]["0.5"]
    assert set(block["baselines"]) == set(fe.BASELINES) and set(block["references"]) == set(fe.REFERENCES)
    assert block["fractions"] == [0.2, 0.4, 0.6, 0.8] and block["calibration"]["source"] == "valid"
    lqr = block["methods"]["lqr"]
    for measure in ("ade_m", "fde_m", "min_ade_m", "map_ade_m", "nll_nats", "coverage_50", "coverage_90",
                    "nll_raw_nats", "coverage_90_raw"):
        assert set(lqr[measure]) == {"0.25", "0.5", "1"}
        assert len(lqr[measure]["0.5"]) == 4
    for h in ("0.25", "0.5", "1"):
        for f in range(4):
            assert lqr["min_ade_m"][h][f] <= lqr["map_ade_m"][h][f] + 1e-12  # the best goal is best
            assert 0 <= lqr["coverage_50"][h][f] <= lqr["coverage_90"][h][f] <= 1
    cv = block["baselines"]["constant_velocity"]
    assert "min_ade_m" not in cv and len(cv["spread_sigma_m"]) == 30
    doc = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert doc["forecast"]["methods"]["lqr"]["ade_m"]["0.5"] == pytest.approx(lqr["ade_m"]["0.5"], nan_ok=True)
    report = ev.markdown_report(result, {}, registry)
    assert "## Hand-path forecast" in report and "| constant_velocity | ADE (m) |" in report
    # every forecasting method's goals, in the JSON and the report
    assert set(doc["forecast"]["goals"]["methods"]) == {"lqr", "lqr~closed_loop_path"}
    assert "**Goals at 0.5 s**" in report and "| lqr | ADE vs constant velocity |" in report
    written = fe.write_plot(block, tmp_path)
    (path,) = written.values()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # no forecasting method, no block; and --no-forecast turns it off
    assert ev.evaluate(data, data.split("train"), data, data.split("test"), ["direction"]).forecast is None
    assert ev.evaluate(data, data.split("train"), data, data.split("test"), ["lqr"], registry=registry,
                       forecast=False).forecast is None


def test_spread_calibration_bins_and_serves_the_handover(learnt) -> None:
    data, model = learnt
    calibration = fe.fit_model_spread(model, data, data.split("valid"))
    assert calibration.scale.shape[1] == 30 and np.all(calibration.scale > 0)
    assert np.all(np.diff(calibration.edges) > 0)
    post = model.new_posterior(data.goals_of(data.split("test")[0]).positions)
    e = data.split("test")[0]
    from intentd.daemon.estimation import track_episode

    _, states, _ = track_episode(e.t, e.hand, model.dt, model.smoothing)
    for x in states[:10]:
        post.update(x)
    fc = post.forecast(steps=45, with_cov=True)
    cov = calibration.for_posterior(post, fc)
    progress = fe.reach_progress(post.steps, fc.steps_to_go, post.probabilities)
    scale = calibration.scale[calibration.bin(progress)]
    np.testing.assert_allclose(cov[:, 5], scale[4] ** 2 * (fc.cov[:, 5] + 1e-6 * np.eye(3)))
    np.testing.assert_allclose(cov[:, 44], scale[-1] ** 2 * (fc.cov[:, 44] + 1e-6 * np.eye(3)))


def test_a_grid_models_served_forecast_is_scored_on_the_same_cuts(small_medirl) -> None:
    """A MEDIRL model's forecast is the daemon's (``ServedGridModel``) after the cut's samples,
    its rows moved from the cut's last sample onto the cut's track times; it ignores the future,
    equals the served rows when the two times agree, and ``evaluate_forecasts`` scores it beside
    the baselines when no inverse-LQR model is in the run."""
    from dataclasses import replace

    from intentd.daemon.model.grid_predictor import ServedGridModel

    data, goals, model = small_medirl
    dt, steps = ServedGridModel.FORECAST_STEP_S, 30
    e = data.episodes[0]
    later = e.t > e.t[0] + 0.5 * (e.t[-1] - e.t[0])
    moved = Episode(e.episode, e.goal_set, e.goal, e.t, e.hand + later[:, None] * 0.2, subject=e.subject,
                    split=e.split)
    (qa,) = fe.make_queries(data, [e], (0.5,), dt, fe.Smoothing(), steps)
    (qb,) = fe.make_queries(Dataset("b", data.goal_sets, [moved]), [moved], (0.5,), dt, fe.Smoothing(), steps)
    pa, pb = fe.grid_prediction(model, qa, steps, dt), fe.grid_prediction(model, qb, steps, dt)
    np.testing.assert_array_equal(pa.means, pb.means)
    assert pa.means.shape == (len(goals.ids), steps, 3) and pa.cov.shape == (len(goals.ids), steps, 3, 3)
    assert 0 <= pa.progress <= 1 and np.isclose(pa.weights.sum(), 1.0)
    # with the track's time at the cut's last sample the rows are the served ones, unmoved
    post = ServedGridModel(model, forecast_step_s=dt).new_posterior(goals.positions)
    for t, p in zip(qa.cut.t, qa.cut.hand):
        post.update((float(t), p))
    served = post.forecast(steps=steps + 1, with_cov=True, weights=pa.weights)
    same = fe.grid_prediction(model, replace(qa, t0=float(qa.cut.t[-1])), steps, dt)
    np.testing.assert_allclose(same.means, served.means[:, 1:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(same.cov, served.cov[:, 1:], rtol=0, atol=1e-12)
    # half a step earlier: halfway between two served rows
    half = fe.grid_prediction(model, replace(qa, t0=float(qa.cut.t[-1]) - 0.5 * dt), steps, dt)
    np.testing.assert_allclose(half.means[:, 1:], 0.5 * (served.means[:, 1:-1] + served.means[:, 2:]), atol=1e-12)
    block = fe.evaluate_forecasts({"medirl": model}, data, data.episodes[:6], data, data.episodes[6:], (0.3, 0.6))
    assert set(block["methods"]) == {"medirl"} and set(block["baselines"]) == set(fe.BASELINES)
    # the spread the model file carries is scored beside the evaluation's own (none here)
    from intentd.daemon.model.grid_predictor import GridGoalModel
    from intentd.daemon.model.spread import SpreadCalibration

    assert not set(fe.SERVED_MEASURES.values()) & set(block["methods"]["medirl"])
    spread = SpreadCalibration(np.array([-np.inf, 0.3, np.inf]), np.stack([np.full(steps, 3.0), np.full(steps, 9.0)]),
                               "coverage", 0.9)
    carrying = GridGoalModel.from_dict({**model.to_dict(), "forecast_spread": spread.to_dict()})
    got = fe.evaluate_forecasts({"medirl": carrying}, data, data.episodes[:6], data, data.episodes[6:], (0.3, 0.6))
    test_q = fe.make_queries(data, data.episodes[6:], (0.3, 0.6), dt, fe.Smoothing(), steps)
    want = fe.summarise(fe.record(test_q, [fe.grid_prediction(carrying, q, steps, dt) for q in test_q], spread, dt), 2, dt)
    for measure, served in fe.SERVED_MEASURES.items():
        for h in ("0.25", "0.5", "1"):
            np.testing.assert_array_equal(got["methods"]["medirl"][served][h], want[measure][h])
            np.testing.assert_array_equal(got["methods"]["medirl"][measure][h], block["methods"]["medirl"][measure][h])
    assert got["methods"]["medirl"]["coverage_90_served"] != block["methods"]["medirl"]["coverage_90"]
    assert block["dt_s"] == dt
    ade = np.array(block["methods"]["medirl"]["ade_m"]["0.5"], dtype=float)
    assert ade.shape == (2,) and np.all(np.isfinite(ade)) and np.all(ade > 0)


def test_a_cross_validated_report_shows_each_folds_forecast(learnt) -> None:
    from intentd.tools import evaluate as ev

    data, model = learnt
    registry = {"lqr": ev.Method("lqr", lambda *a, **k: model, "the small model")}
    result = ev.cross_validate(data, ["lqr"], (0.4, 0.8), registry=registry)
    people = [", ".join(t) for t in result.folds.test_subjects]
    assert len(people) == 2 and all(e.forecast is not None for e in result.folds.evaluations)
    report = ev.markdown_report(result, {}, registry)
    for k, person in enumerate(people):
        assert f"### Fold {k + 1} (test {person}): hand-path forecast" in report
    assert report.count("| constant_velocity | ADE (m) |") == 2 * 3  # every fold, every look-ahead


def test_fitting_the_spread_bins_in_threads_gives_the_same_scales(learnt) -> None:
    data, model = learnt
    steps = 30
    queries = fe.make_queries(data, data.split("valid"), fe.FORECAST_FRACTIONS, model.dt, model.smoothing, steps)
    predictions = [fe.model_prediction(model, q, steps) for q in queries]
    one = fe.fit_spread_calibration(queries, predictions, steps, iterations=12)
    two = fe.fit_spread_calibration(queries, predictions, steps, iterations=12, threads=2)
    assert len(one.scale) > 1  # several bins, so the threads had work to share
    np.testing.assert_array_equal(one.scale, two.scale)
    np.testing.assert_array_equal(one.edges, two.edges)


def test_one_training_persons_spread_is_inflated_and_several_peoples_is_not(learnt) -> None:
    """The scales fitted on the one training person's own reaches are served and evaluated times
    ONE_PERSON_SPREAD_INFLATION (the next person deviates more); a held-out person, or several
    training people, take none. The inflation multiplies the fitted scales exactly."""
    from intentd.tools import evaluate as ev
    from intentd.tools.train import with_forecast_spread

    data, model = learnt
    k = fe.ONE_PERSON_SPREAD_INFLATION
    assert k > 1.0
    person = data.split("valid")[0].subject
    own = [e for e in data.episodes if e.subject == person and e.split != "test"]
    train, valid = own[: len(own) // 2], own[len(own) // 2:]
    other = [e for e in data.episodes if e.subject != person][:3]
    assert fe.spread_inflation(train, valid) == k
    assert fe.spread_inflation(train, other) == 1.0 and fe.spread_inflation(train + other, valid) == 1.0

    plain = fe.fit_model_spread(model, data, valid)
    inflated = fe.fit_model_spread(model, data, valid, inflation=k)
    np.testing.assert_array_equal(inflated.edges, plain.edges)
    np.testing.assert_allclose(inflated.scale, k * plain.scale, rtol=1e-15)
    with pytest.raises(ValueError, match="inflation"):
        fe.fit_model_spread(model, data, valid, inflation=0.0)

    served = with_forecast_spread(model, data, train, valid, progress=False)
    np.testing.assert_allclose(served.spread.scale, inflated.scale, rtol=1e-15)
    assert served.training["forecast_spread"]["inflation"] == k
    assert with_forecast_spread(model, data, train, other, progress=False).training["forecast_spread"]["inflation"] == 1.0

    registry = {"lqr": ev.Method("lqr", lambda *a, **kw: model, "the small model")}
    test = data.split("test")
    for calibration, want in ((valid, k), (other, 1.0)):
        block = ev.evaluate(data, train, data, test, ["lqr"], valid_episodes=calibration, registry=registry).forecast
        assert block["methods"]["lqr"]["spread_calibration"]["inflation"] == want
        assert (f"widened {fe.ONE_PERSON_SPREAD_INFLATION:g}x" in "\n".join(fe.markdown_section(block))) == (want != 1.0)


def test_the_forecast_goals_are_read_off_the_block_as_the_readme_states_them() -> None:
    """ADE at least 30% below constant velocity's; the proposed goal asks that only where the
    oracle is at least 50% below it (else no worse); 90% coverage within 85-95%; NLL below every
    baseline's. Four fractions built to fall on each side of each rule, and one with no query."""
    nan = math.nan

    def forecaster(ade, cov=None, nll=None):
        return {"ade_m": {"0.5": ade}, "coverage_90": {"0.5": cov or [0.9] * 5}, "nll_nats": {"0.5": nll or [-5.0] * 5}}

    block = {
        "methods": {"m": forecaster([0.069, 0.08, 0.095, 0.11, nan], cov=[0.84, 0.85, 0.95, 0.96, nan],
                                    nll=[-5.0, -4.6, -6.1, -4.5, nan])},
        "baselines": {"constant_velocity": forecaster([0.1] * 5, nll=[-4.9, -4.5, -6.0, -5.0, -5.0]),
                      "minimum_jerk": forecaster([0.2] * 5, nll=[-4.0, -4.2, -6.2, -4.0, -4.0])},
        "references": {"oracle_minimum_jerk": forecaster([0.04, 0.06, 0.05, 0.2, 0.1])},
    }
    goals = fe.forecast_goals(block)["methods"]["m"]
    np.testing.assert_allclose(goals["ade_vs_constant_velocity"][:4], [-0.31, -0.2, -0.05, 0.1])
    assert goals["ade"] == [True, False, False, False, None]
    # oracle -60% (so -30% asked: met), -40% (no worse asked: met), -50% (-30% asked: missed), +100% (missed)
    assert goals["proposed"] == [True, True, False, False, None]
    assert goals["coverage"] == [False, True, True, False, None]
    assert goals["nll"] == [True, True, False, False, None]
    assert goals["best_baseline_nll"][:4] == [-4.9, -4.5, -6.2, -5.0]
    lines = "\n".join(fe._goal_lines(fe.forecast_goals(block), "20% | 40% | 60% | 80% | 100%", 5))
    assert "| m | ADE vs constant velocity | -31% | -20% | -5% | +10% | - |" in lines
    assert "|  | proposed ADE goal | met | met | missed | missed | - |" in lines
