"""State rewards over features: linear (MaxEnt IRL) and Mitra's MLP (Maximum Entropy Deep IRL).

Both map a feature matrix ``X`` (N, d) to rewards ``r`` (N,) and back-propagate an upstream
gradient ``dL/dr`` (N,) into their parameters, the chain rule of Mitra eq. 4:
``dL/dw = (mu_D - E[mu]) dg(f, w)/dw``.

- :class:`LinearReward`: ``r = X theta + b`` (Gaurav eq. 6, ``R(s) = theta . phi(s)``; the bias
  is a constant feature, the per-step cost of a path).
- :class:`MLPReward`: ``r = g(f(s), w)``, a feed-forward network of ReLU hidden layers and one
  linear output (Mitra section 2.1: four hidden layers of 128 units).

The network is written in numpy with explicit back-propagation rather than with an autodiff
framework on purpose: the daemon evaluates it once per goal set (never per sample), so it needs
no accelerator, and keeping torch or jax out of its import set keeps the service small and quick
to start. The network is small (about 50k parameters), so numpy's BLAS is fast enough to train it.
Gradients are checked against finite differences in the tests.
"""
from __future__ import annotations

import numpy as np


def _matrix(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    """A finite float array of exactly ``shape`` from nested lists (never executes anything)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected nested lists of numbers of shape {list(shape)}") from None
    if arr.shape != shape:
        raise ValueError(f"{where}: expected shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: values must be finite")
    return arr


class LinearReward:
    """``r(s) = theta . phi(s) + b``."""

    kind = "linear"

    def __init__(self, n_features: int, theta: np.ndarray | None = None, bias: float = 0.0):
        self.n_features = int(n_features)
        self.params = [
            np.zeros(self.n_features) if theta is None else np.asarray(theta, dtype=float).reshape(self.n_features),
            np.array([float(bias)]),
        ]

    def forward(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta, b = self.params
        return X @ theta + b[0], X

    def backward(self, cache: np.ndarray, upstream: np.ndarray) -> list[np.ndarray]:
        X = cache
        return [X.T @ upstream, np.array([np.sum(upstream)])]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        return self.forward(X)[0]

    def to_dict(self) -> dict:
        return {"type": "linear", "n_features": self.n_features, "theta": self.params[0].tolist(),
                "bias": float(self.params[1][0])}

    @classmethod
    def from_dict(cls, d: dict) -> "LinearReward":
        n = d.get("n_features")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError("reward.n_features: expected a positive integer")
        theta = _matrix(d.get("theta"), (n,), "reward.theta")
        bias = _matrix(d.get("bias"), (), "reward.bias")
        return cls(n, theta, float(bias))


class MLPReward:
    """``r = W_L relu(... relu(W_1 x + b_1) ...) + b_L`` (Mitra section 2.1), He-initialised."""

    kind = "mlp"

    def __init__(self, n_features: int, hidden: tuple[int, ...] = (128, 128, 128, 128), seed: int = 0,
                 params: list[np.ndarray] | None = None):
        self.n_features = int(n_features)
        self.hidden = tuple(int(h) for h in hidden)
        sizes = (self.n_features, *self.hidden, 1)
        if params is not None:
            self.params = [np.asarray(p, dtype=float) for p in params]
            return
        rng = np.random.default_rng(seed)
        self.params = []
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            last = i == len(sizes) - 2
            scale = np.sqrt((1.0 if last else 2.0) / n_in)  # He for ReLU layers, Glorot-like output
            self.params.append(rng.normal(0.0, scale, (n_in, n_out)))
            self.params.append(np.zeros(n_out))

    def forward(self, X: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        acts = [np.asarray(X, dtype=float)]
        h = acts[0]
        n_layers = len(self.params) // 2
        for i in range(n_layers):
            z = h @ self.params[2 * i] + self.params[2 * i + 1]
            h = np.maximum(z, 0.0) if i < n_layers - 1 else z
            acts.append(h)
        return h[:, 0], acts

    def backward(self, cache: list[np.ndarray], upstream: np.ndarray) -> list[np.ndarray]:
        """Gradients of ``sum(upstream * r)`` for every parameter, layer by layer."""
        acts = cache
        n_layers = len(self.params) // 2
        grads: list[np.ndarray] = [np.empty(0)] * len(self.params)
        delta = np.asarray(upstream, dtype=float)[:, None]  # dL/dz of the output layer
        for i in reversed(range(n_layers)):
            h_in = acts[i]
            grads[2 * i] = (delta.T @ h_in).T  # this operand order avoids a slow threaded BLAS path
            grads[2 * i + 1] = delta.sum(axis=0)
            if i > 0:
                delta = (delta @ self.params[2 * i].T) * (acts[i] > 0.0)  # ReLU derivative
        return grads

    def __call__(self, X: np.ndarray) -> np.ndarray:
        return self.forward(X)[0]

    def to_dict(self) -> dict:
        return {
            "type": "mlp",
            "n_features": self.n_features,
            "hidden": list(self.hidden),
            "activation": "relu",
            "weights": [self.params[2 * i].tolist() for i in range(len(self.params) // 2)],
            "biases": [self.params[2 * i + 1].tolist() for i in range(len(self.params) // 2)],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "MLPReward":
        n = d.get("n_features")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError("reward.n_features: expected a positive integer")
        hidden = d.get("hidden")
        if not (isinstance(hidden, list) and all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden)):
            raise ValueError("reward.hidden: expected a list of positive integers")
        if d.get("activation", "relu") != "relu":
            raise ValueError(f"reward.activation: only 'relu' is supported, got {d.get('activation')!r}")
        weights, biases = d.get("weights"), d.get("biases")
        sizes = (n, *hidden, 1)
        if not (isinstance(weights, list) and isinstance(biases, list) and len(weights) == len(biases) == len(sizes) - 1):
            raise ValueError(f"reward.weights/biases: expected {len(sizes) - 1} layers each")
        params = []
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            params.append(_matrix(weights[i], (n_in, n_out), f"reward.weights[{i}]"))
            params.append(_matrix(biases[i], (n_out,), f"reward.biases[{i}]"))
        return cls(n, tuple(hidden), params=params)


def reward_from_dict(d: dict) -> LinearReward | MLPReward:
    if not isinstance(d, dict):
        raise ValueError("reward: expected an object")
    kind = d.get("type")
    if kind == "linear":
        return LinearReward.from_dict(d)
    if kind == "mlp":
        return MLPReward.from_dict(d)
    raise ValueError(f"reward.type: expected 'linear' or 'mlp', got {kind!r}")
