"""Likelihood forms, expected features and both gradients against finite differences
(Gaurav eq. 8, 12, Lemma 3.1, Theorem 3.2)."""
import numpy as np
import pytest

from conftest import random_psd
from intentd.daemon.estimation import states_from_positions
from intentd.daemon.model.likelihood import (
    ReachBatch, accumulate_expected_features, batch_logliks, expected_features, goal_objective,
    loglik_policy_product, loglik_value_difference, terms_gradient, trajectory_objective,
)
from intentd.daemon.model.lqr import dynamics, goal_states, soft_riccati

DT = 1 / 30
GOALS = np.array([[0.3, 0.5, 0.0], [-0.2, 0.45, 0.05], [0.05, 0.6, -0.1]])


def reach(rng, T, goal, noise=0.004):
    s = np.linspace(0, 1, T)[:, None]
    mj = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    start = np.array([0.0, 0.0, 0.05])
    return states_from_positions(start + mj * (goal - start) + rng.normal(scale=noise, size=(T, 3)), DT)


def well_posed(rng):
    return random_psd(rng, 13, 0.5), random_psd(rng, 10, 2.0)


@pytest.fixture
def setup(rng):
    M, Mf = well_posed(rng)
    trajs = [reach(rng, T, GOALS[g]) for T, g in ((9, 0), (12, 1), (7, 2), (10, 0))]
    return M, Mf, trajs


def test_value_difference_equals_policy_product(setup):
    M, Mf, trajs = setup
    A, B = dynamics(DT)
    cache = soft_riccati(A, B, M, Mf, 20)
    for X in trajs:
        T = len(X)
        for n in (2, T // 2, T):
            for g in GOALS:
                a = loglik_policy_product(cache, X, g, T, n)
                b = loglik_value_difference(cache, M, X, g, T, n)
                assert a == pytest.approx(b, rel=1e-10, abs=1e-8)


def test_one_pass_expected_features_equal_the_reference(rng, setup):
    M, Mf, _ = setup
    A, B = dynamics(DT)
    cache = soft_riccati(A, B, M, Mf, 15)
    k = np.array([15, 3, 0, 7, 7, 1])
    z = rng.normal(size=(6, 10))
    z[:, 9] = 1
    w = rng.normal(size=6)
    E, Ef = accumulate_expected_features(cache, k, z, w)
    E_ref = np.zeros((13, 13))
    Ef_ref = np.zeros((10, 10))
    for ki, zi, wi in zip(k, z, w):
        e, ef = expected_features(cache, zi, ki)
        E_ref += wi * e
        Ef_ref += wi * ef
    np.testing.assert_allclose(E, E_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(Ef, Ef_ref, rtol=1e-10, atol=1e-10)


def test_expected_features_match_monte_carlo(rng, setup):
    """E[sum w w^T] from z at time-to-go k equals the average over trajectories sampled from pi."""
    M, Mf, _ = setup
    A, B = dynamics(DT)
    cache = soft_riccati(A, B, M, Mf, 6)
    z0 = np.array([0.2, -0.1, 0.05, 0.3, 0.0, -0.2, 1.0, 0.5, 0.0, 1.0])
    E, Ef = expected_features(cache, z0, 6)
    N = 100_000
    z = np.broadcast_to(z0, (N, 10)).copy()
    acc = np.zeros((13, 13))
    for k in range(6, 0, -1):
        L = np.linalg.cholesky(cache.Su[k])
        u = -z @ cache.K[k].T + rng.normal(size=(N, 3)) @ L.T
        w = np.concatenate([u, z], axis=1)
        acc += w.T @ w / N
        z = z @ A.T + u @ B.T
    scale = np.abs(E).max()
    assert np.abs(acc - E).max() < 0.02 * scale
    assert np.abs(z.T @ z / N - Ef).max() < 0.02 * np.abs(Ef).max()


def _fd_check(f, grad, X, rng, n_pairs=25, eps=1e-5):
    """Compare grad (entry by entry) with central differences over symmetric pairs."""
    n = X.shape[0]
    pairs = [(i, i) for i in range(n)] + [tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(n_pairs)]
    scale = np.abs(grad).max()
    worst = 0.0
    for i, j in pairs:
        D = np.zeros_like(X)
        D[i, j] = eps
        D[j, i] = eps
        fd = (f(X + D) - f(X - D)) / (2 * eps)
        analytic = grad[i, j] * (1 if i == j else 2)
        worst = max(worst, abs(fd - analytic) / max(abs(analytic), 1e-3 * scale))
    return worst


def _batch(trajs):
    return ReachBatch.build(trajs, [GOALS] * len(trajs), [0, 1, 2, 0])


@pytest.mark.parametrize("partial", [False, True])
def test_trajectory_loglik_gradient_finite_differences(rng, setup, partial):
    M, Mf, trajs = setup
    A, B = dynamics(DT)
    batch = _batch(trajs)
    ep = np.arange(batch.n_episodes)
    goals = GOALS[batch.true_goal]
    n = batch.length // 2 + 1 if partial else batch.length

    def ll(Mx, Mfx):
        cache = soft_riccati(A, B, Mx, Mfx, 20)
        return float(np.sum(batch_logliks(cache, Mx, batch, ep, n, goals, batch.length)[0]))

    cache = soft_riccati(A, B, M, Mf, 20)
    _, parts = batch_logliks(cache, M, batch, ep, n, goals, batch.length)
    dM, dMf = terms_gradient(cache, batch, parts, np.ones(len(ep)))
    assert _fd_check(lambda X: ll(X, Mf), dM, M, rng) <= 1e-4
    assert _fd_check(lambda X: ll(M, X), dMf, Mf, rng) <= 1e-4


def test_trajectory_objective_is_eq8(rng, setup):
    """Full trajectories: gradient = expected minus observed features (Gaurav eq. 8)."""
    M, Mf, trajs = setup
    A, B = dynamics(DT)
    batch = _batch(trajs)
    cache = soft_riccati(A, B, M, Mf, 20)
    _, dM, dMf = trajectory_objective(cache, M, batch)
    ref = np.zeros((13, 13))
    ref_f = np.zeros((10, 10))
    for e, X in enumerate(trajs):
        g = GOALS[batch.true_goal[e]]
        z = X - goal_states(g)[0]
        w = np.concatenate([X[1:, 3:6], z[:-1]], axis=1)
        E, Ef = expected_features(cache, z[0], len(X) - 1)
        ref += (E - w.T @ w) / len(trajs)
        ref_f += (Ef - np.outer(z[-1], z[-1])) / len(trajs)
    np.testing.assert_allclose(dM, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(dMf, ref_f, rtol=1e-9, atol=1e-9)


def test_goal_loglik_gradient_finite_differences(rng, setup):
    M, Mf, trajs = setup
    A, B = dynamics(DT)
    batch = _batch(trajs)
    fractions = (0.3, 0.6, 1.0)

    def J(Mx, Mfx):
        cache = soft_riccati(A, B, Mx, Mfx, 20)
        return goal_objective(cache, Mx, batch, fractions, with_grad=False)[0]

    cache = soft_riccati(A, B, M, Mf, 20)
    val, dM, dMf, post = goal_objective(cache, M, batch, fractions)
    np.testing.assert_allclose(post.sum(axis=-1), 1.0)
    assert val < 0
    assert _fd_check(lambda X: J(X, Mf), dM, M, rng) <= 1e-4
    assert _fd_check(lambda X: J(M, X), dMf, Mf, rng) <= 1e-4


def test_goal_posterior_in_objective_is_bayes(setup):
    """The objective's posterior equals normalised exp(log-likelihoods) computed one by one."""
    M, Mf, trajs = setup
    A, B = dynamics(DT)
    batch = _batch(trajs)
    cache = soft_riccati(A, B, M, Mf, 20)
    _, _, _, post = goal_objective(cache, M, batch, (0.5,), with_grad=False)
    for e, X in enumerate(trajs):
        n = int(np.floor(0.5 * (len(X) - 1) + 1e-9)) + 1
        ll = np.array([loglik_value_difference(cache, M, X, g, len(X), n) for g in GOALS])
        p = np.exp(ll - ll.max())
        np.testing.assert_allclose(post[e, 0], p / p.sum(), rtol=1e-9, atol=1e-12)


def test_goal_loglik_over_horizon_hypotheses_gradient(rng, setup):
    """Goal likelihood marginalised over horizon hypotheses: FD gradient, and equal to the
    known-horizon objective when the only hypothesis is each episode's own length."""
    from intentd.daemon.model.likelihood import goal_objective_hypotheses

    M, Mf, trajs = setup
    A, B = dynamics(DT)
    batch = _batch(trajs)
    fractions = (0.3, 0.6, 1.0)
    lengths = np.array([7, 9, 11, 14])
    log_h = np.log(rng.dirichlet(np.ones(4), size=(batch.n_episodes, 3)))

    def J(Mx, Mfx):
        cache = soft_riccati(A, B, Mx, Mfx, 20)
        return goal_objective_hypotheses(cache, Mx, batch, fractions, lengths, log_h, with_grad=False)[0]

    cache = soft_riccati(A, B, M, Mf, 20)
    val, dM, dMf, post = goal_objective_hypotheses(cache, M, batch, fractions, lengths, log_h)
    np.testing.assert_allclose(post.sum(axis=-1), 1.0)
    assert _fd_check(lambda X: J(X, Mf), dM, M, rng) <= 1e-4
    assert _fd_check(lambda X: J(M, X), dMf, Mf, rng) <= 1e-4
    # one hypothesis equal to the length: the known-horizon objective
    single = ReachBatch.build(trajs[:1], [GOALS], [0])
    v1, dM1, _, _ = goal_objective_hypotheses(cache, M, single, fractions, np.array([len(trajs[0])]),
                                              np.zeros((1, 3, 1)))
    v2, dM2, _, _ = goal_objective(cache, M, single, fractions)
    assert v1 == pytest.approx(v2, rel=1e-10)
    np.testing.assert_allclose(dM1, dM2, rtol=1e-8, atol=1e-10)


def test_prefixes_longer_than_every_hypothesis_carry_no_evidence(rng, setup):
    from intentd.daemon.model.likelihood import goal_objective_hypotheses

    M, Mf, trajs = setup  # lengths 9, 12, 7, 10
    A, B = dynamics(DT)
    cache = soft_riccati(A, B, M, Mf, 20)
    batch = _batch(trajs)
    lengths = np.array([6, 8])  # shorter than some full reaches
    log_h = np.zeros((4, 3, 2)) - np.log(2)
    val, dM, dMf, post = goal_objective_hypotheses(cache, M, batch, (0.5, 1.0), lengths, log_h)
    assert np.isfinite(val) and np.all(np.isfinite(dM)) and np.all(np.isfinite(dMf))
    # the same value as scoring only the covered (episode, fraction) pairs
    covered = batch.observed_counts((0.5, 1.0)) <= 8
    logp = np.log(post[np.arange(4), :, batch.true_goal])
    assert val == pytest.approx(logp[covered].mean(), rel=1e-12)
