"""Linear and MLP rewards with explicit back-propagation (daemon/model/reward.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from intentd.daemon.model.reward import LinearReward, MLPReward, reward_from_dict


def numeric_gradients(reward, X, upstream, eps=1e-6):
    """d sum(upstream * r) / d parameter, entry by entry, by central differences."""
    out = []
    for p in reward.params:
        g = np.zeros_like(p)
        for idx in np.ndindex(p.shape):
            old = p[idx]
            p[idx] = old + eps
            fp = float(upstream @ reward(X))
            p[idx] = old - eps
            fm = float(upstream @ reward(X))
            p[idx] = old
            g[idx] = (fp - fm) / (2 * eps)
        out.append(g)
    return out


def test_linear_reward_value_and_gradient():
    rng = np.random.default_rng(0)
    reward = LinearReward(4, theta=rng.normal(size=4), bias=-0.5)
    X = rng.uniform(size=(30, 4))
    assert np.allclose(reward(X), X @ reward.params[0] - 0.5)
    up = rng.normal(size=30)
    r, cache = reward.forward(X)
    for a, n in zip(reward.backward(cache, up), numeric_gradients(reward, X, up)):
        assert np.allclose(a, n, atol=1e-7)


def test_mlp_reward_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    reward = MLPReward(4, hidden=(7, 6, 5), seed=3)
    for p in reward.params[1::2]:  # non-zero biases so every ReLU regime is exercised
        p += rng.normal(0, 0.3, p.shape)
    X = rng.uniform(size=(25, 4))
    up = rng.normal(size=25)
    r, cache = reward.forward(X)
    analytic = reward.backward(cache, up)
    numeric = numeric_gradients(reward, X, up)
    for a, n in zip(analytic, numeric):
        assert a.shape == n.shape
        assert np.allclose(a, n, atol=1e-6, rtol=1e-5)
    assert sum(float(np.abs(a).sum()) for a in analytic) > 1e-2


def test_mlp_default_is_mitras_four_by_128_relu_network():
    reward = MLPReward(4)
    shapes = [p.shape for p in reward.params]
    assert shapes == [(4, 128), (128,), (128, 128), (128,), (128, 128), (128,), (128, 128), (128,), (128, 1), (1,)]
    X = np.random.default_rng(0).uniform(size=(10, 4))
    r, acts = reward.forward(X)
    assert r.shape == (10,)
    assert all(np.all(h >= 0) for h in acts[1:-1])  # ReLU hidden layers
    assert np.array_equal(MLPReward(4, seed=5).params[0], MLPReward(4, seed=5).params[0])
    assert not np.array_equal(MLPReward(4, seed=5).params[0], MLPReward(4, seed=6).params[0])


@pytest.mark.parametrize("reward", [LinearReward(4, theta=[1.0, -2.0, 0.5, 0.0], bias=0.25), MLPReward(4, (5, 3), seed=2)])
def test_round_trip_through_json(reward):
    d = json.loads(json.dumps(reward.to_dict()))
    back = reward_from_dict(d)
    X = np.random.default_rng(0).uniform(size=(8, 4))
    assert np.array_equal(back(X), reward(X))
    assert back.to_dict() == reward.to_dict()


def test_bad_reward_dicts_are_explained():
    good = MLPReward(4, (5, 3), seed=2).to_dict()
    with pytest.raises(ValueError, match=r"reward.type"):
        reward_from_dict({**good, "type": "pickle"})
    with pytest.raises(ValueError, match=r"reward.weights\[1\]: expected shape \[5, 3\]"):
        reward_from_dict({**good, "weights": [good["weights"][0], [[1.0]], good["weights"][2]]})
    bad = json.loads(json.dumps(good))
    bad["biases"][0][0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        reward_from_dict(bad)
    with pytest.raises(ValueError, match="reward.theta"):
        reward_from_dict({"type": "linear", "n_features": 4, "theta": "__import__('os')", "bias": 0.0})
    with pytest.raises(ValueError, match="activation"):
        reward_from_dict({**good, "activation": "tanh"})
