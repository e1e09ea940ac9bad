"""Kinematic cues pooled with a grid / MEDIRL model's evidence (daemon/model/grid_predictor.py,
step 8 of tools/train_grid.py): the read-out, batch against sample by sample, the model file, the
pool's rows and when the fit runs on whom."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.special import logsumexp

from intentd.daemon.model.cues import CUE_FEATURES, Arrival, CueTrack, CueWeights
from intentd.daemon.model.grid_predictor import GridGoalModel
from intentd.tools.cue_fit import GRID_POOL_FORMS, POOL_FORMS, fit_pool, grid_pool_rows, pool_loss
from intentd.tools.metrics import fraction_rows
from intentd.tools.train_grid import (CUE_FOLDS, GridOptions, _fit_grid_model, cross_fitted_rows, cue_folds, fit_grid_cues,
                                     fit_grid_model, initial_model, split_for_training)

synth = pytest.importorskip("intentd.tools.synth", reason="needs the synthetic data generator")

SMALL = dict(resolution=(12, 12), extent=None, actions="mitra5", hidden=(8, 8), steps_trajectory=6, steps_goal=6,
             validate_every=3, progress=False, forecast_spread=False)  # the spread: tests/test_grid_spread.py
K = len(CUE_FEATURES)
COEF = tuple(np.linspace(-1.5, 2.0, K))
MOVING = tuple(np.linspace(0.5, -0.5, K))


@pytest.fixture(scope="module")
def dataset():
    return synth.synthesise("handover", 24, 3, 0)


@pytest.fixture(scope="module")
def plain(dataset):
    train, _ = split_for_training(dataset)
    return initial_model("medirl", dataset, train, GridOptions(**SMALL))


def with_weights(model: GridGoalModel, cues: CueWeights | None) -> GridGoalModel:
    """The same model through its file, serving ``cues``."""
    d = model.to_dict()
    d.pop("cues", None)
    if cues is not None:
        d["cues"] = cues.to_dict()
    return GridGoalModel.from_dict(json.loads(json.dumps(d)))


def test_the_pool_is_the_weighted_evidence_plus_the_cues_batch_and_sample_by_sample(dataset, plain):
    cues = CueWeights(model_weight=0.7, coef=COEF, model_weight_travelled=0.4, coef_travelled=MOVING)
    pooled = with_weights(plain, cues)
    for e in dataset.split("test")[:3]:
        goals = dataset.goals_of(e)
        evidence = plain.log_evidence(e, goals)
        want = np.empty_like(evidence)
        track = CueTrack()
        for i in range(len(e.t)):  # the formula of cues.py, from the features themselves
            track.push(e.t[i], e.hand[i])
            rho = min(track.travelled(goals.positions), 2.0)
            f = track.features(goals.positions)
            z = (0.7 + 0.4 * rho) * evidence[i] + f @ (np.array(COEF) + rho * np.array(MOVING))
            want[i] = np.exp(z - logsumexp(z))
        P = pooled.predict_proba(e, goals)
        np.testing.assert_allclose(P, want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P.sum(axis=1), 1.0, rtol=0, atol=1e-12)
        assert np.abs(P - plain.predict_proba(e, goals)).max() > 0.05  # the cues moved it
        post = pooled.new_posterior(goals)
        rows = np.array([post.update(p, t) for p, t in zip(e.hand, e.t)])
        np.testing.assert_allclose(rows, P, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(post.log_likelihood, evidence[-1])  # the model's own evidence
        post.reset()  # a new reach starts its cues afresh
        np.testing.assert_allclose(post.update(e.hand[0], e.t[0]), P[0], rtol=0, atol=1e-12)


def test_the_arrival_holds_the_pool_batch_and_sample_by_sample(dataset, plain):
    arrival = Arrival(stop_spread_m=0.03)
    cues = CueWeights(model_weight=0.7, coef=COEF, model_weight_travelled=0.4, coef_travelled=MOVING)
    free, held = with_weights(plain, cues), with_weights(plain, dataclasses.replace(cues, arrival=arrival))
    assert held.with_cues(cues).cues == cues and held.cues.arrival == arrival  # a copy, the model untouched
    arrived = 0
    for e in dataset.split("test")[:4]:
        goals = dataset.goals_of(e)
        track, i_a = CueTrack(), None
        for i in range(len(e.t)):  # the first sample at which the rule holds (cues.py)
            track.push(e.t[i], e.hand[i])
            if track.arrival_log_likelihood(goals.positions, arrival) is not None:
                i_a = i
                break
        P, Q = held.predict_proba(e, goals), free.predict_proba(e, goals)
        post = held.new_posterior(goals)
        np.testing.assert_allclose(np.array([post.update(p, t) for p, t in zip(e.hand, e.t)]), P, rtol=0, atol=1e-12)
        if i_a is None:
            np.testing.assert_array_equal(P, Q)
            continue
        arrived += 1
        np.testing.assert_array_equal(P[:i_a], Q[:i_a])
        stop = -0.5 * np.sum((goals.positions - e.hand[i_a]) ** 2, axis=1) / 0.03 ** 2
        z = np.log(Q[i_a]) + stop
        np.testing.assert_allclose(P[i_a:], np.tile(np.exp(z - logsumexp(z)), (len(e.t) - i_a, 1)), rtol=0, atol=1e-9)
    assert arrived >= 2  # the synthetic reaches end at rest at their goals


def test_unit_weight_and_no_cue_is_the_model_alone_and_zero_weight_is_the_cues_alone(dataset, plain):
    e = dataset.split("test")[0]
    goals = dataset.goals_of(e)
    alone = with_weights(plain, CueWeights(model_weight=1.0, coef=(0.0,) * K))
    np.testing.assert_allclose(alone.predict_proba(e, goals), plain.predict_proba(e, goals), rtol=0, atol=1e-12)
    cues_only = with_weights(plain, CueWeights(model_weight=0.0, coef=COEF))
    track = CueTrack()
    for p, t, row in zip(e.hand, e.t, cues_only.predict_proba(e, goals)):
        track.push(t, p)
        z = track.features(goals.positions) @ np.array(COEF)
        np.testing.assert_allclose(row, np.exp(z - logsumexp(z)), rtol=0, atol=1e-12)


def test_the_gaze_prior_still_fuses_by_bayes_with_the_pool(dataset, plain):
    pooled = with_weights(plain, CueWeights(model_weight=0.5, coef=COEF))
    e = dataset.split("test")[1]
    goals = dataset.goals_of(e)
    prior = np.array([0.1, 0.2, 0.3, 0.4])
    expect = pooled.predict_proba(e, goals) * prior
    np.testing.assert_allclose(pooled.predict_proba(e, goals, prior=prior), expect / expect.sum(axis=1, keepdims=True),
                               rtol=0, atol=1e-12)
    post = pooled.new_posterior(goals)
    for p, t in zip(e.hand, e.t):
        post.update(p, t)
    post.set_prior(prior)
    np.testing.assert_allclose(post.probabilities, expect[-1] / expect[-1].sum(), rtol=0, atol=1e-12)


def test_the_model_file_keeps_the_cues_and_names_bad_ones(dataset, plain):
    cues = CueWeights(model_weight=0.5, coef=COEF, model_weight_travelled=0.2, coef_travelled=MOVING)
    d = with_weights(plain, cues).to_dict()
    assert CueWeights.from_dict(d["cues"]) == cues
    assert "cues" not in plain.to_dict()  # a model without cues writes none (and older files load)
    for bad, message in ((dict(d["cues"], coef=[1.0]), "cues need"), (dict(d["cues"], model_weight=-1.0), ">= 0"),
                         ("yes", "model file: cues must be a table")):
        with pytest.raises(ValueError, match=message):
            GridGoalModel.from_dict({**d, "cues": bad})
    with pytest.raises(ValueError, match="sample's time"):
        with_weights(plain, cues).new_posterior(dataset.goal_sets["handover"]).update((0.0, 0.0, 0.0))


def test_the_pool_rows_are_the_served_evidence_and_cues_at_each_fraction(dataset, plain):
    episodes = dataset.split("valid")[:4]
    fractions = (0.3, 0.6, 1.0)
    rows = grid_pool_rows(plain, dataset, episodes, fractions, speeds=(1.0, 2.0), sizes=(0.9,))
    assert len(rows) == 3 * len(episodes) * len(fractions)  # three variants of every reach
    (L, F, O, rho, y), = rows.arrays(groups={0})
    e = episodes[0]
    goals = dataset.goals_of(e)
    evidence = plain.log_evidence(e, goals)
    track = CueTrack()
    at = fraction_rows(e.t, np.array(fractions))
    want_F = []
    for i in range(len(e.t)):
        track.push(e.t[i], e.hand[i])
        want_F += [track.features(goals.positions)] * int(np.sum(at == i))
    # reach 0 as it is comes first; its tempo and size variants follow in its group
    np.testing.assert_array_equal(L[:3], evidence[at])
    np.testing.assert_allclose(F[:3], np.array(want_F), rtol=0, atol=1e-12)
    assert np.all(O == 0) and np.all(y == goals.index(e.goal)) and len(y) == 9
    # the pool with the model alone scores exactly the model's own log loss on them
    theta = np.zeros(2 + K)
    theta[0] = 1.0
    loss = pool_loss(theta, rows.arrays(groups={0}), np.ones(K), 0.0)[0]
    assert loss == pytest.approx(-np.mean((L - logsumexp(L, axis=1, keepdims=True))[np.arange(9), y]), rel=1e-12)


def test_the_cues_are_cross_fitted_by_person_each_row_under_a_model_that_never_saw_its_person(dataset):
    train, valid = split_for_training(dataset)
    opts = GridOptions(**SMALL)
    model = fit_grid_model(dataset, "medirl", train, valid, opts)
    record = model.training["cues"]
    assert record["by"] == "person" and record["sizes"] == [] and record["speeds"] == [0.5, 1.0, 2.0]
    assert record["rows"] == len(train + valid) * 3 * len(opts.fractions)
    assert (model.cues is not None) == record["how"].startswith("fitted")
    assert "model_weight_shrink" not in record  # folds of whole people: the weight as fitted
    # every form of the grid's pool was scored out of fold, the tempered one included
    assert set(record["out_of_fold_log_loss"]) == {"model", "pooled"} | {f"pooled, {f}" for f in GRID_POOL_FORMS}
    episodes = train + valid
    folds = cue_folds(episodes)
    people = [{episodes[i].subject for i in f} for f in folds]
    assert people == [{"s01", "s03"}, {"s02"}]  # whole people, every other one
    rows, n = cross_fitted_rows(model, dataset, episodes, opts, speeds=(1.0,))
    # fold 1's reaches are replayed by the recipe trained on the other people alone, in odd groups
    recipe = dataclasses.replace(opts, cell_size=float(model.spec.cell_size[0]), resolution=None,
                                 actions=model.spec.action_set, cues=False)
    others = [e for i, e in enumerate(episodes) if i not in set(folds[1])]
    other = _fit_grid_model(dataset, "medirl", others, [], recipe)
    e = episodes[folds[1][0]]
    (L, *_), = rows.arrays(groups={1})
    at = fraction_rows(e.t, np.array(opts.fractions))
    np.testing.assert_allclose(L, other.log_evidence(e, dataset.goals_of(e))[at], rtol=0, atol=1e-12)
    assert n == 2 * max(len(folds[0]), len(folds[1]))
    assert len(rows) == len(episodes) * len(opts.fractions)
    many = [dataclasses.replace(e, subject=f"p{i % 9}") for i, e in enumerate(episodes)]
    assert len(cue_folds(many)) == CUE_FOLDS == 2  # two trainings, however many people


def test_one_persons_cues_are_cross_fitted_by_reach_with_the_size_stand_ins(dataset, plain):
    opts = GridOptions(**SMALL)
    one = [e for e in dataset.episodes if e.subject == "s01"]
    assert cue_folds(one) == [list(range(0, len(one), 2)), list(range(1, len(one), 2))]
    cues, report = fit_grid_cues(plain, dataset, one, opts)
    assert report["by"] == "reach" and report["sizes"] == [0.9, 1.1]
    assert report["rows"] == len(one) * 5 * len(opts.fractions)
    # one person: the pool's weights on the evidence are served at ONE_PERSON_MODEL_WEIGHT_SHRINK
    # of those fitted (recorded whether or not the pool is kept; not kept on this small set)
    assert report["model_weight_shrink"] == opts.model_weight_shrink == 0.25
    assert report["model_weight"] == pytest.approx([0.25 * w for w in report["model_weight_fitted"]], abs=1e-12)
    assert (cues is not None) == report["how"].startswith("fitted")
    _, unshrunk = fit_grid_cues(plain, dataset, one, dataclasses.replace(opts, model_weight_shrink=1.0))
    assert "model_weight_shrink" not in unshrunk and unshrunk["model_weight"] == report["model_weight_fitted"]
    assert unshrunk["form"] == report["form"] and unshrunk["how"].startswith("fitted") == (cues is not None)
    with pytest.raises(ValueError, match="model_weight_shrink"):
        GridOptions(model_weight_shrink=0.0)
    off, report = fit_grid_cues(plain, dataset, one, dataclasses.replace(opts, cues=False))
    assert off is None and report["how"] == "off"
    none, report = fit_grid_cues(plain, dataset, one[:3], opts)
    assert none is None and "too few" in report["how"]


def test_the_tempered_pool_softens_the_evidence_but_never_sharpens_it():
    """Evidence that is right but ten times too timid: the free pool sharpens it about tenfold,
    the tempered form (a grid model's candidate) stops at weight 1 with no travelled weight."""
    rng = np.random.default_rng(3)
    R, G = 600, 3
    logits = rng.normal(0.0, 2.0, (R, G))
    y = np.array([rng.choice(G, p=np.exp(z - logsumexp(z))) for z in logits])
    data = [(0.1 * logits, rng.normal(size=(R, G, K)), np.zeros((R, G)), rng.uniform(0, 2, R), y)]
    spread = np.ones(K)
    free = fit_pool(data, spread)
    tempered = fit_pool(data, spread, tempered=True)
    assert free[0] + 2 * free[1] > 5
    assert tempered[0] == pytest.approx(1.0) and tempered[1] == 0.0
    assert set(GRID_POOL_FORMS) > set(POOL_FORMS) and any(f.tempered for f in GRID_POOL_FORMS.values())
    assert not any(f.tempered for f in POOL_FORMS.values())  # the inverse-LQR pool's forms are as they were


def test_a_known_end_is_read_where_the_hand_is_batch_and_sample_by_sample(dataset, plain):
    """``Episode.ended`` on a reach cut while the hand still moves: only the last row moves,
    to the pool's score there plus the stopping point, and the served posterior told
    ``end_reach`` agrees with the batch path."""
    arrival = Arrival(stop_spread_m=0.03)
    model = with_weights(plain, CueWeights(model_weight=0.7, coef=COEF, arrival=arrival))
    moved = 0
    for e in dataset.split("test")[:4]:
        goals = dataset.goals_of(e)
        cut = dataclasses.replace(e, t=e.t[: int(0.85 * len(e.t))], hand=e.hand[: int(0.85 * len(e.t))])
        P = model.predict_proba(cut, goals)
        Q = model.predict_proba(dataclasses.replace(cut, ended=True), goals)
        np.testing.assert_array_equal(Q[:-1], P[:-1])
        post = model.new_posterior(goals)
        for p, t in zip(cut.hand, cut.t):
            post.update(p, t)
        post.end_reach()
        np.testing.assert_allclose(post.probabilities, Q[-1], rtol=0, atol=1e-12)
        if not np.array_equal(P[-1], Q[-1]):
            moved += 1
            stop = -0.5 * np.sum((goals.positions - cut.hand[-1]) ** 2, axis=1) / 0.03 ** 2
            z = np.log(P[-1]) + stop
            np.testing.assert_allclose(Q[-1], np.exp(z - logsumexp(z)), rtol=0, atol=1e-9)
    assert moved >= 1
