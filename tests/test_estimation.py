"""Resampling, smoothing and states from positions."""
import numpy as np
import pytest

from intentd.daemon.estimation import HandTrack, Smoothing, states_from_positions, track_episode

DT = 1 / 30


def test_grid_samples_without_smoothing_give_the_reference_states(rng):
    p = np.cumsum(rng.normal(scale=0.01, size=(20, 3)), axis=0)
    t = 5.0 + DT * np.arange(20)
    times, X, due = track_episode(t, p, DT, Smoothing(filter="none"))
    np.testing.assert_allclose(times, t, atol=1e-12)
    np.testing.assert_allclose(X, states_from_positions(p, DT), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(due, np.arange(1, 21))
    # first state starts from rest, second has a = v / dt
    assert np.all(X[0, 3:9] == 0)
    np.testing.assert_allclose(X[1, 6:9], X[1, 3:6] / DT)


def test_resampling_interpolates_jittered_and_dropped_samples(rng):
    t_true = np.arange(0, 1.0, 1 / 30)
    t = t_true + rng.uniform(-0.002, 0.002, len(t_true))
    t[0] = 0.0
    keep = np.ones(len(t), bool)
    keep[[5, 6, 17]] = False  # dropped samples
    line = lambda tt: np.stack([tt, 2 * tt, -tt], axis=1)  # noqa: E731 (linear motion: interpolation exact)
    times, X, due = track_episode(t[keep], line(t[keep]), DT, Smoothing(filter="none"))
    np.testing.assert_allclose(times, DT * np.arange(len(times)), atol=1e-12)
    np.testing.assert_allclose(X[:, :3], line(times), atol=1e-12)
    assert times[-1] <= t[keep][-1] < times[-1] + DT
    assert due[-1] == len(times) and np.all(np.diff(due) >= 0)


def test_streaming_equals_batch_in_any_chunking(rng):
    t = np.cumsum(rng.uniform(0.02, 0.045, 40))
    p = np.cumsum(rng.normal(scale=0.01, size=(40, 3)), axis=0)
    _, X, _ = track_episode(t, p, DT)
    track = HandTrack(DT)
    out = []
    for ti, pi in zip(t, p):
        out += [x for _, x in track.push(ti, pi)]
    np.testing.assert_array_equal(np.array(out), X)
    with pytest.raises(ValueError):
        track.push(t[-1], p[-1])  # not after the previous sample


def test_one_euro_removes_jitter_at_rest_and_follows_motion(rng):
    n = 90
    t = DT * np.arange(n)
    rest = np.zeros((n, 3)) + rng.normal(scale=0.003, size=(n, 3))
    _, X, _ = track_episode(t, rest, DT)
    assert X[30:, :3].std() < 0.6 * rest[30:].std()
    # a 1 m/s ramp is followed with small lag
    ramp = np.stack([t, 0 * t, 0 * t], axis=1)
    _, Y, _ = track_episode(t, ramp, DT)
    assert abs(Y[-1, 0] - ramp[-1, 0]) < 0.03
    assert Y[-1, 3] == pytest.approx(1.0, abs=0.05)


def test_smoothing_settings_validate():
    with pytest.raises(ValueError):
        Smoothing(filter="kalman")
    with pytest.raises(ValueError):
        Smoothing.from_dict({"min_cutoff": 1.0})
    assert Smoothing.from_dict(Smoothing().to_dict()) == Smoothing()
