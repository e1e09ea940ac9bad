"""The forecast spread's calibration as the daemon serves it (``daemon.model.spread``): fitted at
training on held-out people, stored in the model file, applied to every served covariance."""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from intentd.daemon.config import parse_config
from intentd.daemon.inbox import HAND, InboxItem
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.spread import SpreadCalibration, calibrated, reach_progress
from intentd.daemon.runtime import Runtime
from intentd.protocol import messages as m
from intentd.tools.train import split_for_training, with_forecast_spread
from tests.test_runtime import Collect, hand


@pytest.fixture(scope="module")
def calibrated_model(small_inverse_lqr):
    data, model = small_inverse_lqr
    train, valid = split_for_training(data, "subject")
    return data, with_forecast_spread(model, data, train, valid, progress=False)


def test_training_fits_a_spread_that_widens_the_early_forecast(calibrated_model):
    data, model = calibrated_model
    spread = model.spread
    assert spread.scale.shape[1] == 30 and np.all(spread.scale > 0)  # 1 s of 1/30 s steps
    assert model.training["forecast_spread"]["how"] == "fitted on held-out people"
    assert spread.fit == "coverage" and spread.level == 0.9  # the 90% region's coverage, not likelihood
    assert model.training["forecast_spread"]["fit"] == "coverage"
    assert len(spread.edges) >= 3 and spread.edges[0] == -math.inf and spread.edges[-1] == math.inf
    # what the calibration is for: early in a reach the raw spread is far too narrow
    assert spread.scale[0].mean() > spread.scale[-1].mean()


def test_the_model_file_keeps_the_spread_and_refuses_a_bad_one(calibrated_model):
    _, model = calibrated_model
    back = InverseLQRPredictor.from_dict(model.to_dict())
    np.testing.assert_array_equal(back.spread.scale, model.spread.scale)
    np.testing.assert_array_equal(back.spread.edges, model.spread.edges)
    assert (back.spread.fit, back.spread.level) == ("coverage", 0.9)
    bad = model.to_dict()
    bad["forecast_spread"] = {**bad["forecast_spread"], "scale": [[-1.0]]}
    with pytest.raises(ValueError, match="forecast_spread"):
        InverseLQRPredictor.from_dict(bad)
    assert "forecast_spread" not in InverseLQRPredictor.from_dict({**model.to_dict(), "forecast_spread": None}).to_dict()
    for key, value in (("fit", "quantile"), ("level", 1.5)):
        bad["forecast_spread"] = {**model.to_dict()["forecast_spread"], key: value}
        with pytest.raises(ValueError, match=f"forecast_spread.{key}"):
            InverseLQRPredictor.from_dict(bad)


def test_a_model_file_from_before_the_coverage_fit_loads_and_serves_the_same(calibrated_model):
    """A ``forecast_spread`` with only edges and scales (likelihood-fitted, as files written before
    the coverage fit, the shipped one among them) loads as such and calibrates exactly as before."""
    from intentd.daemon.model.loader import default_model_path

    _, model = calibrated_model
    old = model.to_dict()
    old["forecast_spread"] = {k: old["forecast_spread"][k] for k in ("progress_edges", "scale")}
    back = InverseLQRPredictor.from_dict(old)
    assert (back.spread.fit, back.spread.level) == ("likelihood", None)
    cov = np.broadcast_to(np.diag([1e-4, 4e-4, 9e-4]), (2, 31, 3, 3)).copy()
    for progress in (0.1, 0.5, 0.95, math.nan):
        np.testing.assert_array_equal(back.spread.for_forecast(cov, progress), model.spread.for_forecast(cov, progress))
    shipped = json.loads(default_model_path().read_text())
    spread = SpreadCalibration.from_dict(shipped["forecast_spread"])
    assert spread.fit == shipped["forecast_spread"].get("fit", "likelihood")
    np.testing.assert_array_equal(spread.scale, np.asarray(shipped["forecast_spread"]["scale"]))


def test_the_daemon_serves_the_calibrated_covariance(calibrated_model):
    """Every served covariance is the model's own, calibrated by the bin of the reach progress of
    the posterior that made it, exactly as the offline forecast evaluation computes it."""
    data, model = calibrated_model
    goals = data.goal_sets[next(iter(data.goal_sets))]
    cfg = parse_config({"daemon": {"default_goal_set": goals.name, "budget_ms": 10_000.0},
                        "posterior": {"forecast_covariance": True},
                        "goal_sets": {goals.name: {"ids": list(goals.ids), "positions": goals.positions.tolist()}}})
    out = Collect()
    rt = Runtime(cfg, model, out)
    episode = data.episodes[0]
    t = episode.t - episode.t[0] + 50.0
    offline = model.new_posterior(goals.positions)
    track = model.new_track()
    checked = 0
    for i in range(len(t)):
        rt.handle(InboxItem(HAND, "intentd/s/hand", hand(t[i], episode.hand[i], i, "start" if i == 0 else None),
                            time.perf_counter()))
        offline.observe(t[i], episode.hand[i])
        for _, x in track.push(t[i], episode.hand[i]):
            offline.update(x)
        answer = out.predictions[-1][1]
        if answer.forecast is None or offline.steps == 0:
            continue
        fc = offline.forecast(steps=cfg.posterior.forecast_steps, with_cov=True, weights=np.asarray(answer.prob))
        want = model.spread.for_forecast(fc.cov, reach_progress(offline.steps, fc.steps_to_go, offline.probabilities))
        np.testing.assert_allclose(answer.forecast.cov, 0.5 * (want + np.swapaxes(want, -1, -2)), rtol=1e-9, atol=1e-15)
        assert not np.allclose(answer.forecast.cov, fc.cov)  # calibrated, not the raw one
        checked += 1
    assert checked > 10


def test_calibrated_is_the_documented_formula():
    cov = np.broadcast_to(np.eye(3) * 4e-4, (2, 3, 3, 3)).copy()
    scale = np.array([1.0, 2.0, 3.0])
    got = calibrated(cov, scale)
    np.testing.assert_allclose(got[1, 2], 9.0 * (4e-4 + 1e-6) * np.eye(3))
    s = SpreadCalibration(np.array([-np.inf, 0.5, np.inf]), np.array([[1.0, 2.0], [3.0, 4.0]]))
    assert s.bin(0.2) == 0 and s.bin(0.7) == 1 and s.bin(float("nan")) == 1
    served = s.for_forecast(cov, 0.7)  # row 0 (the current position) takes step 1's scale
    np.testing.assert_allclose(served[0, :, 0, 0], np.array([9.0, 9.0, 16.0]) * (4e-4 + 1e-6))
