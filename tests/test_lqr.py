"""Soft Riccati recursion and policy against their definitions (inverse-LQR reference)."""
import numpy as np
import pytest
import scipy.linalg

from conftest import random_psd
from intentd.daemon.model.lqr import (
    InverseLQR, check_parameters, dynamics, goal_states, log_policy, soft_riccati, stationary_policy, value,
)

DT = 1 / 30


def test_dynamics_integrate_position_velocity_acceleration():
    A, B = dynamics(DT)
    x = np.array([1, 2, 3, 0.1, 0.2, 0.3, 5, 6, 7, 1.0])
    u = np.array([0.4, 0.0, -0.3])
    y = A @ x + B @ u
    np.testing.assert_allclose(y[:3], x[:3] + DT * u)
    np.testing.assert_allclose(y[3:6], u)
    np.testing.assert_allclose(y[6:9], (u - x[3:6]) / DT)
    assert y[9] == 1.0
    # a goal state is a fixed point, so goal-relative coordinates obey the same dynamics
    xg = goal_states(np.array([[0.3, 0.9, 0.1]]))[0]
    np.testing.assert_allclose(A @ xg, xg)


def test_policy_is_soft_bellman_consistent(rng):
    """log pi_k(u|z) = Q_k(z,u) - V_k(z) with Q_k = -w^T M w + V_{k-1}(Az + Bu) (the definitions)."""
    A, B = dynamics(DT)
    M, Mf = random_psd(rng, 13), random_psd(rng, 10, 3.0)
    cache = soft_riccati(A, B, M, Mf, 8)
    for k in (1, 2, 5, 8):
        for _ in range(5):
            z = rng.normal(size=10)
            z[9] = 1.0
            u = rng.normal(size=3)
            w = np.concatenate([u, z])
            Q = -w @ M @ w + value(cache, k - 1, A @ z + B @ u)
            assert log_policy(cache, k, z, u) == pytest.approx(Q - value(cache, k, z), rel=1e-10, abs=1e-8)


def test_policy_is_a_normalised_gaussian(rng):
    A, B = dynamics(DT)
    cache = soft_riccati(A, B, random_psd(rng, 13), random_psd(rng, 10), 4)
    k = 3
    Sigma = np.linalg.inv(2 * cache.Huu[k])
    z = rng.normal(size=10)
    mean = -cache.K[k] @ z
    # density at the mean equals the Gaussian peak (2 pi)^(-m/2) det(Sigma)^(-1/2)
    peak = -0.5 * np.linalg.slogdet(2 * np.pi * Sigma)[1]
    assert log_policy(cache, k, z, mean) == pytest.approx(peak, rel=1e-12)
    # normalisation: importance sampling from a wider Gaussian proposal integrates pi to one
    q_cov = 4.0 * Sigma
    u = rng.multivariate_normal(mean, q_cov, size=200_000)
    d = u - mean
    log_q = -0.5 * np.einsum("ni,ij,nj->n", d, np.linalg.inv(q_cov), d) - 0.5 * np.linalg.slogdet(2 * np.pi * q_cov)[1]
    ratio = np.exp(log_policy(cache, np.full(len(u), k), np.broadcast_to(z, (len(u), 10)), u) - log_q)
    assert ratio.mean() == pytest.approx(1.0, abs=0.02)


def test_riccati_invariants(rng):
    A, B = dynamics(DT)
    cache = soft_riccati(A, B, random_psd(rng, 13), random_psd(rng, 10), 60)
    for k in range(61):
        assert np.linalg.eigvalsh(cache.P[k])[0] > -1e-9 * np.abs(cache.P[k]).max()
    assert np.all(np.linalg.eigvalsh(cache.Huu[1:])[:, 0] > 0)
    np.testing.assert_allclose(cache.Acl[5], A - B @ cache.K[5])


def test_stationary_policy_solves_the_dare_and_is_the_limit(rng):
    A, B = dynamics(DT)
    M = random_psd(rng, 13)
    M[:, 12] = 0.0  # no cost through the constant slot: then the finite-horizon gains converge
    M[12, :] = 0.0
    M[12, 12] = 1.0
    st = stationary_policy(A, B, M)
    A9, B9 = A[:9, :9], B[:9]
    P = scipy.linalg.solve_discrete_are(A9, B9, M[3:12, 3:12], M[:3, :3], s=M[:3, 3:12].T)
    np.testing.assert_allclose(st.P[:9, :9], P, rtol=1e-9, atol=1e-9)
    # DARE residual
    S = M[:3, 3:12].T
    R = M[:3, :3]
    G = A9.T @ P @ B9 + S
    resid = A9.T @ P @ A9 - G @ np.linalg.solve(R + B9.T @ P @ B9, G.T) + M[3:12, 3:12] - P
    assert np.abs(resid).max() < 1e-8 * np.abs(P).max()
    cache = soft_riccati(A, B, M, np.zeros((10, 10)), 3000)
    np.testing.assert_allclose(cache.K[3000][:, :9], st.K[:, :9], rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("bad, message", [
    ("asym", "symmetric"), ("indef", "positive semi-definite"), ("action", "action block"), ("nan", "non-finite"),
])
def test_check_parameters_rejects(rng, bad, message):
    M, Mf = random_psd(rng, 13), random_psd(rng, 10)
    if bad == "asym":
        M[0, 1] += 1.0
    elif bad == "indef":
        M[5, 5] = -50.0
    elif bad == "action":
        M[:3, :] = 0.0
        M[:, :3] = 0.0
    elif bad == "nan":
        Mf[2, 2] = np.nan
    with pytest.raises(ValueError, match=message):
        check_parameters(M, Mf)


def test_cache_grows_on_demand(rng):
    lqr = InverseLQR(random_psd(rng, 13), random_psd(rng, 10), DT, k_max=10)
    small = lqr.cache().P.copy()
    big = lqr.cache(50)
    assert big.k_max >= 50
    np.testing.assert_allclose(big.P[:11], small)
