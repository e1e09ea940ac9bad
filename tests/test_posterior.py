"""Incremental goal posterior: Bayes over goals and horizon hypotheses, priors, forecast."""
import numpy as np
import pytest

from conftest import random_psd
from intentd.daemon.estimation import states_from_positions
from intentd.daemon.model.likelihood import loglik_value_difference
from intentd.daemon.model.lqr import InverseLQR, goal_states
from intentd.daemon.model.posterior import Evidence, GoalPosterior, Horizon, Prior

DT = 1 / 30
GOALS = np.array([[0.3, 0.5, 0.0], [-0.2, 0.45, 0.05], [0.05, 0.6, -0.1], [0.0, 0.9, 0.0]])


@pytest.fixture
def lqr(rng):
    return InverseLQR(random_psd(rng, 13, 0.5), random_psd(rng, 10, 2.0), DT, k_max=40)


def reach(rng, T, goal):
    s = np.linspace(0, 1, T)[:, None]
    mj = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    return states_from_positions(mj * goal + rng.normal(scale=0.003, size=(T, 3)), DT)


def softmax(x):
    p = np.exp(x - x.max())
    return p / p.sum()


def test_known_horizon_equals_batch_value_difference(rng, lqr):
    X = reach(rng, 14, GOALS[1])
    post = GoalPosterior(lqr, GOALS, Horizon("known"), length=len(X))
    cache = lqr.cache()
    for n in range(1, len(X) + 1):
        p = post.update(X[n - 1])
        np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-12)
        if n == 1:
            np.testing.assert_allclose(p, 0.25)
            continue
        ll = np.array([loglik_value_difference(cache, lqr.M, X, g, len(X), n) for g in GOALS])
        np.testing.assert_allclose(post.log_likelihood, ll, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(p, softmax(ll), rtol=1e-9, atol=1e-12)


def test_hypotheses_marginalise_and_die_under_the_hold_rule(rng, lqr):
    X = reach(rng, 12, GOALS[0])
    lengths = (6, 10, 12, 20)
    log_h = np.log(np.array([0.1, 0.3, 0.4, 0.2]))
    post = GoalPosterior(lqr, GOALS, Horizon("hypotheses", lengths, tuple(log_h)), evidence=Evidence(tail="hold"))
    cache = lqr.cache()
    for n in range(1, len(X) + 1):
        post.update(X[n - 1])
    terms = []
    for T, lh in zip(lengths, log_h):
        if T < len(X):
            continue  # the reach outlasted this hypothesis
        terms.append(lh + np.array([loglik_value_difference(cache, lqr.M, X, g, T, len(X)) for g in GOALS]))
    ref = np.logaddexp.reduce(np.array(terms), axis=0)
    np.testing.assert_allclose(post.log_likelihood, ref, rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(post.probabilities, softmax(ref), rtol=1e-9)


def test_exhausted_hypotheses_hold_the_evidence_under_the_hold_rule(rng, lqr):
    X = reach(rng, 10, GOALS[0])
    post = GoalPosterior(lqr, GOALS, Horizon("hypotheses", (4, 5), (np.log(0.5), np.log(0.5))),
                         evidence=Evidence(tail="hold"))
    for x in X[:5]:
        post.update(x)
    held = post.probabilities.copy()
    for x in X[5:]:
        post.update(x)
    assert post.exhausted
    np.testing.assert_allclose(post.probabilities, held)


def stationary_terms(lqr, X, g, start):
    """Sum of log pi_inf(u_tau | z_tau) over transitions tau >= start (DARE policy)."""
    st = lqr.stationary
    z = X - goal_states(g)[0]
    total = 0.0
    for tau in range(start, len(X) - 1):
        r = X[tau + 1, 3:6] + st.K @ z[tau]
        total += -r @ st.Huu @ r + 0.5 * st.logdet_Huu - 1.5 * np.log(np.pi)
    return total


def test_hypotheses_past_their_length_go_on_with_the_stationary_policy(rng, lqr):
    """The default tail: a hypothesis of T states scores its T - 1 transitions with the
    finite-horizon policy and every later one with the DARE policy; none dies, also after the
    longest has ended (here 12 states against hypotheses of 4, 6 and 20)."""
    X = reach(rng, 12, GOALS[0])
    lengths, log_h = (4, 6, 20), np.log(np.array([0.3, 0.3, 0.4]))
    post = GoalPosterior(lqr, GOALS, Horizon("hypotheses", lengths, tuple(log_h)))
    short = GoalPosterior(lqr, GOALS, Horizon("hypotheses", (4, 5), (np.log(0.5), np.log(0.5))))
    for x in X:
        post.update(x), short.update(x)
    assert short.exhausted and not post.exhausted
    cache = lqr.cache()

    def term(T, g):
        if T >= len(X):
            return loglik_value_difference(cache, lqr.M, X, g, T, len(X))
        return loglik_value_difference(cache, lqr.M, X[:T], g, T, T) + stationary_terms(lqr, X, g, T - 1)

    for p, Ls, lh in ((post, lengths, log_h), (short, (4, 5), np.log([0.5, 0.5]))):
        ref = np.logaddexp.reduce(np.array([[lhk + term(T, g) for g in GOALS] for T, lhk in zip(Ls, lh)]), axis=0)
        np.testing.assert_allclose(p.log_likelihood, ref, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(p.probabilities, softmax(ref), rtol=1e-9)


def test_temperature_is_a_power_on_every_likelihood_term(rng, lqr):
    X = reach(rng, 12, GOALS[0])
    lengths, log_h = (6, 10, 12, 20), np.log(np.array([0.1, 0.3, 0.4, 0.2]))
    exact = GoalPosterior(lqr, GOALS, Horizon("hypotheses", lengths, tuple(log_h)))
    tempered = GoalPosterior(lqr, GOALS, Horizon("hypotheses", lengths, tuple(log_h)),
                             evidence=Evidence(temperature=0.3))
    for x in X:
        exact.update(x), tempered.update(x)
    cache = lqr.cache()
    terms = [lh + 0.3 * np.array([loglik_value_difference(cache, lqr.M, X, g, T, len(X)) for g in GOALS])
             for T, lh in zip(lengths, log_h) if T >= len(X)]
    ref = np.logaddexp.reduce(np.array(terms), axis=0)
    np.testing.assert_allclose(tempered.log_likelihood, ref, rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(tempered.probabilities, softmax(ref), rtol=1e-9)
    # tempering can only soften: the top goal is less certain than under the exact posterior
    assert tempered.probabilities.max() < exact.probabilities.max()
    with pytest.raises(ValueError):
        Evidence(temperature=0.0)
    with pytest.raises(ValueError):
        Evidence(temperature=1.5)


def test_log_probabilities_stay_finite_where_probabilities_underflow(rng, lqr):
    """Far-apart goals drive some posteriors below the smallest double; the log posterior is the
    exact log-sum-exp normalised evidence, finite and consistent with the probabilities."""
    goals = np.array([[0.3, 0.5, 0.0], [30.0, -40.0, 10.0]])
    X = reach(rng, 12, goals[0])
    post = GoalPosterior(lqr, goals, Horizon("known"), length=len(X))
    with np.errstate(divide="raise", invalid="raise"):  # no log(0) inside
        for x in X:
            post.update(x)
        logp = post.log_probabilities
    assert np.all(np.isfinite(logp)) and logp[1] < -745  # exp() of it is 0.0 in doubles
    assert post.probabilities[1] == 0.0 and post.probabilities[0] == 1.0
    ll = post.log_likelihood
    np.testing.assert_allclose(logp, ll - np.logaddexp.reduce(ll), rtol=1e-12)


def test_stationary_mode_uses_the_dare_gain(rng, lqr):
    X = reach(rng, 9, GOALS[2])
    post = GoalPosterior(lqr, GOALS, Horizon("stationary"))
    for x in X:
        post.update(x)
    st = lqr.stationary
    ref = np.zeros(len(GOALS))
    for gi, g in enumerate(GOALS):
        z = X - goal_states(g)[0]
        for tau in range(len(X) - 1):
            r = X[tau + 1, 3:6] + st.K @ z[tau]
            ref[gi] += -r @ st.Huu @ r + 0.5 * st.logdet_Huu - 1.5 * np.log(np.pi)
    np.testing.assert_allclose(post.log_likelihood, ref, rtol=1e-11)


def test_priors_and_floor(rng, lqr):
    X = reach(rng, 10, GOALS[0])
    base = GoalPosterior(lqr, GOALS, Horizon("known"), length=10)
    dist = GoalPosterior(lqr, GOALS, Horizon("known"), Prior("distance", beta=4.0), length=10)
    floored = GoalPosterior(lqr, GOALS, Horizon("known"), Prior("uniform", floor=0.2), length=10)
    for x in X[:6]:
        base.update(x), dist.update(x), floored.update(x)
    d = np.linalg.norm(GOALS - X[5, :3], axis=1)
    np.testing.assert_allclose(dist.probabilities, softmax(base.log_likelihood - 4.0 * d), rtol=1e-9)
    np.testing.assert_allclose(floored.probabilities, 0.8 * base.probabilities + 0.05, rtol=1e-12)
    assert floored.probabilities.min() >= 0.05 - 1e-15
    ext = np.array([0.7, 0.1, 0.1, 0.1])
    base.set_prior(ext)
    np.testing.assert_allclose(base.probabilities, softmax(base.log_likelihood + np.log(ext)), rtol=1e-9)
    base.set_prior(None)
    np.testing.assert_allclose(base.probabilities, softmax(base.log_likelihood), rtol=1e-9)
    with pytest.raises(ValueError):
        base.set_prior(np.array([1.0, -1.0, 0.0, 0.0]))


def test_goal_set_change_reuses_the_cache(rng, lqr):
    post = GoalPosterior(lqr, GOALS, Horizon("known"), length=8)
    cache_before = lqr.cache()
    post.reset(GOALS[:2], length=8)
    assert lqr.cache() is cache_before
    assert post.update(np.r_[np.zeros(9), 1.0]).shape == (2,)


def test_forecast_mean_converges_to_the_goal(rng):
    M = random_psd(rng, 13, 0.5)
    Mf = np.zeros((10, 10))
    Mf[:3, :3] = 1e5 * np.eye(3)  # a stiff final cost: the mean path must end at the goal
    Mf[3:9, 3:9] = 1e2 * np.eye(6)
    lqr = InverseLQR(M, Mf, DT, k_max=40)
    X = reach(rng, 25, GOALS[3])
    post = GoalPosterior(lqr, GOALS, Horizon("known"), length=30)
    for x in X[:10]:
        post.update(x)
    fc = post.forecast(steps=25, with_cov=True)
    assert fc.means.shape == (4, 26, 3) and fc.mixture.shape == (26, 3)
    np.testing.assert_allclose(fc.means[:, 0], np.broadcast_to(X[9, :3], (4, 3)))
    np.testing.assert_array_equal(fc.steps_to_go, 20)
    np.testing.assert_allclose(fc.means[:, -1], GOALS, atol=5e-3)  # from 0.3-0.9 m away
    np.testing.assert_allclose(fc.mixture, np.einsum("g,gsi->si", post.probabilities, fc.means))
    # covariance grows from zero and stays symmetric PSD
    assert np.all(fc.cov[:, 0] == 0)
    assert np.all(np.linalg.eigvalsh(fc.cov[:, 5]) >= -1e-12)


@pytest.mark.parametrize("mode", ["known", "hypotheses", "stationary", "durations"])
def test_forecast_tables_equal_the_step_by_step_recursion(rng, lqr, mode):
    """The tabulated forecast equals z <- Acl_k z, S <- Acl S Acl^T + B Su B^T stepped by hand,
    with one time-to-go for every goal and ("durations": a per-goal duration prior) with several."""
    X = reach(rng, 16, GOALS[1])
    lengths, log_prior = (12, 18, 25), tuple(np.log([0.3, 0.4, 0.3]))
    horizon = {"known": Horizon("known"), "stationary": Horizon("stationary"),
               "hypotheses": Horizon("hypotheses", lengths, log_prior),
               "durations": Horizon("hypotheses", lengths, log_prior, duration_model=(3.2, 0.8, 0.05))}[mode]
    post = GoalPosterior(lqr, GOALS, horizon, length=20 if mode == "known" else None)
    for x in X[:7]:
        post.update(x)
    fc = post.forecast(steps=15, with_cov=True)
    assert (len(set(fc.steps_to_go.tolist())) > 1) == (mode == "durations")  # both ways of the product
    B = lqr.B
    for gi, g in enumerate(GOALS):
        z = X[6] - goal_states(g)[0]
        S = np.zeros((10, 10))
        for j in range(1, 16):
            if mode == "stationary":
                Acl = lqr.A - B @ lqr.stationary.K
                BSB = B @ np.linalg.inv(2 * lqr.stationary.Huu) @ B.T
            else:
                k = fc.steps_to_go[gi] - (j - 1)
                if k < 1:
                    np.testing.assert_allclose(fc.means[gi, j], fc.means[gi, j - 1])
                    continue
                c = lqr.cache()
                Acl, BSB = c.Acl[k], B @ c.Su[k] @ B.T
            z = Acl @ z
            S = Acl @ S @ Acl.T + BSB
            np.testing.assert_allclose(fc.means[gi, j], z[:3] + g, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(fc.cov[gi, j], S[:3, :3], rtol=1e-9, atol=1e-14)


def test_log_prior_is_what_reading_applies(rng, lqr):
    X = reach(rng, 8, GOALS[0])
    post = GoalPosterior(lqr, GOALS, Horizon("known"), Prior("distance", beta=3.0), length=8)
    for x in X[:5]:
        post.update(x)
    post.set_prior(np.array([0.4, 0.3, 0.2, 0.1]))
    np.testing.assert_allclose(post.probabilities, softmax(post.log_likelihood + post.log_prior), rtol=1e-9)
