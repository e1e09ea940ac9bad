"""The pool of a model and the reach shape, served (daemon/model/pooled.py): sample by sample it is
its own ``predict_proba``, the fitted pool is the model it writes, and its model file is checked."""
from __future__ import annotations

import math

import numpy as np
import pytest

from intentd.daemon.model.loader import load_model, model_from_dict
from intentd.daemon.model.pooled import PooledGoalModel, ServedPooled
from intentd.daemon.model.reach_shape_model import ReachShapeModel
from intentd.daemon.model.served import served_model
from intentd.protocol.dataset import GoalSet
from intentd.protocol.modelfile import ModelFileError, validate_model, write_model_file
from intentd.tools import synth
from intentd.tools.bench_zenoh import write_random_model
from intentd.tools.pooled_predictor import PooledPredictor
from intentd.tools.reach_shape_predictor import ReachShapePredictor

SHAPE = ReachShapeModel(theta=(math.log(0.01), math.log(0.05), 0.02, math.log(0.02), math.log(0.05), math.log(0.003),
                               0.05, 0.0, 0.0, 0.0),
                        up=(0.0, 0.0, 1.0), duration_range=(0.3, 1.6), sample_period=0.03, temperature=1.5)


@pytest.fixture(scope="module")
def data():
    return synth.synthesise("handover", 40, 4, seed=3)


@pytest.fixture(scope="module")
def pooled(tmp_path_factory):
    base = load_model(write_random_model(tmp_path_factory.mktemp("pool") / "base.json", dt=1 / 30))
    return PooledGoalModel(base, SHAPE, log_weights=(0.3, -0.4, -0.2, 0.6))


def _served_rows(served, episodes, goals: GoalSet, priors=None) -> list[np.ndarray]:
    """Each episode's per-sample probabilities as the runtime makes them: one track and posterior
    for the subject, reset at every reach onset, observe before the states a sample completes."""
    track, posterior = served.new_track(), served.new_posterior(goals.positions)
    out = []
    for k, e in enumerate(episodes):
        track.reset()
        posterior.reset()
        rows = []
        for i, (t, p) in enumerate(zip(e.t, e.hand)):
            posterior.set_prior(None if priors is None else priors[k][i])
            posterior.observe(t, p)
            for _, state in track.push(t, p):
                posterior.update(state)
            rows.append(posterior.probabilities.copy())
        out.append(np.array(rows))
    return out


def test_the_served_pool_is_its_predict_proba_sample_by_sample(pooled, data) -> None:
    """Through the runtime's calls, reach after reach (and with a per-sample prior, as the gaze
    prior arrives), the served posterior equals ``predict_proba`` to 1e-9; it differs from both
    components alone, and its weights are eq. 2's at the distance travelled."""
    served = served_model(pooled)
    assert isinstance(served, ServedPooled) and served.kind == "pooled"
    episodes = data.episodes[:4]
    goals = data.goals_of(episodes[0])
    rng = np.random.default_rng(0)
    priors = [rng.dirichlet(np.ones(len(goals.ids)), size=len(e.t)) for e in episodes]
    for rows, prior_rows, e in zip(_served_rows(served, episodes, goals), _served_rows(served, episodes, goals, priors),
                                   episodes):
        want = pooled.predict_proba(e, goals)
        np.testing.assert_allclose(rows, want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(prior_rows, pooled.predict_proba(e, goals, prior=priors[episodes.index(e)]),
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(rows.sum(axis=1), 1.0, atol=1e-12)
        assert np.abs(want - pooled.base.predict_proba(e, goals)).max() > 1e-3
    # the forecast is the base's paths mixed by the pooled posterior
    posterior = served.new_posterior(goals.positions)
    track = served.new_track()
    for t, p in zip(episodes[0].t, episodes[0].hand):
        posterior.observe(t, p)
        for _, state in track.push(t, p):
            posterior.update(state)
    forecast = posterior.forecast(5)
    np.testing.assert_allclose(forecast.mixture, np.einsum("g,gsd->sd", posterior.probabilities, forecast.means),
                               atol=1e-12)


def test_a_fitted_pool_writes_the_model_it_is(data, tmp_path) -> None:
    """``PooledPredictor.to_model`` (components listed reach shape first) writes a model file whose
    loaded model predicts what the fitted pool predicts."""
    base_path = write_random_model(tmp_path / "base.json", dt=1 / 30)

    def random_base(train, dataset, seed, valid_episodes=None):
        return load_model(base_path)

    def small_shape(train, dataset, seed, valid_episodes=None):
        return ReachShapePredictor(fit_reaches=4, fit_evaluations=12, valid_reaches=3, check_every=6,
                                   seed=seed).fit(train, dataset, valid_episodes=valid_episodes)

    by = lambda *s: [e for e in data.episodes if e.subject in s]  # noqa: E731
    pool = PooledPredictor({"reach_shape": small_shape, "base": random_base}).fit(by("s01", "s02"), data, by("s03"))
    path = tmp_path / "pooled.json"
    write_model_file(path, pool.to_model().to_dict())
    loaded = load_model(path)
    assert isinstance(loaded, PooledGoalModel) and loaded.training["components"] == ["base", "reach_shape"]
    for e in by("s04")[:3]:
        goals = data.goals_of(e)
        np.testing.assert_allclose(loaded.predict_proba(e, goals), pool.predict_proba(e, goals), rtol=0, atol=1e-10)


def test_a_pooled_model_file_is_checked_field_by_field(pooled) -> None:
    good = pooled.to_dict()
    assert isinstance(model_from_dict(validate_model(good)), PooledGoalModel)

    def broken(change) -> dict:
        d = {**good, "base": dict(good["base"]), "pool": dict(good["pool"]), "reach_shape": dict(good["reach_shape"])}
        change(d)
        return d

    with pytest.raises(ModelFileError, match="base.kind"):
        validate_model(broken(lambda d: d["base"].update(kind="pooled")))
    with pytest.raises(ModelFileError, match="base.M"):
        validate_model(broken(lambda d: d["base"].update(M=[[1.0]])))
    with pytest.raises(ModelFileError, match="reach_shape: missing"):
        validate_model(broken(lambda d: d.pop("reach_shape")))
    for change, message in ((lambda d: d["pool"].update(log_weights=[0.0, 1.0]), "pool.log_weights"),
                            (lambda d: d["pool"].update(knots=[0.0, 0.5]), "pool.knots"),
                            (lambda d: d["reach_shape"].update(theta=[0.0] * 3), "reach_shape.theta"),
                            (lambda d: d["reach_shape"].update(up=[0.0, 0.0, 2.0]), "reach_shape.up"),
                            (lambda d: d["reach_shape"].update(temperature="hot"), "reach_shape.temperature"),
                            (lambda d: d["reach_shape"].update(duration_range=[1.0, 1e-9]), "reach_shape.duration_range")):
        with pytest.raises(ModelFileError, match=message):
            model_from_dict(validate_model(broken(change)))


def test_a_pool_on_a_medirl_base_is_served_as_offline_with_the_person_s_rest(small_medirl) -> None:
    """A MEDIRL base anchors its detour on the person: the pool hands the person's rest to it
    offline (``rest=``), and served, one subject's posterior carries it across reaches, so the
    served rows equal ``predict_proba`` with the running rests."""
    import dataclasses

    from intentd.daemon.model.predictor import person_rest_kwargs

    dataset, goal_set, grid = small_medirl
    pooled = PooledGoalModel(grid, SHAPE, log_weights=(0.2, -0.5, -0.1, 0.3))
    assert pooled.anchor == "person"
    episodes = [dataclasses.replace(e, subject="same") for e in dataset.episodes[:3]]
    rests = person_rest_kwargs(pooled, episodes)
    for rows, e, rest in zip(_served_rows(served_model(pooled), episodes, goal_set), episodes, rests):
        np.testing.assert_allclose(rows, pooled.predict_proba(e, goal_set, **rest), rtol=0, atol=1e-9)


def test_the_evaluation_scores_a_pool_s_forecast_as_served(pooled, data) -> None:
    """``intentd eval`` scores a pooled model's forecast as the daemon serves it: the base's paths
    (and spread) weighted by the pooled posterior at the cut."""
    from intentd.tools.forecast_eval import forecaster_of, make_queries, model_prediction

    assert forecaster_of(pooled) is pooled.base
    e = data.episodes[0]
    base = pooled.base
    query = make_queries(data, [e], [0.5], float(base.dt), base.smoothing, 10)[0]
    prediction = model_prediction(pooled, query, 10)
    np.testing.assert_allclose(prediction.weights, pooled.predict_proba(query.cut, query.goalset)[-1], atol=1e-12)
    alone = model_prediction(base, query, 10)
    np.testing.assert_allclose(prediction.means, alone.means, atol=1e-12)
    assert np.abs(np.log(prediction.weights) - np.log(alone.weights)).max() > 1e-3  # the pool weighted them


def test_a_pool_serves_the_spread_calibrated_for_its_own_weights(pooled, data, tmp_path) -> None:
    """A spread calibration fitted with the pool's weights travels in its model file and is what
    the daemon serves: the base's forecast covariances scaled by the bin of the pooled posterior's
    progress; the evaluation reports it as the served spread."""
    from intentd.daemon.model.spread import reach_progress
    from intentd.tools.forecast_eval import fit_model_spread, served_spread

    spread = fit_model_spread(pooled, data, data.episodes[4:10])
    with_spread = PooledGoalModel(pooled.base, pooled.shape, pooled.knots, pooled.log_weights, spread=spread)
    path = tmp_path / "pooled-spread.json"
    write_model_file(path, with_spread.to_dict())
    loaded = load_model(path)
    np.testing.assert_array_equal(loaded.spread.scale, spread.scale)
    assert served_spread(loaded) is loaded.spread and served_spread(pooled) is pooled.base.spread
    served = served_model(loaded)
    e = data.episodes[0]
    goals = data.goals_of(e)
    posterior, track = served.new_posterior(goals.positions), served.new_track()
    for t, p in zip(e.t[: len(e.t) // 2], e.hand[: len(e.t) // 2]):
        posterior.observe(t, p)
        for _, state in track.push(t, p):
            posterior.update(state)
    forecast = posterior.forecast(8, with_cov=True)
    progress = reach_progress(posterior.steps, forecast.steps_to_go, posterior.probabilities)
    np.testing.assert_allclose(served.forecast_spread(posterior, forecast),
                               spread.for_forecast(forecast.cov, progress), rtol=1e-12)
    # not the base's (this base carries none: its raw covariance would be served)
    assert pooled.base.spread is None
    assert not np.allclose(served.forecast_spread(posterior, forecast), forecast.cov)
