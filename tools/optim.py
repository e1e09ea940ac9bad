"""Optimisers shared by the training loops (inverse LQR and the grid models)."""
from __future__ import annotations

import numpy as np


class Adam:
    """Adam ascent (Kingma & Ba 2015) on a list of arrays; deterministic."""

    def __init__(self, params: list[np.ndarray], lr: float, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8):
        self.lr, self.b1, self.b2, self.eps = lr, b1, b2, eps
        self.m = [np.zeros_like(p) for p in params]
        self.v = [np.zeros_like(p) for p in params]
        self.t = 0

    def step(self, params: list[np.ndarray], grads: list[np.ndarray]) -> list[np.ndarray]:
        """One ascent step: ``p + lr m_hat / (sqrt(v_hat) + eps)`` for each array."""
        self.t += 1
        out = []
        for i, (p, g) in enumerate(zip(params, grads)):
            self.m[i] = self.b1 * self.m[i] + (1 - self.b1) * g
            self.v[i] = self.b2 * self.v[i] + (1 - self.b2) * g * g
            mh = self.m[i] / (1 - self.b1 ** self.t)
            vh = self.v[i] / (1 - self.b2 ** self.t)
            out.append(p + self.lr * mh / (np.sqrt(vh) + self.eps))
        return out
