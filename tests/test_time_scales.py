"""Within-reach time-scale hypotheses: the scaled model, the joint posterior over (scale, length),
the model file, and what they buy at the end of a quick person's reach."""
import numpy as np
import pytest

from intentd.daemon.estimation import states_from_positions
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.loader import load_model
from intentd.daemon.model.lqr import dynamics, goal_states, log_policy, soft_riccati, time_scale_state_weights
from intentd.daemon.model.posterior import MAX_TIME_SCALES, Evidence, GoalPosterior, Horizon, log_sum_exp
from test_posterior import DT, GOALS, lqr, reach  # noqa: F401 (lqr is a fixture)


@pytest.mark.parametrize("s", [0.5, 0.8, 1.7])
def test_time_scaled_policy_is_the_training_policy_on_the_training_clock(lqr, rng, s):
    """The derivation of ``InverseLQR.time_scaled``: the scaled model on the person's grid is the
    training cost (per unit of time) on the dynamics of period dt / s, read in training units
    ``z_tr = D_s z``, ``u_tr = s u``; the densities differ by the Jacobian ``|du_tr / du| = s^3``."""
    scaled = lqr.time_scaled(s)
    A, B = dynamics(DT / s)
    ref = soft_riccati(A, B, lqr.M / s, lqr.Mf, 20)
    c = scaled.cache(20)
    D = time_scale_state_weights(s)
    z = rng.normal(size=(20, 10))
    z[:, 9] = 1.0
    u = rng.normal(size=(20, 3))
    k = rng.integers(1, 21, size=20)
    mine = log_policy(c, k, z, u)
    theirs = log_policy(ref, k, z * D, s * u) + 3 * np.log(s)
    np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-9)
    assert lqr.time_scaled(1.0) is lqr and lqr.time_scaled(s) is scaled  # kept, not rebuilt


def test_time_scaled_rejects_a_non_positive_scale(lqr):
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="time scale"):
            lqr.time_scaled(bad)


def brute_force(lqr, horizon, X, goals, tau=1.0):
    """log sum_{s,h} P(s) P(h | g, s) prod_t pi_{s, T_h-1-t}(u_t | z_t)^tau per goal, from scratch
    (the hypotheses outlasted by the reach continue with their scale's DARE policy)."""
    n = len(X)
    d = np.linalg.norm(goals - X[0, :3], axis=1)
    rows = []
    for j, s in enumerate(horizon.time_scales):
        m = lqr.time_scaled(s)
        c = m.cache(max(horizon.lengths))
        st = m.stationary
        lp = horizon.goal_log_prior(d, s) if horizon.duration_model else np.repeat(
            np.asarray(horizon.log_prior)[:, None], len(goals), axis=1)
        for h, T in enumerate(horizon.lengths):
            ll = np.zeros(len(goals))
            for gi, g in enumerate(goals):
                z = X - goal_states(g)[0]
                for t in range(n - 1):
                    k = T - 1 - t
                    if k >= 1:
                        ll[gi] += log_policy(c, np.array(k), z[t], X[t + 1, 3:6])
                    else:
                        r = X[t + 1, 3:6] + st.K @ z[t]
                        ll[gi] += -r @ st.Huu @ r + 0.5 * st.logdet_Huu - 1.5 * np.log(np.pi)
            rows.append(horizon.time_scale_log_prior[j] + lp[h] + tau * ll)
    return log_sum_exp(np.array(rows), axis=0)


@pytest.mark.parametrize("durations", [False, True])
def test_posterior_over_scale_and_length_equals_the_brute_force_marginal(lqr, rng, durations):
    lengths = (6, 9, 14)
    log_h = tuple(np.log([0.3, 0.5, 0.2]))
    horizon = Horizon("hypotheses", lengths, log_h, duration_model=(2.2, 0.4, 0.3) if durations else None)
    horizon = horizon.with_time_scales(3, 2.0)
    assert horizon.time_scales == (0.5, 1.0, 2.0)
    X = reach(rng, 17, GOALS[1])  # outlasts every length: the tails are in the sum too
    post = GoalPosterior(lqr, GOALS, horizon, evidence=Evidence(temperature=0.7))
    for n in range(1, len(X) + 1):
        post.update(X[n - 1])
        if n in (2, 8, 17):
            ll = brute_force(lqr, horizon, X[:n], GOALS, tau=0.7)
            np.testing.assert_allclose(post.log_likelihood, ll, rtol=1e-9, atol=1e-8)
            np.testing.assert_allclose(post.log_probabilities, ll - log_sum_exp(ll), atol=1e-9)
    assert post.time_scale_probabilities().shape == (3,)
    assert abs(post.time_scale_probabilities().sum() - 1) < 1e-12


def test_one_time_scale_is_the_model_as_trained_exactly(lqr, rng):
    """(1,) is the default, and the scale 1 inside a set is the unscaled model itself."""
    lengths, log_h = (6, 9, 14), tuple(np.log([0.3, 0.5, 0.2]))
    plain = GoalPosterior(lqr, GOALS, Horizon("hypotheses", lengths, log_h))
    only_one = GoalPosterior(lqr, GOALS, Horizon("hypotheses", lengths, log_h).with_time_scales(1, 2.0))
    X = reach(rng, 12, GOALS[0])
    for x in X:
        np.testing.assert_array_equal(plain.update(x), only_one.update(x))
    scaled = Horizon("hypotheses", lengths, log_h).with_time_scales(5, 2.0)
    assert scaled.time_scales[2] == 1.0 and scaled.time_scales[0] == pytest.approx(0.5)
    np.testing.assert_allclose(np.exp(scaled.time_scale_log_prior).sum(), 1.0)


def test_stationary_mode_marginalises_the_scales_too(lqr, rng):
    horizon = Horizon("stationary").with_time_scales(3, 2.0)
    post = GoalPosterior(lqr, GOALS, horizon)
    X = reach(rng, 10, GOALS[2])
    for x in X:
        post.update(x)
    rows = []
    for j, s in enumerate(horizon.time_scales):
        st = lqr.time_scaled(s).stationary
        ll = np.zeros(len(GOALS))
        for gi, g in enumerate(GOALS):
            z = X - goal_states(g)[0]
            r = X[1:, 3:6] + z[:-1] @ st.K.T
            ll[gi] = np.sum(-np.einsum("ti,ij,tj->t", r, st.Huu, r) + 0.5 * st.logdet_Huu - 1.5 * np.log(np.pi))
        rows.append(horizon.time_scale_log_prior[j] + ll)
    np.testing.assert_allclose(post.log_likelihood, log_sum_exp(np.array(rows), axis=0), rtol=1e-9)


def test_forecast_follows_the_scale_of_each_goals_best_hypothesis(lqr, rng):
    horizon = Horizon("hypotheses", (6, 9, 14), tuple(np.log([0.3, 0.5, 0.2]))).with_time_scales(3, 2.0)
    post = GoalPosterior(lqr, GOALS, horizon)
    X = reach(rng, 8, GOALS[0])
    for x in X:
        post.update(x)
    fc = post.forecast(steps=10, with_cov=True)
    assert fc.means.shape == (4, 11, 3) and fc.cov.shape == (4, 11, 3, 3)
    best = post._best_scale()
    for g in range(4):  # each goal's path is its own scale's model's path, as if that scale alone
        j = best[g]
        alone = Horizon("hypotheses", (6, 9, 14), tuple(np.log([0.3, 0.5, 0.2])))
        one = GoalPosterior(lqr.time_scaled(horizon.time_scales[j]), GOALS, alone)
        for x in X:
            one.update(x)
        togo = post.steps_to_go()[g]
        # past its hypothesis' time a path follows its scale's DARE policy (the stationary tail)
        table = (one.lqr.forecast_tables(10, stationary=True).position[0] if togo == 0 else
                 one.lqr.forecast_tables(10, k_max=max(int(togo), 1)).position[togo])
        z = X[-1].copy()
        z[:3] -= GOALS[g]
        np.testing.assert_allclose(fc.means[g], table @ z + GOALS[g], atol=1e-12)


def test_horizon_file_round_trip_and_bad_time_scales():
    h = Horizon("hypotheses", (6, 9, 14), (-1.0, -0.5, -2.0), duration_model=(2.0, 0.5, 0.3)).with_time_scales(3, 2.0)
    d = h.to_dict()
    assert d["time_scales"]["factors"] == [0.5, 1.0, 2.0]
    assert Horizon.from_dict(d) == h
    plain = Horizon("hypotheses", (6, 9, 14), (-1.0, -0.5, -2.0))
    assert "time_scales" not in plain.to_dict()  # the file shape of a model without them is unchanged
    assert Horizon.from_dict(plain.to_dict()).time_scales == (1.0,)
    with pytest.raises(ValueError, match="same size"):
        Horizon("stationary", time_scales=(0.5, 1.0), time_scale_log_prior=(0.0,))
    with pytest.raises(ValueError, match="outside"):
        Horizon("stationary", time_scales=(1e-9,), time_scale_log_prior=(0.0,))
    with pytest.raises(ValueError, match="distinct"):
        Horizon("stationary", time_scales=(1.0, 1.0), time_scale_log_prior=(0.0, 0.0))
    with pytest.raises(ValueError, match="at most"):
        Horizon.from_dict({"mode": "stationary", "time_scales": {"factors": [1.0] * (MAX_TIME_SCALES + 1),
                                                                "log_prior": [0.0] * (MAX_TIME_SCALES + 1)}})
    with pytest.raises(ValueError, match="speed range"):
        plain.with_time_scales(3, 1.0)


def test_a_quick_reach_ends_at_its_goal_only_with_time_scales():
    """What the feature is for (README, person-held-out): a minimum-jerk reach in 0.4 of the
    training people's time to the nearer of two goals on one bearing (the handover scene's). With
    the training scale alone the model reads the quick approach as bound for the farther goal, the
    hand at rest on the nearer one; with the time-scale hypotheses it is right, and the posterior
    over scales says 'fast'."""
    model = load_model()
    start = np.array([0.12, 0.45, 0.02])
    near, far = np.array([-0.1975, 0.9292, 0.05]), np.array([-0.2391, 1.1249, 0.05])
    goals = np.stack([near, far, near * [-1, 1, 1], far * [-1, 1, 1]])
    T = int(round(0.4 * model.horizon.expected_length(float(np.linalg.norm(near - start)))))
    s = np.linspace(0, 1, T)[:, None]
    X = states_from_positions(start + (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5) * (near - start), model.dt)
    h = model.horizon
    one = model.with_settings(horizon=Horizon("hypotheses", h.lengths, h.log_prior, h.duration_model))
    scaled = model.with_settings(horizon=one.horizon.with_time_scales(3, 2.0))
    post_one, post_scaled = one.new_posterior(goals), scaled.new_posterior(goals)
    for x in X:
        post_one.update(x)
        post_scaled.update(x)
    assert np.argmax(post_one.probabilities) == 1, post_one.probabilities  # the failure it fixes
    assert np.argmax(post_scaled.probabilities) == 0, post_scaled.probabilities
    assert np.argmax(post_scaled.time_scale_probabilities()) == 0  # s = 1/2: quicker than training


def test_served_model_file_with_time_scales_round_trips(tmp_path, lqr):
    from intentd.protocol.modelfile import read_model_file, write_model_file

    model = InverseLQRPredictor(lqr, Horizon.from_durations([8, 10, 14]).with_time_scales(3, 2.0))
    path = tmp_path / "m.json"
    write_model_file(path, model.to_dict())
    again = InverseLQRPredictor.from_dict(read_model_file(path))
    assert again.horizon == model.horizon
    X = states_from_positions(np.linspace([0, 0, 0], GOALS[0], 10), DT)
    a, b = model.new_posterior(GOALS), again.new_posterior(GOALS)
    for x in X:
        np.testing.assert_allclose(a.update(x), b.update(x), rtol=1e-12)


def test_training_keeps_the_time_scales_only_when_the_held_out_person_says_so():
    from intentd.tools.synth import synthesise
    from intentd.tools.train import TrainOptions, held_out_person, train_inverse_lqr, validation_log_loss

    data = synthesise("handover", episodes=60, subjects=3, seed=5)
    train, valid = held_out_person(data.episodes)
    # the goal spread and its hedge off: chosen after the time scales, they would move the recorded loss
    opts = TrainOptions(objective="trajectory", steps_trajectory=15, cues=False, goal_spread=0.0, spread_hedge=0.0,
                        progress=False)
    model = train_inverse_lqr(data, train, valid, opts)
    record = model.training["time_scales"]
    assert record["how"] == "chosen on held-out people" and set(record["validation_log_loss"]) == {"1", "3"}
    losses = record["validation_log_loss"]
    chosen = min(losses, key=losses.get)
    assert record["value"] == int(chosen) and len(model.horizon.time_scales) == int(chosen)
    # the recorded loss is the served model's on the held-out person, as they are and played
    # twice as fast and twice as slow
    assert record["validation_speeds"] == [0.5, 1.0, 2.0]
    assert validation_log_loss(model, data, valid, speeds=(0.5, 1.0, 2.0)) == pytest.approx(losses[chosen], rel=1e-6)
    # one training person, no one to choose on: the time scales are kept (the default)
    alone = [e for e in train if e.subject == train[0].subject]
    single = train_inverse_lqr(data, alone, alone, opts)
    assert single.training["time_scales"]["how"].startswith("default") and len(single.horizon.time_scales) == 3


def test_time_scaled_episode_plays_the_reach_slower_or_faster():
    from intentd.protocol.dataset import Episode
    from intentd.tools.train import time_scaled_episode

    e = Episode("e", "g", "a", np.array([1.0, 1.5, 3.0]), np.zeros((3, 3)), gaze_t=np.array([1.0, 2.0]),
                gaze=np.zeros((2, 3)))
    f = time_scaled_episode(e, 0.5)
    np.testing.assert_allclose(f.t, [1.0, 1.25, 2.0])
    np.testing.assert_allclose(f.gaze_t, [1.0, 1.5])
    assert f.duration == pytest.approx(e.duration / 2) and e.t[2] == 3.0  # the original is untouched


def test_size_scaled_episode_scales_the_displacement_from_the_start():
    from intentd.protocol.dataset import Episode
    from intentd.tools.train import size_scaled_episode

    hand = np.array([[0.1, 0.2, 0.3], [0.2, 0.2, 0.4], [0.5, 0.0, 0.3]])
    e = Episode("e", "g", "a", np.array([1.0, 1.5, 3.0]), hand.copy(), gaze_t=np.array([1.0, 2.0]),
                gaze=np.ones((2, 3)))
    f = size_scaled_episode(e, 0.9)
    np.testing.assert_allclose(f.hand[0], hand[0])
    np.testing.assert_allclose(f.hand - hand[0], 0.9 * (hand - hand[0]))
    assert f.t is e.t and f.gaze is e.gaze and f.goal == e.goal  # timing, gaze and goal unchanged
    np.testing.assert_array_equal(e.hand, hand)  # the original is untouched
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="size scale"):
            size_scaled_episode(e, bad)


def test_stand_in_sizes_on_the_command_line():
    from intentd.tools.train import TrainOptions, parse_sizes

    assert parse_sizes("0.9,1.1") == (0.9, 1.1) == TrainOptions.stand_in_sizes and parse_sizes("") == ()
    for bad in ("0.9,x", "0,1.1", "-1", "nan"):
        with pytest.raises(SystemExit, match="stand-in-sizes"):
            parse_sizes(bad)
    from intentd.tools.train import parse_fractions, parse_share

    assert parse_share(0.25, "--model-weight-shrink", True) == 0.25 and parse_share(1.0, "--x", True) == 1.0
    assert parse_share(0.0, "--spread-hedge", False) == 0.0
    for bad, lower_open in ((0.0, True), (1.5, True), (float("nan"), True), (1.0, False), (-0.1, False)):
        with pytest.raises(SystemExit, match="--opt: a number in"):
            parse_share(bad, "--opt", lower_open)
    with pytest.raises(ValueError, match="model_weight_shrink"):
        TrainOptions(model_weight_shrink=0.0)

    assert parse_fractions("0.2, 0.5,1") == (0.2, 0.5, 1.0)
    for bad in ("", "0.5,x", "0", "1.5"):
        with pytest.raises(SystemExit, match="--fractions"):
            parse_fractions(bad)


def test_the_ablation_re_serves_the_fitted_model_with_the_training_scale_alone(lqr):
    from intentd.tools.evaluate import ablations

    model = InverseLQRPredictor(lqr, Horizon.from_durations([8, 10, 14]).with_time_scales(3, 2.0),
                                evidence=Evidence(temperature=0.6))
    variants = ablations(model)
    one = variants["one_time_scale"]
    assert one.horizon.time_scales == (1.0,) and one.horizon.lengths == model.horizon.lengths
    assert one.lqr is model.lqr and one.evidence == model.evidence
    assert variants["no_temperature"].horizon == model.horizon
