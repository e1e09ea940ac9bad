"""Mitra section 2.2 features on grid cells (daemon/model/mitra_features.py)."""
from __future__ import annotations

import numpy as np
import pytest

from intentd.daemon.model.grid import GridSpec
from intentd.daemon.model.mitra_features import (
    FEATURE_NAMES,
    FeatureScaler,
    cell_moments,
    desired_speed,
    fit_velocity_profile,
    kinematics,
    raw_features,
    speed_bin_moments,
)


def spec(n=10):
    return GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (n, n), (0.02 * n, 0.02 * n))


def test_kinematics_of_a_uniform_motion_and_of_a_parabola():
    t = np.linspace(0, 1, 31)
    uv = np.column_stack([0.3 * t, 0.4 * t])
    speed, acc2, jerk2 = kinematics(t, uv, bandwidth=0.0)
    assert np.allclose(speed, 0.5)
    assert np.allclose(acc2, 0.0, atol=1e-20) and np.allclose(jerk2, 0.0, atol=1e-20)
    uv = np.column_stack([0.5 * t**2, np.zeros_like(t)])  # constant acceleration 1 m/s^2
    speed, acc2, _ = kinematics(t, uv, bandwidth=0.0)
    assert np.allclose(speed[2:-2], t[2:-2], atol=1e-9)
    assert np.allclose(acc2[3:-3], 1.0, atol=1e-9)
    # smoothing removes tracker jitter from the speed
    rng = np.random.default_rng(0)
    noisy = np.column_stack([0.3 * t, 0.4 * t]) + rng.normal(0, 0.003, (31, 2))
    raw = kinematics(t, noisy, bandwidth=0.0)[0]
    smooth = kinematics(t, noisy, bandwidth=0.05)[0]
    assert np.std(smooth[5:-5] - 0.5) < 0.5 * np.std(raw[5:-5] - 0.5)


def test_speed_profile_fit_reports_table_one():
    rng = np.random.default_rng(1)
    distances, speeds = [], []
    for D in rng.uniform(0.4, 0.7, 12):
        X = np.linspace(D, 0, 25)
        distances.append(X)
        speeds.append(-3.0 * X**2 + 2.0 * X + 0.1 + rng.normal(0, 0.005, 25))  # a quadratic profile
    fit = fit_velocity_profile(distances, speeds)
    assert set(fit["table"]) == {"linear", "quadratic", "cubic"}
    quad = fit["table"]["quadratic"]
    assert np.allclose(fit["coef"], [-3.0, 2.0, 0.1], atol=0.05)
    assert quad["r2"] > 0.99 and quad["rmse_cm_s"] < 1.0
    assert fit["table"]["linear"]["r2"] < quad["r2"]
    assert fit["table"]["linear"]["rmse_cm_s"] > quad["rmse_cm_s"]
    assert quad["average_r2"] > 0.9 and quad["average_rmse_cm_s"] < 1.0
    assert fit["samples"] == 12 * 25
    assert np.all(desired_speed(fit["coef"], np.array([0.0, 5.0])) >= 0)  # floored extrapolation
    with pytest.raises(ValueError, match="at least"):
        fit_velocity_profile([np.ones(2)], [np.ones(2)])


def test_cell_moments_are_expectations_over_the_samples_in_each_cell():
    g = spec()
    states = np.array([5, 5, 5, 17, 17])
    speed = np.array([1.0, 2.0, 3.0, 0.5, 1.5])
    acc2 = np.array([4.0, 4.0, 4.0, 1.0, 3.0])
    jerk2 = np.array([9.0, 9.0, 9.0, 2.0, 2.0])
    m = cell_moments(g, states, speed, acc2, jerk2, smoothing=0.0, prior_count=1e-9)
    assert m.shape == (5, g.n_states)
    assert m[0, 5] == 3 and m[0, 17] == 2
    assert m[1, 5] == pytest.approx(2.0) and m[2, 5] == pytest.approx((1 + 4 + 9) / 3)
    assert m[3, 17] == pytest.approx(2.0) and m[4, 17] == pytest.approx(2.0)
    # a cell no sample visited takes the global mean
    assert m[1, 60] == pytest.approx(speed.mean())
    smoothed = cell_moments(g, states, speed, acc2, jerk2, smoothing=1.5)
    assert smoothed[0, 6] > 0  # kernel smoothing spreads counts to neighbours
    assert np.all(np.isfinite(smoothed))


def test_velocity_feature_equals_the_direct_expectation():
    """f_v(s) = -E[(v_des(X_G(s)) - v)^2] from the two stored moments (Mitra eq. 11)."""
    g = spec()
    rng = np.random.default_rng(2)
    states = rng.integers(0, g.n_states, 400)
    speed = rng.uniform(0, 1.2, 400)
    m = cell_moments(g, states, speed, speed * 0, speed * 0, smoothing=0.0, prior_count=1e-12)
    coef = np.array([-2.0, 1.5, 0.2])
    goals = np.array([[0.05, 0.17, 0.0], [0.15, 0.15, 0.0]])
    F = raw_features(g, m, coef, np.array([0.1, 0.01, 0.0]), goals, path_scale=0.1)
    assert F.shape == (2, g.n_states, len(FEATURE_NAMES))
    for gi in range(2):
        for s in np.unique(states)[:20]:
            X = np.linalg.norm(g.centres_uv()[s] - g.plane_coords(goals[gi:gi + 1])[0])
            direct = -np.mean((desired_speed(coef, np.array([X]))[0] - speed[states == s]) ** 2)
            assert F[gi, s, 1] == pytest.approx(direct, rel=1e-9, abs=1e-12)


def test_distance_feature_is_one_on_the_straight_path_and_falls_off_it():
    g = spec(20)
    start, goal = np.array([0.01, 0.01, 0.0]), np.array([0.39, 0.39, 0.0])
    m = cell_moments(g, np.array([0]), np.ones(1), np.ones(1), np.ones(1))
    F = raw_features(g, m, np.array([0.0, 0.0, 1.0]), start, goal[None], path_scale=0.1)[0, :, 0]
    diagonal = np.arange(20) * 20 + np.arange(20)
    assert np.allclose(F[diagonal], 1.0)
    corner = 19  # cell (19, 0), centre (0.39, 0.01): a detour of 0.38 + 0.38 - 0.38 sqrt(2)
    assert F[corner] == pytest.approx(np.exp(-(0.76 - 0.38 * np.sqrt(2)) / 0.1))
    assert F[corner] < F[corner + 20 * 5 - 5]  # nearer the diagonal scores higher
    assert np.all(F <= 1.0) and np.all(F > 0)


def test_scaler_maps_the_training_range_to_the_unit_interval():
    rng = np.random.default_rng(3)
    F = rng.normal(size=(3, 50, 4)) * [1, 10, 100, 0.1]
    scaler = FeatureScaler.fit(F)
    Z = scaler.transform(F)
    assert np.allclose(Z.reshape(-1, 4).min(0), 0) and np.allclose(Z.reshape(-1, 4).max(0), 1)
    assert np.all(scaler.transform(F * 10) <= 1) and np.all(scaler.transform(F * 10) >= 0)
    flat = FeatureScaler(np.zeros(4), np.zeros(4)).transform(np.ones((2, 4)))  # constant feature
    assert np.all(np.isfinite(flat))


def test_speed_binned_states_carry_their_own_speed_in_the_velocity_feature():
    g = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (6, 6), (0.12, 0.12), "mitra5", (0.2, 0.6))
    speeds = np.array([0.1, 0.15, 0.3, 0.5, 0.9, 1.1])
    bm = speed_bin_moments(g, speeds)
    assert np.allclose(bm[0], [0.125, 0.4, 1.0])
    assert np.allclose(bm[1], [(0.01 + 0.0225) / 2, (0.09 + 0.25) / 2, (0.81 + 1.21) / 2])
    m = cell_moments(g, np.zeros(6, int), speeds, speeds, speeds)
    coef = np.array([-2.0, 1.5, 0.2])
    goals = np.array([[0.03, 0.11, 0.0]])
    F = raw_features(g, m, coef, np.array([0.06, 0.01, 0.0]), goals, 0.1, bm)
    assert F.shape == (1, 3 * 36, 4)
    C = g.n_cells
    X = np.linalg.norm(g.centres_uv() - g.plane_coords(goals)[0], axis=1)
    vd = desired_speed(coef, X)
    for b in range(3):
        inside = speeds[g.speed_bins(speeds) == b]
        expect = -np.mean((vd[:, None] - inside[None, :]) ** 2, axis=1)
        assert np.allclose(F[0, b * C:(b + 1) * C, 1], expect)
        assert np.array_equal(F[0, b * C:(b + 1) * C, [0, 2, 3]], F[0, :C, [0, 2, 3]])  # cell features tile
    with pytest.raises(ValueError, match="bin moments"):
        raw_features(g, m, coef, np.zeros(3), goals, 0.1)
    empty = speed_bin_moments(g, np.array([0.1]))  # bins nobody reached fall back to the edges
    assert np.allclose(empty[0], [0.1, 0.4, 0.6])


def test_the_speed_emission_with_a_lapse_is_the_mixture_and_bounds_a_step_cost():
    """``(1 - e) N(v; v_des, sd) + e / R`` in log space (lapse e): equal to the mixture computed
    directly, never below ``log(e / R)`` however far a speed is from the profile, and without a
    lapse the normal's log-density up to the constant every goal shares."""
    from math import log, pi

    from intentd.daemon.model.mitra_features import SPEED_RATIO_RANGE, speed_log_density

    knots, mean, sd = np.array([0.0, 0.5, 1.0]), np.array([0.2, 1.5, 1.0]), np.array([0.05, 0.2, 0.1])
    xi = np.array([0.0, 0.25, 0.7, 1.0, 1.3])
    ratio = np.array([0.2, 3.0, 0.1, 1.05, 9.0])
    m, s = np.interp(xi, knots, mean), np.interp(xi, knots, sd)
    normal = np.exp(-((ratio - m) ** 2) / (2 * s * s)) / (s * np.sqrt(2 * pi))
    for lapse in (0.01, 0.2):
        got = speed_log_density(knots, mean, sd, xi, ratio, lapse)
        assert np.allclose(got, np.log((1 - lapse) * normal + lapse / SPEED_RATIO_RANGE), rtol=1e-12, atol=1e-12)
        assert np.all(got >= log(lapse / SPEED_RATIO_RANGE) - 1e-12)
    plain = speed_log_density(knots, mean, sd, xi, ratio)
    assert np.allclose(plain - 0.5 * log(2 * pi), -((ratio - m) ** 2) / (2 * s * s) - np.log(s * np.sqrt(2 * pi)) + 0.0)
    assert plain.min() < -100  # unbounded without a lapse: the step cost the lapse caps
