import numpy as np
import pytest


def random_psd(rng, n, scale=1.0, ridge=0.2):
    L = rng.normal(size=(n, n))
    return scale * (L @ L.T / n + ridge * np.eye(n))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
