"""A grid or MEDIRL model's forecast spread (``daemon.model.spread`` over ``grid_predictor.walk_progress``):
fitted at training on reaches forecast by a model that never trained on them (the validation
people's, else the cross-fitted folds'), stored in the model file, applied to every covariance
the daemon serves."""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from intentd.daemon.model.cues import DEFAULT_ARRIVAL
from intentd.daemon.model.grid_predictor import GridGoalModel, ServedGridModel, walk_progress
from intentd.daemon.model.served import served_model
from intentd.daemon.model.spread import SpreadCalibration
from intentd.tools.train_grid import (
    GridOptions,
    cross_fitted_models,
    fit_grid_model,
    fit_grid_spread,
    split_for_training,
)
from tests.test_runtime import feed, forecasting_runtime

synth = pytest.importorskip("intentd.tools.synth", reason="needs the synthetic data generator")

# a fixed grid and action set: one training per fold, no validation sweep
SMALL = dict(resolution=(12, 12), extent=None, actions="mitra5", hidden=(8, 8), steps_trajectory=8, steps_goal=8,
             validate_every=4, progress=False)


@pytest.fixture(scope="module")
def dataset():
    return synth.synthesise("handover", 32, 4, 3)


@pytest.fixture(scope="module")
def trained(dataset):
    train, valid = split_for_training(dataset)
    return fit_grid_model(dataset, "medirl", train, valid, GridOptions(**SMALL)), train + valid


def test_training_fits_a_coverage_spread_on_cross_fitted_forecasts(trained):
    model, episodes = trained
    spread, report = model.spread, model.training["forecast_spread"]
    assert spread is not None and (spread.fit, spread.level) == ("coverage", 0.9)
    assert spread.scale.shape[1] == 30 and np.all(spread.scale > 0)  # 1 s of the served 1/30 s steps
    assert report["queries"] > 0 and "cross-fitted model (folds of people)" in report["how"]
    # what it is for: the soft walk's own doubt is far narrower than people's deviations
    assert np.median(spread.scale) > 2.0


def test_each_fold_is_forecast_by_the_model_that_did_not_train_on_it(dataset, trained):
    """Swapping the folds' models (each then forecasts reaches it trained on) changes the fit:
    the pairing of a fold with its own held-out model is what the spread is fitted on."""
    model, episodes = trained
    episodes = list({id(e): e for e in episodes}.values())
    opts = GridOptions(**SMALL)
    fitted = cross_fitted_models(model, dataset, episodes, opts)
    assert len(fitted) == 2
    for fold, fold_model in fitted:  # no fold's model saw any of that fold's reaches
        counts = fold_model.training["episodes"]
        assert counts["train"] + counts["train_left_out"] == len(episodes) - len(fold) and counts["valid"] == 0
    own = [(fold_model, [episodes[i] for i in fold]) for fold, fold_model in fitted]
    spread, report = fit_grid_spread(dataset, own, opts)
    np.testing.assert_array_equal(spread.scale, model.spread.scale)  # what training stored
    swapped = [(own[1][0], own[0][1]), (own[0][0], own[1][1])]
    in_sample, _ = fit_grid_spread(dataset, swapped, opts)
    assert not np.allclose(in_sample.scale, spread.scale)


def test_a_validation_person_is_forecast_by_the_model_that_never_saw_them(dataset):
    """With a validation person the model did not train on, the spread is fitted on that
    person's reaches, forecast by the served model itself (no cross-fitting needed for it)."""
    train = [e for e in dataset.episodes if e.subject != "s04" and e.split != "test"]
    person = [e for e in dataset.episodes if e.subject == "s04"]
    opts = GridOptions(**SMALL)
    model = fit_grid_model(dataset, "medirl", train, person, opts)
    assert "validation people's" in model.training["forecast_spread"]["how"]
    # the recipe serves the arrival, in the kept pool or over the evidence alone
    assert model.cues is not None and model.cues.arrival == DEFAULT_ARRIVAL
    again, _ = fit_grid_spread(dataset, [(model, person)], opts)
    np.testing.assert_array_equal(again.scale, model.spread.scale)


def test_the_spread_can_be_turned_off_and_is_fitted_without_cues(dataset):
    train, valid = split_for_training(dataset)
    off = fit_grid_model(dataset, "medirl", train, valid, GridOptions(**SMALL, forecast_spread=False))
    assert off.spread is None and off.training["forecast_spread"] == {"how": "off"}
    assert "forecast_spread" not in off.to_dict()
    no_cues = fit_grid_model(dataset, "medirl", train, valid, GridOptions(**SMALL, cues=False))
    assert no_cues.cues is None and no_cues.spread is not None  # its own cross-fitting, for the spread alone
    assert fit_grid_spread(dataset, [], GridOptions(**SMALL)) == (
        None, {"how": "not fitted: too few reaches to cross-fit"})
    # the command line's --no-forecast-spread reaches a grid training too (the default: on)
    import argparse

    from intentd.tools.train import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--data", "d", "--out", "m.json", "--kind", "medirl"]
    assert GridOptions.from_args(parser.parse_args(base)).forecast_spread is True
    assert GridOptions.from_args(parser.parse_args(base + ["--no-forecast-spread"])).forecast_spread is False


def test_the_model_file_keeps_the_spread_and_refuses_a_bad_one(trained):
    model, _ = trained
    back = GridGoalModel.from_dict(model.to_dict())
    np.testing.assert_array_equal(back.spread.scale, model.spread.scale)
    np.testing.assert_array_equal(back.spread.edges, model.spread.edges)
    assert back.to_dict()["forecast_spread"] == model.to_dict()["forecast_spread"]
    older = {k: v for k, v in model.to_dict().items() if k != "forecast_spread"}
    assert GridGoalModel.from_dict(older).spread is None  # a file from before: the walk's own spread
    bad = model.to_dict()
    bad["forecast_spread"] = {**bad["forecast_spread"], "scale": [[-1.0]]}
    with pytest.raises(ValueError, match="model file: forecast_spread"):
        GridGoalModel.from_dict(bad)


def test_walk_progress_is_the_share_of_the_horizon_used():
    assert walk_progress(0, 40) == 0.0 and walk_progress(10, 40) == 0.25 and walk_progress(90, 40) == 1.0
    assert walk_progress(3, 0) == 1.0


def test_the_daemon_serves_the_calibrated_covariance(small_medirl):
    """Every covariance the runtime serves for a grid model with a spread is the walk's own,
    calibrated by the bin of the walk's progress, exactly as the offline forecast evaluation
    computes it; without a spread, the walk's own."""
    dataset, goal_set, grid = small_medirl
    steps = 30
    spread = SpreadCalibration(np.array([-math.inf, 0.2, math.inf]),
                               np.stack([np.linspace(2.0, 6.0, steps), np.linspace(1.5, 3.0, steps)]), "coverage", 0.9)
    calibrated = GridGoalModel.from_dict({**grid.to_dict(), "forecast_spread": spread.to_dict()})
    rt, out = forecasting_runtime(served_model(calibrated), goal_set)
    cfg = rt.cfg
    episode = dataclasses.replace(dataset.episodes[1], t=dataset.episodes[1].t - dataset.episodes[1].t[0] + 100.0)
    feed(rt, "g", episode.t, episode.hand)
    answers = [p for _, p in out.predictions if p.state == "reaching"]
    offline = ServedGridModel(grid).new_posterior(goal_set.positions)
    bins = set()
    for i, answer in enumerate(answers):
        offline.update((episode.t[i], tuple(episode.hand[i])))
        if offline.steps == 0:
            continue
        fc = offline.forecast(cfg.posterior.forecast_steps, with_cov=True, weights=np.asarray(answer.prob))
        progress = walk_progress(offline.steps, grid.horizon)
        want = spread.for_forecast(fc.cov, progress)
        np.testing.assert_allclose(answer.forecast.cov, 0.5 * (want + np.swapaxes(want, -1, -2)), rtol=1e-9, atol=1e-15)
        assert not np.allclose(answer.forecast.cov, fc.cov)  # calibrated, not the walk's own
        bins.add(spread.bin(progress))
    assert bins == {0, 1}  # both progress bins were served
    assert rt.errors.get("internal-error", 0) == 0
    raw = ServedGridModel(grid)
    post = raw.new_posterior(goal_set.positions)
    for i in range(len(episode.t) // 2):
        post.update((episode.t[i], tuple(episode.hand[i])))
    fc = post.forecast(steps, with_cov=True)
    assert raw.forecast_spread(post, fc) is fc.cov
    assert raw.forecast_spread(post, dataclasses.replace(fc, cov=None)) is None


def test_the_handover_plans_on_a_grid_models_served_spread(small_medirl):
    """The robot's in-process predictions from a MEDIRL model are the daemon's: the posterior of
    ``predict_proba`` at every sample, the forecast at the served step, and, for the spread rule,
    the covariances calibrated by the spread its model file carries; ``intentd demo`` takes that
    spread as it is and simulates both takeover rules with it."""
    from intentd.sim_bridge.handover import HandoverConfig, predictions_from_model
    from intentd.tools.demo import ROBOT_RATE_HZ, simulated_takeovers, spread_calibration

    dataset, goal_set, grid = small_medirl
    spread = SpreadCalibration(np.array([-math.inf, math.inf]), np.full((1, 30), 4.0), "coverage", 0.9)
    calibrated = GridGoalModel.from_dict({**grid.to_dict(), "forecast_spread": spread.to_dict()})
    fn, description = spread_calibration(calibrated, dataset, [])
    assert description["source"] == "the model file" and description["scale"] == spread.to_dict()["scale"]
    assert spread_calibration(grid, dataset, []) == (None, None)  # no spread in the file: none to plan on
    episode = dataset.episodes[1]
    source = predictions_from_model(calibrated, goal_set.ids, goal_set.positions, spread=fn)
    want = calibrated.predict_proba(episode, goal_set)
    offline = ServedGridModel(calibrated).new_posterior(goal_set.positions)
    made = 0
    for i, (t, p) in enumerate(zip(episode.t, episode.hand)):
        prediction = source(i, t, p)
        offline.update((float(t), p))
        if prediction is None:
            continue
        np.testing.assert_allclose(prediction.probabilities, want[i], atol=1e-12, rtol=0)
        assert prediction.dt == pytest.approx(ServedGridModel.FORECAST_STEP_S)
        fc = offline.forecast(45, with_cov=True)
        np.testing.assert_allclose(prediction.cov, spread.for_forecast(fc.cov, walk_progress(offline.steps, grid.horizon)),
                                   rtol=1e-12, atol=0)
        made += 1
    assert made > 10
    (row,) = simulated_takeovers([episode], dataset, HandoverConfig(), ROBOT_RATE_HZ, calibrated, spread=fn)
    assert {"simulated_takeover_s", "spread_takeover_s", "spread_correct_delivery"} <= set(row)
