"""The grid models' detour anchor (daemon/model/grid_predictor.py, "Detour anchor"): Mitra eq. 9
measured from each person's rest rather than one pooled start, in training, offline and served."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from intentd.daemon.model.grid_predictor import GridGoalModel, GridPosterior
from intentd.daemon.model.mitra_features import raw_features
from intentd.daemon.model.predictor import person_rest_kwargs, running_rests
from intentd.protocol.modelfile import read_model_file, write_model_file
from intentd.tools.train_grid import GridOptions, build_batches, initial_model, person_starts

synth = pytest.importorskip("intentd.tools.synth", reason="needs the synthetic data generator")

SMALL = dict(resolution=(12, 12), extent=None, actions="king8", hidden=(8, 8), steps_trajectory=12, steps_goal=12,
             validate_every=3, progress=False)


def resting_elsewhere(episode, offset):
    """The reach of a person resting ``offset`` (3,) away who reaches the same goal: the offset
    fades from the first sample to none at the end, along a minimum-jerk profile."""
    s = (episode.t - episode.t[0]) / (episode.t[-1] - episode.t[0])
    fade = 1.0 - (10 * s**3 - 15 * s**4 + 6 * s**5)
    return dataclasses.replace(episode, hand=episode.hand + fade[:, None] * np.asarray(offset, dtype=float))


@pytest.fixture(scope="module")
def dataset():
    return synth.synthesise("handover", 40, 4, 0)


@pytest.fixture(scope="module")
def model(dataset):
    train = [e for e in dataset.episodes if e.split == "train"]
    return initial_model("medirl", dataset, train, GridOptions(anchor="person", **SMALL))


def cell_steps(model, n):
    """An offset of ``n`` cells along the grid's lateral axis."""
    return n * model.spec.cell_size[0] * model.spec.lateral


def test_the_detour_is_measured_from_the_cell_of_the_persons_rest(dataset, model):
    """Eq. 9's detour is zero at the start: with a person anchor the detour feature peaks (raw
    ``f_d = 1``) in the cell of the rest given, for every goal; a pooled anchor ignores the rest."""
    goals = dataset.goal_sets["handover"].positions
    first = dataset.episodes[0].hand[0]
    for n in (0, 2, -2):
        rest = first + cell_steps(model, n)
        start = model.detour_start(rest)
        cell = int(model.spec.to_states(rest[None])[0])
        np.testing.assert_allclose(start, model.spec.centres([cell])[0], rtol=0, atol=1e-15)
        f_d = raw_features(model.spec, model.moments, model.velocity_coef, start, goals, model.path_scale)[..., 0]
        np.testing.assert_allclose(f_d[:, cell], 1.0, rtol=0, atol=1e-12)
        assert np.all(f_d <= 1.0 + 1e-12)
    pooled = GridGoalModel.from_dict({**model.to_dict(), "features": {**model.to_dict()["features"], "anchor": "pooled"}})
    assert np.array_equal(pooled.detour_start(first + cell_steps(model, 2)), pooled.start)
    with pytest.raises(ValueError, match="rest"):
        model.detour_start([np.nan, 0.0, 0.0])


def test_a_persons_live_posterior_equals_predict_proba_with_their_running_rest(dataset, model):
    """One posterior over a person's reaches, reset between them, equals ``predict_proba`` with the
    mean first sample of their reaches so far (``running_rests``), row by row; a goal-set reset
    mid-reach (the daemon's replay) does not count the reach's start twice; the rest changes what
    is served (the same reaches each scored as a first reach differ)."""
    goals = dataset.goal_sets["handover"]
    person = [dataclasses.replace(resting_elsewhere(e, cell_steps(model, n)), subject="p")
              for e, n in zip(dataset.episodes[:5], (3, 3, -1, 2, 0))]
    rests = running_rests(person)
    assert all(np.array_equal(k["rest"], r) for k, r in zip(person_rest_kwargs(model, person), rests))
    post = GridPosterior(model, goals)
    moved = 0.0
    for k, e in enumerate(person):
        post.reset()
        rows = np.array([post.update(p, t) for t, p in zip(e.t, e.hand)])
        want = model.predict_proba(e, goals, rest=rests[k])
        np.testing.assert_allclose(rows, want, rtol=0, atol=1e-12)
        moved = max(moved, float(np.abs(want - model.predict_proba(e, goals)).max()))
        if k == 2:  # the goal set "changes" mid-reach: reset over it and replay the reach so far
            post.reset(goals)
            replay = np.array([post.update(p, t) for t, p in zip(e.t, e.hand)])
            np.testing.assert_allclose(replay, want, rtol=0, atol=1e-12)
    assert moved > 1e-3
    np.testing.assert_allclose(post.rest(), np.mean([e.hand[0] for e in person[:-1]], axis=0), rtol=0, atol=1e-15)


def test_training_groups_walks_by_each_persons_rest_cell(dataset, model):
    """People resting in one cell share a batch (one value iteration per step); a person resting
    three cells away gets their own, with their own start; a pooled anchor keeps one."""
    train = [e for e in dataset.episodes if e.split == "train"]
    subjects = sorted({e.subject for e in train})
    away = [resting_elsewhere(e, cell_steps(model, 3)) if e.subject == subjects[0] else e for e in train]
    starts = person_starts(model.spec, "person", model.start, away)
    batches, _ = build_batches(model, dataset, away, (0.5,))
    assert len(batches) == len({s.tobytes() for s in starts.values()}) >= 2
    assert any(np.array_equal(b.start, starts[subjects[0]]) for b in batches)
    pooled_model = initial_model("medirl", dataset, away, GridOptions(anchor="pooled", **SMALL))
    one, _ = build_batches(pooled_model, dataset, away, (0.5,))
    assert len(one) == 1 and np.array_equal(one[0].start, pooled_model.start)


def test_a_person_resting_elsewhere_is_read_from_their_own_rest():
    """Two goals 6 cm apart, 30 cm ahead of where the training person rests; a reward on the detour
    feature alone. A new person resting 6 cm to the side, under the right-hand goal, reaches
    straight for the left one. Measured from the pooled start their path looks like a detour off
    the left goal's line and the model is confidently wrong at 30-60% of the reach; measured from
    their own rest it is the left goal's straight line, and the left goal leads throughout."""
    from intentd.protocol.dataset import Dataset, Episode, GoalSet

    L, d = 0.30, 0.06
    goals = GoalSet("two", ("left", "right"), np.array([[0.0, L, 0.0], [d, L, 0.0]]))
    rng = np.random.default_rng(0)

    def reach(name, start, goal_id, subject):
        t = np.arange(0.0, 0.8, 1 / 60)
        s = t / t[-1]
        path = (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * (goals.position(goal_id) - start)
        return Episode(name, "two", goal_id, t, start + path + rng.normal(0, 1e-3, (len(t), 3)) * [1, 1, 0],
                       subject=subject, split="train")

    train = [reach(f"a{i}", np.zeros(3), goals.ids[i % 2], "A") for i in range(20)]
    new_person = [reach(f"b{i}", np.array([d, 0.0, 0.0]), "left", "B") for i in range(5)]
    dataset = Dataset("two-goals", {"two": goals}, train)
    left = {}
    for anchor in ("person", "pooled"):
        m = initial_model("grid", dataset, train, GridOptions(anchor=anchor, cell_size=0.01, actions="king8",
                                                              speed_profile=False, progress=False))
        m.reward.params[0] = np.array([5.0, 0.0, 0.0, 0.0])  # the detour feature (eq. 9) alone
        rows = []
        for e, context in zip(new_person, person_rest_kwargs(m, new_person)):
            P = m.predict_proba(e, goals, **context)
            rows.append(P[np.round(np.array([0.3, 0.4, 0.5, 0.6]) * (len(e.t) - 1)).astype(int), 0])
        left[anchor] = np.array(rows)
    assert np.all(left["person"] > 0.6), left["person"]
    assert np.all(left["pooled"] < 0.2), left["pooled"]


def test_the_anchor_round_trips_and_is_validated(tmp_path, dataset, model):
    path = tmp_path / "m.json"
    write_model_file(path, model.to_dict())
    loaded = GridGoalModel.from_dict(read_model_file(path))
    assert loaded.anchor == "person"
    d = model.to_dict()
    del d["features"]["anchor"]  # a model file from before the anchor: the pooled start it was trained on
    assert GridGoalModel.from_dict(d).anchor == "pooled"
    d["features"]["anchor"] = "elbow"
    with pytest.raises(ValueError, match="features.anchor"):
        GridGoalModel.from_dict(d)
    with pytest.raises(ValueError, match="anchor"):
        initial_model("medirl", dataset, dataset.episodes[:8], GridOptions(**{**SMALL, "anchor": "elbow"}))
