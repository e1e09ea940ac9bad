"""Kinematic cues pooled with the inverse-LQR evidence (daemon/model/cues.py, tools/cue_fit.py):
the features, the pool's read-out, its gradient, the fit's choice and the model file."""
from dataclasses import replace

import numpy as np
import pytest

from intentd.daemon.model.cues import CUE_FEATURES, DEFAULT_ARRIVAL, CueTrack, CueWeights
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.estimation import states_from_positions
from intentd.daemon.model.posterior import Evidence, GoalPosterior, Horizon, log_sum_exp
from intentd.protocol.dataset import Episode, GoalSet
from intentd.tools.cue_fit import (POOL_FORMS, PoolRows, choose_pool, feature_spread, fit_cues, fit_cues_cross_fitted,
                                   fit_pool, pool_loss)
from test_posterior import DT, GOALS, lqr  # noqa: F401 (lqr is a fixture)

HORIZON = Horizon("hypotheses", lengths=(12, 20, 30), log_prior=(-1.2, -0.9, -1.2))


def an_episode(rng, goal, n=40, rate=90.0):
    """A minimum-jerk reach from rest to ``goal`` sampled irregularly around ``rate`` Hz, with noise."""
    t = np.cumsum(rng.uniform(0.6, 1.4, n) / rate)
    s = np.linspace(0, 1, n)[:, None]
    hand = (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5) * goal + rng.normal(scale=0.002, size=(n, 3))
    return Episode("e", "gs", "g", t, hand)


def test_cue_features_are_the_logistic_baselines_sample_by_sample(rng):
    from intentd.tools.baselines import FEATURE_NAMES, Kinematics, kinematic_features

    assert FEATURE_NAMES == CUE_FEATURES
    episode = an_episode(rng, GOALS[1])
    goals = GoalSet("gs", tuple(f"g{i}" for i in range(len(GOALS))), GOALS)
    reference = kinematic_features(Kinematics(episode, goals))  # (T, G, F), the whole episode at once
    track = CueTrack()
    assert np.all(track.features(GOALS) == 0) and track.travelled(GOALS) == 0  # before a sample
    coef = np.linspace(-2.0, 3.0, len(CUE_FEATURES))
    many = np.concatenate([GOALS] * 8)  # more goals than the scalar path serves: the NumPy one
    for i in range(len(episode.t)):
        track.push(episode.t[i], episode.hand[i])
        np.testing.assert_allclose(track.features(GOALS), reference[i], rtol=1e-10, atol=1e-12)
        # the read-out's score, over floats (few goals) and with NumPy (many), is c . f
        np.testing.assert_allclose(track.score(GOALS, coef), reference[i] @ coef, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(track.score(many, coef), np.tile(reference[i] @ coef, 8), rtol=1e-10, atol=1e-10)
    path = np.sum(np.linalg.norm(np.diff(episode.hand, axis=0), axis=1))
    assert track.travelled(GOALS) == pytest.approx(path / np.linalg.norm(GOALS - episode.hand[0], axis=1).mean(), rel=1e-12)
    # the goal reached has the highest heading cue and the smallest remaining distance
    assert np.argmax(track.features(GOALS)[:, 0]) == 1 and np.argmin(track.features(GOALS)[:, 5]) == 1


def cue_evidence(w: float, coef, w_travelled: float = 0.0, coef_travelled=()) -> Evidence:
    return Evidence(temperature=0.6, tail="stationary",
                    cues=CueWeights(model_weight=w, coef=tuple(coef), model_weight_travelled=w_travelled,
                                    coef_travelled=tuple(coef_travelled)))


def test_the_pool_is_the_weighted_evidence_plus_the_cues_in_log_space(lqr, rng):
    episode = an_episode(rng, GOALS[2], n=60)
    states = states_from_positions(episode.hand[::3], DT)  # the grid states, a third of the samples
    plain = GoalPosterior(lqr, GOALS, HORIZON, evidence=Evidence(0.6, "stationary"))
    coef = np.linspace(-1.0, 2.0, len(CUE_FEATURES))
    coef_travelled = np.linspace(1.5, -0.5, len(CUE_FEATURES))
    pooled = GoalPosterior(lqr, GOALS, HORIZON, evidence=cue_evidence(0.4, coef, 0.5, coef_travelled))
    identity = GoalPosterior(lqr, GOALS, HORIZON, evidence=cue_evidence(1.0, np.zeros(len(CUE_FEATURES))))
    track = CueTrack()
    for i in range(len(episode.t)):
        for post in (plain, pooled, identity):
            post.observe(episode.t[i], episode.hand[i])
        if i % 3 == 0:
            for post in (plain, pooled, identity):
                post.update(states[i // 3])
        track.push(episode.t[i], episode.hand[i])
        if i % 3 == 0:  # the cues are read when the belief is formed: at a new state
            rho, f = track.travelled(GOALS), track.features(GOALS)
        z = (0.4 + 0.5 * min(rho, 2.0)) * plain.log_likelihood + f @ (coef + min(rho, 2.0) * coef_travelled)
        np.testing.assert_allclose(pooled.log_probabilities, z - log_sum_exp(z), atol=1e-10, rtol=0)
        np.testing.assert_allclose(pooled.probabilities, np.exp(z - log_sum_exp(z)), atol=1e-12, rtol=0)
        np.testing.assert_allclose(identity.probabilities, plain.probabilities, atol=1e-12, rtol=0)  # no cues
        assert pooled.probabilities.sum() == pytest.approx(1.0, abs=1e-12)
    # the model's own evidence is untouched by the cues (the switch filter reads it)
    np.testing.assert_array_equal(pooled.log_likelihood, plain.log_likelihood)
    # a gaze prior still enters by Bayes on top of the pool (Mitra eq. 2), and the belief it forms
    # reads the newest sample's cues
    prior = np.array([0.6, 0.2, 0.1, 0.1])
    pooled.set_prior(prior)
    rho = track.travelled(GOALS)
    z = (0.4 + 0.5 * min(rho, 2.0)) * plain.log_likelihood + track.features(GOALS) @ (
        coef + min(rho, 2.0) * coef_travelled) + np.log(prior)
    np.testing.assert_allclose(pooled.log_probabilities, z - log_sum_exp(z), atol=1e-10, rtol=0)
    # a new reach forgets the cues too
    pooled.reset()
    assert np.all(pooled.cue_features() == 0)


def synthetic_rows(rng, n=300, G=4):
    """Rows whose model evidence is noise and whose first cue names the true goal (noisily)."""
    rows = PoolRows()
    for r in range(n):
        y = int(rng.integers(G))
        loglik = rng.normal(0, 3, G)
        features = rng.normal(0, 1, (G, len(CUE_FEATURES)))
        features[y, 0] += 2.0
        rows.add(loglik, features, np.zeros(G), float(rng.uniform(0, 1.5)), y, r // 3)
    return rows


@pytest.mark.parametrize("per_cue", [1, 2], ids=["constant cue weights", "cue weights moving with rho"])
def test_pool_loss_gradient_matches_finite_differences(rng, per_cue):
    data = synthetic_rows(rng, n=40).arrays()
    spread = np.abs(rng.normal(1, 0.2, per_cue * len(CUE_FEATURES)))
    theta = rng.normal(0, 0.5, 2 + per_cue * len(CUE_FEATURES))
    theta[0], theta[1] = 0.7, 0.4
    loss, grad = pool_loss(theta, data, spread, lam=0.3)
    eps = 1e-6
    fd = np.array([(pool_loss(theta + eps * e, data, spread, 0.3)[0] - pool_loss(theta - eps * e, data, spread, 0.3)[0])
                   / (2 * eps) for e in np.eye(len(theta))])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_the_fit_finds_a_cue_that_only_speaks_late(rng):
    """A cue informative only far into the reach is learnt as a weight that grows with rho (the
    constant-weight pool cannot say it), and the out-of-fold choice serves that form."""
    rows = PoolRows()
    for r in range(300):
        y, rho = int(rng.integers(4)), float(rng.uniform(0, 1.5))
        features = rng.normal(0, 1, (4, len(CUE_FEATURES)))
        features[:, 1] = rng.normal(0, 1, 4) * (1.5 - rho)  # noise early, silent late
        features[y, 1] += 3.0 * rho  # names the true goal late only; a constant weight overtrusts early noise
        rows.add(rng.normal(0, 0.1, 4), features, np.zeros(4), rho, y, r)
    data = rows.arrays()
    K = len(CUE_FEATURES)
    theta = fit_pool(data, feature_spread(data, True))
    assert theta[2 + K + 1] > 1.0 and theta[2 + K + 1] > 3 * abs(theta[2 + 1])
    assert pool_loss(theta, data, feature_spread(data, True), 0)[0] < pool_loss(
        fit_pool(data, feature_spread(data)), data, feature_spread(data), 0)[0] - 0.05


def test_the_fit_trusts_the_informative_cue_over_useless_evidence(rng):
    data = synthetic_rows(rng).arrays()
    theta = fit_pool(data, np.ones(len(CUE_FEATURES)))
    assert theta[0] < 0.05 and theta[1] < 0.05  # the noise evidence is dropped (bounded at 0)
    assert theta[2] > 1.0 and np.all(np.abs(theta[3:]) < 0.5 * theta[2])
    alone = np.zeros_like(theta)
    alone[0] = 1.0
    assert pool_loss(theta, data, np.ones(len(CUE_FEATURES)), 0)[0] < 0.6 * pool_loss(alone, data, np.ones(len(CUE_FEATURES)), 0)[0]


def informative_evidence_rows(rng, n=240, G=4):
    """Rows whose model evidence names the true goal (noisily) and whose first cue does too, more
    weakly: a pool that trusts the evidence, as one person's own reaches teach it to."""
    rows = PoolRows()
    for r in range(n):
        y = int(rng.integers(G))
        loglik = rng.normal(0, 1, G)
        loglik[y] += 2.5
        features = rng.normal(0, 1, (G, len(CUE_FEATURES)))
        features[y, 0] += 1.0
        rows.add(loglik, features, np.zeros(G), float(rng.uniform(0, 1.5)), y, r)
    return rows


def test_the_shrink_serves_kappa_times_the_fitted_model_weight_with_the_cues_refitted(rng):
    """``model_weight_shrink`` kappa: the served model weights are exactly kappa times the ones
    fitted without it (reported beside them), the cue weights the minimum of the pool's loss with
    the model's weights held there (zero gradient in the cues, and lower than the fitted cues at
    that weight), and the out-of-fold choice is the unshrunk one's. kappa = 1 is the fit as it was."""
    rows = informative_evidence_rows(rng)
    n = len(rows)
    fitted, plain = choose_pool(rows, n, {}, "s")
    shrunk, report = choose_pool(rows, n, {}, "s", model_weight_shrink=0.25)
    assert fitted is not None and shrunk is not None and fitted.model_weight > 0.5  # the evidence is trusted
    assert "model_weight_fitted" not in plain and report["model_weight_fitted"] == plain["model_weight"]
    assert report["model_weight_shrink"] == 0.25
    assert "the model weight served x 0.25" in report["how"] and "served x" not in plain["how"]
    assert report["form"] == plain["form"] and report["out_of_fold_log_loss"] == plain["out_of_fold_log_loss"]
    assert shrunk.model_weight == pytest.approx(0.25 * fitted.model_weight, rel=0, abs=1e-12)
    assert shrunk.model_weight_travelled == pytest.approx(0.25 * fitted.model_weight_travelled, rel=0, abs=1e-12)
    assert report["model_weight"] == [shrunk.model_weight, shrunk.model_weight_travelled]
    data = rows.arrays()
    travelled = bool(shrunk.coef_travelled)
    spread = feature_spread(data, travelled)
    theta = np.array([shrunk.model_weight, shrunk.model_weight_travelled, *shrunk.coef, *shrunk.coef_travelled])
    loss, grad = pool_loss(theta, data, spread)
    np.testing.assert_allclose(grad[2:], 0.0, atol=1e-4)
    kept_cues = theta.copy()
    kept_cues[2:] = [*fitted.coef, *fitted.coef_travelled]
    assert loss < pool_loss(kept_cues, data, spread)[0]
    again = fit_pool(data, spread, model_weights=(theta[0], theta[1]))
    np.testing.assert_allclose(again, theta, atol=1e-12)
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="model_weight_shrink"):
            choose_pool(rows, n, {}, "s", model_weight_shrink=bad)


def test_cue_weights_round_trip_and_bad_values(lqr):
    model = InverseLQRPredictor(lqr=lqr, horizon=HORIZON,
                                evidence=cue_evidence(0.3, np.arange(len(CUE_FEATURES), dtype=float), 0.7))
    again = InverseLQRPredictor.from_dict(model.to_dict())
    assert again.evidence == model.evidence
    without = InverseLQRPredictor.from_dict(replace(model, evidence=Evidence(0.6, "stationary")).to_dict())
    assert without.evidence.cues is None and "cues" not in without.evidence.to_dict()
    with pytest.raises(ValueError, match="model weights"):
        CueWeights(model_weight=-1.0, coef=(0.0,) * len(CUE_FEATURES))
    with pytest.raises(ValueError, match="model weights"):
        CueWeights(model_weight=1.0, coef=(0.0,) * len(CUE_FEATURES), model_weight_travelled=float("nan"))
    with pytest.raises(ValueError, match="coefficients"):
        CueWeights(model_weight=1.0, coef=(0.0, 1.0))
    with pytest.raises(ValueError, match="features"):
        CueWeights.from_dict({"model_weight": 1, "coef": [0] * len(CUE_FEATURES), "features": ["speed"]})
    with pytest.raises(ValueError, match="model_weight"):
        CueWeights.from_dict({"coef": [0] * len(CUE_FEATURES)})


def test_training_fits_the_cues_on_the_held_out_person_and_serves_what_it_recorded():
    from intentd.tools.synth import synthesise
    from intentd.tools.train import TrainOptions, held_out_person, train_inverse_lqr

    data = synthesise("handover", episodes=60, subjects=3, seed=5)
    train, valid = held_out_person(data.episodes)
    opts = TrainOptions(objective="trajectory", steps_trajectory=15, time_scales=1, progress=False)
    model = train_inverse_lqr(data, train, valid, opts)
    record = model.training["cues"]
    assert record["rows"] == len(valid) * len(opts.fractions)
    oof = record["out_of_fold_log_loss"]
    kept = not model.evidence.cues.is_evidence_alone  # not kept: the evidence alone, serving the arrival
    assert model.evidence.cues.arrival == DEFAULT_ARRIVAL
    assert kept == (oof["pooled"] < oof["model"]), record
    assert oof["pooled"] == min(oof[f"pooled, {form}"] for form in POOL_FORMS) == oof[f"pooled, {record['form']}"]
    assert record["how"].startswith("fitted" if kept else "not kept")
    # the choice is the same fit again (deterministic; on the evidence without the spread hedge,
    # which is chosen after the cues), and off means off
    unpooled = replace(model.evidence, cues=None, spread_hedge=0.0)
    cues, again = fit_cues(model.with_settings(evidence=unpooled), data, valid, opts.fractions)
    assert again["out_of_fold_log_loss"] == pytest.approx(oof) and (cues is not None) == kept
    quick = replace(opts, steps_trajectory=2)
    off = train_inverse_lqr(data, train, valid, replace(quick, cues=False))
    assert off.evidence.cues is None and off.training["cues"]["how"] == "off"
    # one person: no one else to fit on, so their own reaches, as they are, played twice as fast
    # and twice as slow and with their displacement scaled by 0.9 and 1.1, stand in for a new
    # person, each replayed by the recipe trained on the other half of them; one speed served:
    # nothing to fit on
    alone = [e for e in train if e.subject == train[0].subject]
    single = train_inverse_lqr(data, alone, alone, quick)
    record = single.training["cues"]
    assert record["speeds"] == [0.5, 1.0, 2.0] and record["sizes"] == [0.9, 1.1]
    # kept here, and served at ONE_PERSON_MODEL_WEIGHT_SHRINK of the fitted weight
    assert single.evidence.cues is not None and single.evidence.cues.arrival == DEFAULT_ARRIVAL
    assert record["model_weight_shrink"] == TrainOptions.model_weight_shrink == 0.25
    assert single.evidence.cues.model_weight == pytest.approx(0.25 * record["model_weight_fitted"][0], abs=1e-12)
    assert "model weight served x 0.25" in record["how"]
    assert record["rows"] == (3 + 2) * len(alone) * len(opts.fractions)
    assert "scaled by 0.9, 1.1" in record["how"] or record["how"].startswith("not kept")
    never = train_inverse_lqr(data, alone, alone, replace(quick, arrival=None))
    assert never.evidence.cues == replace(single.evidence.cues, arrival=None)  # served, not fitted
    tempos = train_inverse_lqr(data, alone, alone, replace(quick, stand_in_sizes=()))
    assert tempos.training["cues"]["sizes"] == [] and tempos.training["cues"]["rows"] == 3 * len(alone) * len(
        opts.fractions)
    assert record["cross_fitted"] and ("cross-fitted" in record["how"] or record["how"].startswith("not kept"))
    assert (not single.evidence.cues.is_evidence_alone) == (record["out_of_fold_log_loss"]["pooled"]
                                                  < record["out_of_fold_log_loss"]["model"])
    one_speed = train_inverse_lqr(data, alone, alone, replace(quick, speed_range=1.0))
    # no pool to fit: the evidence alone, serving the arrival
    assert one_speed.evidence.cues == CueWeights.evidence_alone(DEFAULT_ARRIVAL)
    assert one_speed.training["cues"]["how"].startswith("not fitted")
    assert one_speed.training["cues"]["how"].endswith("the arrival served over the evidence alone")
    # several people validated on their own reaches: the rule is for one person, so no cues
    together = train_inverse_lqr(data, train, train, quick)
    assert together.evidence.cues.is_evidence_alone and "for one training person" in together.training["cues"]["how"]
    assert train_inverse_lqr(data, train, train, replace(quick, arrival=None)).evidence.cues is None


def test_the_fit_sees_the_cues_where_the_served_posterior_reads_them(small_inverse_lqr):
    """The rows the pool is fitted on are the served posterior's own inputs: the pool formula on
    them equals ``predict_proba`` of the model with those cues at every fraction (the cues read
    when the belief is formed, each sample observed before its states)."""
    from intentd.tools.cue_fit import pool_rows
    from intentd.tools.metrics import fraction_rows
    from scipy.special import softmax

    data, model = small_inverse_lqr
    episodes = data.episodes[:6]
    fractions = (0.1, 0.2, 0.35, 0.5, 0.8, 1.0)
    cues = CueWeights(model_weight=0.7, model_weight_travelled=0.4,
                      coef=tuple(np.linspace(-1.5, 2.5, len(CUE_FEATURES))),
                      coef_travelled=tuple(np.linspace(0.5, -1.0, len(CUE_FEATURES))))
    served = model.with_settings(evidence=replace(model.evidence, cues=cues))
    (L, F, O, rho, y), = pool_rows(served, data, episodes, fractions).arrays()
    z = ((cues.model_weight + cues.model_weight_travelled * rho)[:, None] * L + F @ np.asarray(cues.coef)
         + rho[:, None] * (F @ np.asarray(cues.coef_travelled)) + O)
    want = np.concatenate([served.predict_proba(e, data.goals_of(e))[fraction_rows(e.t, np.asarray(fractions))]
                           for e in episodes])
    np.testing.assert_allclose(softmax(z, axis=1), want, atol=1e-10, rtol=0)
    assert list(y) == [data.goals_of(e).index(e.goal) for e in episodes for _ in fractions]


def test_size_stand_ins_are_the_scaled_reaches_rows_in_their_originals_fold(small_inverse_lqr):
    """``pool_rows(..., sizes=(k,))`` adds, after the rows of the reaches as they are, exactly the
    rows of the reaches with their displacement scaled by k, each in its original's group, so the
    out-of-fold choice never scores a reach on a model fitted on its own stand-in."""
    from intentd.tools.cue_fit import pool_rows
    from intentd.tools.train import size_scaled_episode

    data, model = small_inverse_lqr
    episodes = data.episodes[:5]
    fractions = (0.3, 0.7, 1.0)
    both = pool_rows(model, data, episodes, fractions, sizes=(0.8,))
    plain = pool_rows(model, data, episodes, fractions)
    sized = pool_rows(model, data, [size_scaled_episode(e, 0.8) for e in episodes], fractions)
    assert len(both) == len(plain) + len(sized) == 2 * len(episodes) * len(fractions)
    (L, F, O, rho, y), = both.arrays()
    (L1, F1, _, rho1, _), = plain.arrays()
    (L2, F2, _, rho2, _), = sized.arrays()
    np.testing.assert_array_equal(L, np.concatenate([L1, L2]))
    np.testing.assert_array_equal(F, np.concatenate([F1, F2]))
    np.testing.assert_array_equal(rho, np.concatenate([rho1, rho2]))
    assert not np.allclose(F1, F2)  # the scaled reach is another reach to the cues
    (*_, y0), = both.arrays({0})
    assert len(y0) == 2 * len(fractions)  # reach 0 and its stand-in, together


def test_cross_fitting_replays_each_half_with_the_model_of_the_other(small_inverse_lqr):
    """Every reach's rows come from the model trained on the other half (never its own), and the
    out-of-fold folds are those halves."""
    data, model = small_inverse_lqr
    episodes = data.episodes[:8]
    trained_on = []

    def recipe(half):
        trained_on.append({e.episode for e in half})
        return model
    cues, report = fit_cues_cross_fitted(recipe, data, episodes, (0.5, 1.0), (1.0,))
    assert trained_on == [{e.episode for e in episodes[0::2]}, {e.episode for e in episodes[1::2]}]
    assert report["rows"] == 2 * len(episodes) and report["cross_fitted"]
    # with one model for both halves the rows are the plain ones: the same choice as fit_cues
    _, plain = fit_cues(model, data, episodes, (0.5, 1.0))
    assert report["out_of_fold_log_loss"] == pytest.approx(plain["out_of_fold_log_loss"])
