"""Training: both objectives, guarantees of the seed, file round trip, determinism."""
import numpy as np
import pytest

from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.loader import load_model
from intentd.protocol.modelfile import read_model_file, write_model_file
from intentd.tools.synth import synthesise
from intentd.tools.train import TrainOptions, make_batch, split_for_training, train_inverse_lqr, _evaluate


@pytest.fixture(scope="module")
def handover():
    return synthesise("handover", episodes=240, subjects=6, seed=3)


@pytest.fixture(scope="module")
def trained(handover):
    train, valid = split_for_training(handover)
    opts = TrainOptions(objective="both", steps_trajectory=120, steps_goal=120, progress=False)
    return train_inverse_lqr(handover, train, valid, opts)


def accuracy_at(model, dataset, episodes, fraction):
    hits = []
    for e in episodes:
        gs = dataset.goal_sets[e.goal_set]
        P = model.predict_proba(e, gs)
        frac = (e.t - e.t[0]) / (e.t[-1] - e.t[0])
        i = np.nonzero(frac <= fraction + 1e-9)[0][-1]
        hits.append(np.argmax(P[i]) == gs.index(e.goal))
    return float(np.mean(hits))


def nearest_accuracy_at(dataset, episodes, fraction):
    hits = []
    for e in episodes:
        gs = dataset.goal_sets[e.goal_set]
        frac = (e.t - e.t[0]) / (e.t[-1] - e.t[0])
        i = np.nonzero(frac <= fraction + 1e-9)[0][-1]
        hits.append(np.argmin(np.linalg.norm(gs.positions - e.hand[i], axis=1)) == gs.index(e.goal))
    return float(np.mean(hits))


def test_goal_likelihood_never_ends_worse_than_its_trajectory_start(trained):
    losses = trained.training["final_losses"]
    assert losses["train_goal_loglik"] >= losses["trajectory_start_goal_loglik"]
    assert losses["train_goal_loglik"] > losses["trajectory_start_goal_loglik"] + 0.01  # it did improve


def test_trajectory_likelihood_training_climbs(handover):
    train, valid = split_for_training(handover)
    opts = TrainOptions(objective="trajectory", steps_trajectory=60, progress=False)
    batch = make_batch(handover, train, opts.dt, opts.smoothing)
    from intentd.tools.train import Parameters, data_scales

    start = _evaluate(Parameters.initial(data_scales(batch)), batch, "trajectory", opts.fractions,
                      int(batch.length.max()), opts.dt, False)[0]
    model = train_inverse_lqr(handover, train, valid, opts)
    assert model.training["final_losses"]["train_trajectory_loglik"] > start + 10.0


def test_trained_model_beats_nearest_goal_at_40_and_60_percent(handover, trained):
    test = handover.split("test")
    for f in (0.4, 0.6):
        assert accuracy_at(trained, handover, test, f) > nearest_accuracy_at(handover, test, f) + 0.1


def test_model_file_round_trip_predicts_the_same(tmp_path, handover, trained):
    path = tmp_path / "m.json"
    write_model_file(path, trained.to_dict())
    loaded = load_model(path)
    assert isinstance(loaded, InverseLQRPredictor)
    np.testing.assert_array_equal(loaded.lqr.M, trained.lqr.M)
    assert loaded.horizon == trained.horizon and loaded.prior == trained.prior
    e = handover.split("test")[0]
    gs = handover.goal_sets[e.goal_set]
    np.testing.assert_array_equal(loaded.predict_proba(e, gs), trained.predict_proba(e, gs))
    d = read_model_file(path)
    assert d["kind"] == "inverse-lqr" and d["training"]["objective"] == "both"


def test_training_is_deterministic(handover):
    train, valid = split_for_training(handover)
    opts = TrainOptions(objective="goal", steps_goal=15, batch_size=64, progress=False)
    a = train_inverse_lqr(handover, train[:80], valid[:20], opts)
    b = train_inverse_lqr(handover, train[:80], valid[:20], opts)
    np.testing.assert_array_equal(a.lqr.M, b.lqr.M)
    np.testing.assert_array_equal(a.lqr.Mf, b.lqr.Mf)


def test_trained_parameters_are_well_posed(trained):
    M, Mf = trained.lqr.M, trained.lqr.Mf
    assert np.linalg.eigvalsh(M)[0] > 0
    assert np.linalg.eigvalsh(M[:3, :3])[0] > 0
    assert np.linalg.eigvalsh(Mf)[0] > -1e-9 * np.abs(Mf).max()


def test_posteriors_sum_to_one(handover, trained):
    e = handover.split("test")[1]
    P = trained.predict_proba(e, handover.goal_sets[e.goal_set])
    np.testing.assert_allclose(P.sum(axis=1), 1.0, rtol=1e-12)
    assert np.all(P >= 0)
