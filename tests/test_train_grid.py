"""Grid / MEDIRL training (tools/train_grid.py) and the predictor it yields
(daemon/model/grid_predictor.py), on the synthetic handover scene."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from intentd.daemon.model.grid import SPEED_CHORD, SPEED_SHARE
from intentd.daemon.model.grid_predictor import GridGoalModel
from intentd.daemon.model.predictor import GoalPredictor
from intentd.tools.train_grid import (
    GridIRLEstimator,
    GridOptions,
    add_grid_arguments,
    build_batches,
    evaluate,
    fit_grid_model,
    initial_model,
    split_for_training,
    train_grid,
)

synth = pytest.importorskip("intentd.tools.synth", reason="needs the synthetic data generator")

# a fixed grid and action set: one training, no validation sweep of cell and actions
SMALL = dict(resolution=(12, 12), extent=None, actions="mitra5", hidden=(8, 8), steps_trajectory=12, steps_goal=12,
             validate_every=3, progress=False, forecast_spread=False)  # the spread: tests/test_grid_spread.py


@pytest.fixture(scope="module")
def dataset():
    return synth.synthesise("handover", 40, 4, 0)


@pytest.fixture(scope="module")
def trained(dataset):
    train, valid = split_for_training(dataset)
    models = {kind: fit_grid_model(dataset, kind, train, valid, GridOptions(objective="both", **SMALL))
              for kind in ("grid", "medirl")}
    models["grid-speed"] = fit_grid_model(dataset, "grid", train, valid,
                                          GridOptions(objective="both", speed_bins=3, **SMALL))
    return models


def _perturbed(model: GridGoalModel, seed: int) -> None:
    rng = np.random.default_rng(seed)
    model.reward.params = [p + rng.normal(0, 0.3, p.shape) for p in model.reward.params]


@pytest.mark.parametrize("kind,speed_bins", [("grid", 1), ("medirl", 1), ("grid", 3)])
@pytest.mark.parametrize("which", ["trajectory", "goal"])
def test_objective_gradients_match_finite_differences(dataset, kind, speed_bins, which):
    """Both objectives, through features, reward and value iteration, for both rewards."""
    train, _ = split_for_training(dataset)
    opts = GridOptions(speed_bins=speed_bins, **SMALL)
    model = initial_model(kind, dataset, train[:12], opts)
    _perturbed(model, 1)
    batches, _ = build_batches(model, dataset, train[:12], opts.fractions)
    value, grads = evaluate(model, batches, which)
    assert np.isfinite(value)
    # a score alone (validation, reports) is the same number, without the gradient's work
    assert evaluate(model, batches, which, with_grad=False) == (value, None)
    rng = np.random.default_rng(2)
    checked = 0
    eps = 1e-6
    for i, p in enumerate(model.reward.params):
        for idx in [tuple(rng.integers(n) for n in p.shape) for _ in range(3)]:
            old = p[idx]
            p[idx] = old + eps
            fp = evaluate(model, batches, which, with_grad=False)[0]
            p[idx] = old - eps
            fm = evaluate(model, batches, which, with_grad=False)[0]
            p[idx] = old
            fd = (fp - fm) / (2 * eps)
            assert grads[i][idx] == pytest.approx(fd, rel=1e-4, abs=1e-7), (kind, which, i, idx)
            checked += abs(fd) > 1e-6
    assert checked >= 3  # the check is not vacuous


def test_goal_likelihood_does_not_end_below_its_trajectory_start(trained):
    for model in trained.values():
        losses = model.training["final_losses"]
        assert losses["train_goal_loglik"] >= losses["start_train_goal_loglik"] - 1e-12
        assert model.training["objective"] == "both"
        assert model.training["steps"] == {"trajectory": 12, "goal": 12}
    assert trained["grid-speed"].spec.n_speeds == 3


def test_goal_likelihood_guarantee_holds_under_strong_shrinkage(dataset):
    """A strong Gaussian prior makes the goal phase trade goal likelihood for small weights (with
    no validation split, checkpoints are chosen by the penalised training score); the run must
    still not end below its trajectory-likelihood start (Gaurav 3.1, 4.3)."""
    train, _ = split_for_training(dataset)
    opts = GridOptions(objective="both", **{**SMALL, "l2": 3.0, "validate_every": 1})
    model = fit_grid_model(dataset, "grid", train, [], opts)
    losses = model.training["final_losses"]
    assert losses["train_goal_loglik"] >= losses["start_train_goal_loglik"] - 1e-12


def test_goal_likelihood_improves_on_its_start_with_enough_steps(dataset):
    train, valid = split_for_training(dataset)
    model = fit_grid_model(dataset, "grid", train, [], GridOptions(objective="both", **{**SMALL, "steps_goal": 40}))
    losses = model.training["final_losses"]
    assert losses["train_goal_loglik"] > losses["start_train_goal_loglik"] + 1e-3


def test_training_is_deterministic_for_a_seed(dataset):
    train, valid = split_for_training(dataset)
    opts = GridOptions(objective="trajectory", **{**SMALL, "forecast_spread": True})
    a = fit_grid_model(dataset, "medirl", train, valid, opts).to_dict()
    b = fit_grid_model(dataset, "medirl", train, valid, opts).to_dict()
    for d in (a, b):  # how long it took is not part of what was trained
        d["training"].pop("seconds"), d["training"]["cues"].pop("seconds")
        d["training"]["forecast_spread"].pop("seconds"), d["training"]["cross_fitting"].pop("seconds")
    assert "forecast_spread" in a  # the spread is trained, and deterministically
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    # another seed, another reward (the spread, fitted after the reward, is left out here)
    c = fit_grid_model(dataset, "medirl", train, valid, GridOptions(objective="trajectory", **{**SMALL, "seed": 1}))
    assert not np.array_equal(c.reward.params[0], GridGoalModel.from_dict(a).reward.params[0])


def test_predictions_are_distributions_and_incremental_equals_batch(dataset, trained):
    test = dataset.split("test")
    for model in trained.values():
        assert isinstance(model, GoalPredictor)
        for e in test[:3]:
            goals = dataset.goals_of(e)
            P = model.predict_proba(e, goals)
            assert P.shape == (len(e.t), len(goals.ids))
            assert np.allclose(P.sum(axis=1), 1.0) and np.all(P >= 0)
            post = model.new_posterior(goals)
            rows = np.array([post.update(p, t) for p, t in zip(e.hand, e.t)])
            assert np.allclose(rows, P, rtol=0, atol=1e-12)
            assert post.steps > 0
            post.reset()
            assert np.allclose(post.update(e.hand[0], e.t[0]), P[0])


def test_priors_fuse_by_bayes(dataset, trained):
    model = trained["grid"]
    e = dataset.split("test")[0]
    goals = dataset.goals_of(e)
    uniform = model.predict_proba(e, goals)
    prior = np.array([0.1, 0.2, 0.3, 0.4])
    fused = model.predict_proba(e, goals, prior=prior)
    expect = uniform * prior
    assert np.allclose(fused, expect / expect.sum(axis=1, keepdims=True))
    rng = np.random.default_rng(0)
    per_sample = rng.uniform(0.05, 1.0, (len(e.t), 4))
    fused_t = model.predict_proba(e, goals, prior=per_sample)
    expect = uniform * per_sample
    assert np.allclose(fused_t, expect / expect.sum(axis=1, keepdims=True))
    post = model.new_posterior(goals)
    rows = np.array([post.update(p, e.t[i], prior=per_sample[i]) for i, p in enumerate(e.hand)])
    assert np.allclose(rows, fused_t, atol=1e-12)
    with pytest.raises(ValueError, match="prior"):
        model.predict_proba(e, goals, prior=np.array([1.0, -1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="prior"):
        model.predict_proba(e, goals, prior=np.ones(3))


def test_model_file_round_trip_through_the_loader(tmp_path, dataset, trained):
    modelfile = pytest.importorskip("intentd.protocol.modelfile")
    loader = pytest.importorskip("intentd.daemon.model.loader")
    e = dataset.split("test")[0]
    goals = dataset.goals_of(e)
    for kind, model in trained.items():
        path = tmp_path / f"{kind}.json"
        modelfile.write_model_file(path, model.to_dict())
        loaded = loader.load_model(path)
        assert isinstance(loaded, GridGoalModel) and loaded.kind == model.kind
        assert loaded.spec.speed_edges == model.spec.speed_edges
        assert np.array_equal(loaded.predict_proba(e, goals), model.predict_proba(e, goals))


def test_from_dict_explains_what_is_wrong(trained):
    good = json.loads(json.dumps(trained["medirl"].to_dict()))
    cases = [
        ({**good, "kind": "grid"}, "needs a linear reward"),
        ({**good, "version": 2}, "version"),
        ({k: v for k, v in good.items() if k != "horizon"}, "missing keys"),
        ({**good, "horizon": 0}, "horizon"),
        ({**good, "lapse": 1.5}, "lapse"),
        ({**good, "features": {**good["features"], "low": [0.0]}}, "features.low"),
        ({**good, "features": {**good["features"], "moments": {**good["features"]["moments"], "speed": [1.0]}}},
         "features.moments.speed"),
        ({**good, "grid": {**good["grid"], "actions": "teleport"}}, "action set"),
        ({**good, "velocity_fit": {"coef": "os.system('true')"}}, "velocity_fit.coef"),
        ({**good, "speed": {**good["speed"], "lapse": 1.0}}, "speed.lapse"),
        ({**good, "grid": {**good["grid"], "speed_chord": 0.0}}, "speed chord"),
        ({**good, "grid": {**good["grid"], "speed_share": 1.5}}, "speed share"),
        ({**good, "grid": {**good["grid"], "speed_share": "a quarter"}}, "grid.speed_share"),
    ]
    assert good["speed"]["lapse"] == GridOptions().speed_lapse > 0
    assert good["grid"]["speed_chord"] == SPEED_CHORD and good["grid"]["speed_share"] == SPEED_SHARE
    # a file written before the share window: the chord's two-point difference
    chord_only = {**good, "grid": {k: v for k, v in good["grid"].items() if k != "speed_share"}}
    older = GridGoalModel.from_dict(chord_only)
    assert older.spec.speed_chord == SPEED_CHORD and older.spec.speed_share is None and older.to_dict() == chord_only
    # a file written before the chord and the lapse: the 0.1 s window and a normal emission
    before = {**good, "grid": {k: v for k, v in good["grid"].items() if k not in ("speed_chord", "speed_share")},
              "speed": {k: v for k, v in good["speed"].items() if k != "lapse"}}
    old = GridGoalModel.from_dict(before)
    assert old.spec.speed_chord is None and old.spec.speed_share is None and old.speed["lapse"] == 0.0
    assert old.to_dict() == before
    for bad, message in cases:
        with pytest.raises(ValueError, match=message):
            GridGoalModel.from_dict(bad)
    assert GridGoalModel.from_dict(good).to_dict() == good


def test_train_grid_hook_uses_the_shared_and_grid_options(dataset):
    parser = argparse.ArgumentParser()
    parser.add_argument("--objective", default="both")
    parser.add_argument("--fractions", default="0.3,0.6")
    parser.add_argument("--seed", type=int, default=0)
    add_grid_arguments(parser.add_argument_group("grid"))
    args = parser.parse_args(["--objective", "trajectory", "--grid-resolution", "10x14", "--grid-extent", "auto",
                              "--grid-steps-trajectory", "4", "--grid-hidden", "6"])
    args.quiet = True
    d = train_grid(dataset, "medirl", args)
    assert d["format"] == "intentd-model" and d["version"] == 1 and d["kind"] == "medirl"
    assert d["grid"]["shape"] == [10, 14]
    assert d["reward"]["hidden"] == [6]
    assert d["training"]["objective"] == "trajectory" and d["training"]["fractions"] == [0.3, 0.6]
    assert d["training"]["dataset"] == dataset.name and d["training"]["seed"] == 0
    assert set(d["velocity_fit"]["table"]) == {"linear", "quadratic", "cubic"}
    help_text = parser.format_help()
    assert all(opt.startswith("--grid-") for opt in parser._option_string_actions
               if opt not in ("-h", "--help", "--objective", "--fractions", "--seed"))
    assert "--grid-lapse" in help_text
    # the command line sweeps on every core; the Python API one candidate at a time unless asked
    assert GridOptions.from_args(args).jobs == 0 and GridOptions().jobs == 1
    assert GridIRLEstimator().get_params()["jobs"] == 1


def test_cli_train_and_bench(tmp_path, dataset):
    from intentd.protocol.dataset import write_dataset
    from intentd.tools.cli import main

    data = tmp_path / "data"
    write_dataset(dataset, data)
    out = tmp_path / "grid.json"
    rc = main(["train", "--kind", "grid", "--data", str(data), "--out", str(out), "--quiet",
               "--grid-resolution", "12x12", "--grid-extent", "auto", "--grid-steps-trajectory", "3",
               "--grid-steps-goal", "3"])
    assert rc == 0
    model = GridGoalModel.from_dict(json.loads(out.read_text()))
    assert model.kind == "grid"
    report = tmp_path / "bench.json"
    rc = main(["bench", "grid", "--json", str(report), "--size", "8x8", "--goals", "2", "--horizon", "10",
               "--repeats", "1", "--samples", "20", "--scaling", "3", "--train-episodes", "0"])
    assert rc == 0
    bench = json.loads(report.read_text())
    assert bench["value_iteration"]["max_abs_difference"] < 1e-9
    assert bench["update"]["max_abs_difference"] < 1e-9
    assert bench["value_iteration"]["ratio"] > 0
    assert [row["goals"] for row in bench["update_by_goals"]] == [3]
    assert bench["update_by_goals"][0]["max_abs_difference"] < 1e-9


def test_estimator_contract(dataset):
    train, valid = split_for_training(dataset)
    est = GridIRLEstimator(kind="grid", objective="trajectory", resolution=(12, 12), extent=None, steps_trajectory=4)
    assert est.get_params()["steps_trajectory"] == 4
    assert not hasattr(est, "model_")
    assert est.fit(train, dataset, valid) is est
    e = dataset.split("test")[0]
    goals = dataset.goals_of(e)
    assert np.array_equal(est.predict_proba(e, goals), est.model_.predict_proba(e, goals))
    assert est.model_.training["steps"]["trajectory"] == 4


def test_served_posterior_without_lapse_is_the_trained_likelihood(dataset, trained):
    """With lapse 0 the predictor's policy product equals the value-difference likelihood the
    objectives train (Mitra eq. 8), so what is trained is what is served."""
    from intentd.daemon.model.grid import trajectory_to_cells, walk_logliks
    from intentd.daemon.model.predictor import normalise_log

    model = GridGoalModel.from_dict(trained["grid-speed"].to_dict())
    model.lapse = 0.0
    model.speed = None  # the walk's likelihood alone: the speed term is not part of the objectives
    model.cues = None  # nor are the kinematic cues pooled in after training
    for e in dataset.split("test")[:3]:
        goals = dataset.goals_of(e)
        P = model.predict_proba(e, goals)
        tab = model.tables(goals, model.detour_start(e.hand[0]))  # a first reach: its own start
        walk = trajectory_to_cells(model.spec, e.hand, e.t)
        # up to the first entry into any goal region (after it, arrival is scored as settling)
        entered = np.flatnonzero(tab["goal_mask"][:, walk.states].any(axis=0))
        last = entered[0] if len(entered) else len(walk.states) - 1
        rows = [n for n in range(len(e.t)) if 0 < walk.steps_at[n] <= min(model.horizon, last)]
        ll = walk_logliks(tab["V"], tab["rewards"], [walk.states] * len(rows), walk.steps_at[rows])
        finite = np.isfinite(ll).any(axis=1)
        assert finite.any()
        assert np.allclose(P[rows][finite], normalise_log(ll[finite]), atol=1e-10)


def test_steps_after_arrival_are_scored_as_settling_motion(dataset, trained):
    model = trained["grid"]
    goals = dataset.goals_of(dataset.split("test")[0])
    tab = model.tables(goals)
    g = 1
    inside = np.flatnonzero(tab["goal_mask"][g])
    state = int(inside[0])
    for a in np.flatnonzero(model.valid[state]):
        term = model.step_loglik(tab, state, int(a), step=3)
        batch = model.step_logliks(tab, [state], [int(a)], first_step=3)[0]
        assert np.allclose(term, batch)
        assert term[g] == pytest.approx(-np.log(model.valid[state].sum()))
        others = [h for h in range(len(goals.ids)) if not tab["goal_mask"][h, state]]
        assert all(term[h] < 0 for h in others)


def _one_bearing_dataset(n: int, seed: int):
    """Minimum-jerk reaches from one start to a near (0.4 m) or a far (0.65 m) goal straight
    ahead, at paces from 0.6 to 1.4 s: the walk over cells is the same for both goals until the
    near one is reached, only the timing tells them apart."""
    from intentd.protocol.dataset import Dataset, Episode, GoalSet

    rng = np.random.default_rng(seed)
    goals = GoalSet("line", ("near", "far"), np.array([[0.0, 0.4, 0.0], [0.0, 0.65, 0.0]]))
    episodes = []
    for i in range(n):
        g = i % 2
        T = rng.uniform(0.6, 1.4) * (1.0 if g == 0 else 1.15)
        t = np.arange(0.0, T + 1e-9, 1 / 30)
        tau = t / T
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        end = goals.positions[g] + np.append(rng.normal(0, 0.005, 2), 0.0)
        hand = s[:, None] * end[None, :] + np.column_stack([rng.normal(0, 0.002, (len(t), 2)), np.zeros(len(t))])
        split = "valid" if i % 5 == 4 else "train"
        episodes.append(Episode(f"e{i:03d}", "line", goals.ids[g], t + 10.0 * i, hand, subject=f"s{i % 5}", split=split))
    return Dataset("one bearing", {"line": goals}, episodes)


def test_the_speed_term_tells_a_near_goal_from_a_far_one_on_the_same_bearing():
    """Near and far goals on one bearing: without the speed term the walk cannot separate them
    before the hand passes the near goal; with the goal-conditioned speed profile (Mitra eq.
    10-11, pace-free) it can, and validation gives the term a positive weight."""
    from intentd.tools.train_grid import select_speed_weight

    data = _one_bearing_dataset(80, 3)
    train, valid = data.split("train"), data.split("valid")
    opts = GridOptions(objective="trajectory", progress=False)
    model = initial_model("grid", data, train, opts)
    weight, scores = select_speed_weight(model, data, valid, (0.3, 0.5, 0.7), opts.speed_weights)
    assert weight > 0 and scores[weight] > scores[0.0] + 0.1

    test = _one_bearing_dataset(40, 4).episodes

    def accuracy(w: float, fraction: float) -> float:
        model.speed["weight"] = w
        hits = []
        for e in test:
            n = int(round(fraction * (len(e.t) - 1)))
            hits.append(int(np.argmax(model.predict_proba(e, data.goal_sets["line"])[n])) == ("near", "far").index(e.goal))
        return float(np.mean(hits))

    for fraction in (0.6, 0.7):
        without, with_speed = accuracy(0.0, fraction), accuracy(weight, fraction)
        assert without <= 0.7, (fraction, without)
        assert with_speed >= 0.9, (fraction, with_speed)
    assert accuracy(weight, 0.5) >= accuracy(0.0, 0.5) + 0.1


def test_the_speed_profile_over_a_chord_is_the_same_at_every_tempo(dataset):
    """The goal-conditioned profile (Mitra eq. 10-11) fitted on the training reaches as recorded
    and also played twice as fast and twice as slow: over the default speed chord the three are
    one profile (the pace-free ratio does not move with the tempo), over the 0.1 s window the
    other tempos read differently and widen its spread; the record says which tempos it saw."""
    train, _ = split_for_training(dataset)
    assert GridOptions().profile_tempos == (1.0,) and GridOptions().speed_chord == SPEED_CHORD
    one = initial_model("medirl", dataset, train, GridOptions(**SMALL))
    three = initial_model("medirl", dataset, train, GridOptions(profile_tempos=(0.5, 1.0, 2.0), **SMALL))
    assert one.spec.speed_chord == SPEED_CHORD
    assert three.velocity["goal_conditioned"]["tempos"] == [0.5, 1.0, 2.0]
    assert one.velocity["goal_conditioned"]["tempos"] == [1.0]
    # on the reach (xi < 1; past its start a knot may have too few samples once, and enough three times)
    reach = np.asarray(one.speed["knots"]) < 1.0
    for key in ("mean", "sd"):
        assert np.allclose(np.asarray(three.speed[key])[reach], np.asarray(one.speed[key])[reach], rtol=1e-9, atol=0)
    one_w = initial_model("medirl", dataset, train, GridOptions(speed_chord=None, **SMALL))
    three_w = initial_model("medirl", dataset, train, GridOptions(speed_chord=None, profile_tempos=(0.5, 1.0, 2.0), **SMALL))
    assert one_w.spec.speed_chord is None
    assert np.mean(three_w.speed["sd"]) > 1.1 * np.mean(one_w.speed["sd"])
    parser = argparse.ArgumentParser()
    add_grid_arguments(parser)
    assert GridOptions.from_args(parser.parse_args(["--grid-profile-tempos", "1,2"])).profile_tempos == (1.0, 2.0)
    assert GridOptions.from_args(parser.parse_args(["--grid-speed-chord", "window"])).speed_chord is None
    assert GridOptions.from_args(parser.parse_args(["--grid-speed-chord", "0.02"])).speed_chord == 0.02
    assert GridOptions().speed_share == SPEED_SHARE and one.spec.speed_share == SPEED_SHARE
    assert GridOptions.from_args(parser.parse_args([])).speed_share == SPEED_SHARE
    assert GridOptions.from_args(parser.parse_args(["--grid-speed-share", "none"])).speed_share is None
    assert GridOptions.from_args(parser.parse_args(["--grid-speed-share", "0.4"])).speed_share == 0.4
    with pytest.raises(SystemExit, match="speed-share"):
        GridOptions.from_args(parser.parse_args(["--grid-speed-share", "0"]))
    with pytest.raises(SystemExit, match="profile-tempos"):
        GridOptions.from_args(parser.parse_args(["--grid-profile-tempos", "0,x"]))
    with pytest.raises(SystemExit, match="speed-chord"):
        GridOptions.from_args(parser.parse_args(["--grid-speed-chord", "-1"]))
    assert GridOptions.from_args(parser.parse_args(["--grid-speed-lapse", "0"])).speed_lapse == 0.0
    with pytest.raises(SystemExit, match="speed-lapse"):
        GridOptions.from_args(parser.parse_args(["--grid-speed-lapse", "1"]))


def test_the_action_set_turns_to_king8_when_reaches_turn_back(dataset):
    """``actions="auto"``: Mitra's forward moves where they express the reaches, eight
    directions where many reaches turn back towards the user."""
    from dataclasses import replace

    from intentd.protocol.dataset import GoalSet

    opts = GridOptions(objective="trajectory", progress=False)
    model = initial_model("grid", dataset, split_for_training(dataset)[0], opts)
    assert model.spec.action_set == "mitra5" and model.training["actions"]["chosen"] == "mitra5"
    line = _one_bearing_dataset(40, 5)
    back = GoalSet("line", ("near", "far"), np.array([[0.0, 0.4, 0.0], [0.05, -0.3, 0.0]]))
    # the far reaches go back towards the user instead, to (0.05, -0.3)
    episodes = [e if e.goal == "near" else replace(e, hand=np.outer(e.hand[:, 1] / 0.65, back.positions[1]))
                for e in line.episodes]
    turned = replace(line, goal_sets={"line": back}, episodes=episodes)
    model = initial_model("grid", turned, turned.split("train"), opts)
    assert model.spec.action_set == "king8" and model.training["actions"]["forward_only_left_out"] > 0.05


# ---------------------------------------------------------------------- the grid sweep
SWEEP = dict(extent=None, steps_trajectory=6, steps_goal=6, validate_every=3, progress=False, forecast_spread=False)


def test_the_sweep_chooses_the_cell_that_tells_the_goals_apart_and_records_it(dataset):
    """Cells of 1.7 x the goal spacing (20 cm here) put neighbouring goals into one absorbing
    region, so the hand cannot tell them apart; spacing / 4 can. The sweep over both cells and
    both action sets must choose the fine cell by the held-out goal log loss (a sweep that kept
    the first, the coarsest, candidate would not), and the file carries every score and the
    choice through a save and load."""
    from intentd.tools.train import validation_log_loss
    from intentd.tools.train_grid import goal_spacing

    train, valid = split_for_training(dataset)
    spacing = goal_spacing(dataset, train)
    assert spacing == pytest.approx(np.hypot(0.2391 - 0.1975, 1.1249 - 0.9292), rel=0.02)
    model = fit_grid_model(dataset, "grid", train, valid, GridOptions(cell_divisors=(0.6, 4.0), **SWEEP))
    sweep = model.training["grid_sweep"]
    rows = sweep["candidates"]
    assert [(r["actions"], r["cell_m"] > 0.1) for r in rows] == [
        ("mitra5", True), ("king8", True), ("mitra5", False), ("king8", False)]
    scored = [r for r in rows if "valid_goal_log_loss" in r]
    coarse = min(r["valid_goal_log_loss"] for r in scored if r["cell_m"] > 0.1)
    fine = min(r["valid_goal_log_loss"] for r in scored if r["cell_m"] < 0.1)
    assert fine < coarse - 0.2, rows
    chosen = sweep["chosen"]
    assert chosen["cell_m"] == pytest.approx(spacing / 4, rel=1e-3)
    assert model.spec.cell_size[0] == pytest.approx(spacing / 4, rel=1e-3)
    assert chosen["actions"] == model.spec.action_set
    assert chosen["valid_goal_log_loss"] == min(r["valid_goal_log_loss"] for r in scored)
    # the recorded score is the kept model's, on the validation reaches, before the cues were
    # pooled into its evidence (step 8 follows the sweep)
    alone = GridGoalModel.from_dict({k: v for k, v in model.to_dict().items() if k != "cues"})
    assert validation_log_loss(alone, dataset, valid, GridOptions().fractions) == pytest.approx(
        chosen["valid_goal_log_loss"], abs=1e-5)
    assert sweep["how"].startswith("chosen on the validation split") and sweep["validation"]["episodes"] == len(valid)
    # a real valid split: the chosen candidate already trained on all the training episodes
    assert sweep["served"]["episodes"] == len(train) and "cell_m" not in sweep["served"]
    assert model.training["episodes"]["valid"] > 0
    assert all(max(r["shape"]) <= sweep["max_side"] for r in rows)
    assert model.training["seconds"] >= sum(r["seconds"] for r in rows) - 0.05
    loaded = GridGoalModel.from_dict(json.loads(json.dumps(model.to_dict())))
    assert loaded.training["grid_sweep"] == json.loads(json.dumps(sweep))
    assert loaded.spec.shape == model.spec.shape and loaded.spec.action_set == model.spec.action_set
    e = valid[0]
    np.testing.assert_allclose(loaded.predict_proba(e, dataset.goals_of(e)), model.predict_proba(e, dataset.goals_of(e)),
                               atol=1e-12)


def test_the_sweep_trains_its_candidates_in_parallel_to_the_same_result(dataset):
    """Two candidates at a time, each in its own process, give what one at a time gives: the same
    candidates and scores, the same choice and the same reward parameters, bit for bit."""
    train, valid = split_for_training(dataset)
    opts = dict(SWEEP, cell_divisors=(0.6, 4.0), hidden=(8,))
    serial = fit_grid_model(dataset, "medirl", train, valid, GridOptions(jobs=1, **opts))
    parallel = fit_grid_model(dataset, "medirl", train, valid, GridOptions(jobs=2, **opts))
    drop = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    a, b = serial.training["grid_sweep"], parallel.training["grid_sweep"]
    assert len(a["candidates"]) == 4 and drop(a["candidates"]) == drop(b["candidates"])
    assert a["chosen"] == b["chosen"]
    # and the candidates really trained elsewhere: in worker processes, never in this one
    assert a["worker_processes"] == 0 and 1 <= b["worker_processes"] <= 2
    assert all(np.array_equal(p, q) for p, q in zip(serial.reward.params, parallel.reward.params))
    e = valid[0]
    np.testing.assert_array_equal(serial.predict_proba(e, dataset.goals_of(e)), parallel.predict_proba(e, dataset.goals_of(e)))


def test_sweep_jobs_never_exceed_the_candidates_and_zero_means_one_per_core():
    import os

    from intentd.tools.train_grid import sweep_jobs

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    assert sweep_jobs(0, 64) == min(cores, 64) and sweep_jobs(0, 1) == 1
    assert sweep_jobs(3, 2) == 2 and sweep_jobs(1, 6) == 1 and sweep_jobs(4, 0) == 1
    with pytest.raises(ValueError, match="jobs must be 0"):
        sweep_jobs(-1, 4)


def test_the_sweep_holds_out_a_person_when_there_is_no_valid_split(dataset):
    """Without validation reaches the sweep validates on one training subject held out whole
    (``held_out_person``), then serves the chosen cell and action set retrained on all the
    training episodes: the same model, to 1e-12, as an explicit-options training on all of them
    (not the candidate trained without the held-out person); with one subject it says it
    trained the defaults."""
    from dataclasses import replace

    from intentd.tools.train import held_out_person

    train, _ = split_for_training(dataset)
    opts = GridOptions(cell_divisors=(4.0, 6.0), actions="mitra5", **SWEEP)
    model = fit_grid_model(dataset, "grid", train, [], replace(opts, forecast_spread=True))
    fit_on, held = held_out_person(train)
    assert len(fit_on) < len(train)
    # the spread is fitted on the held-out person's reaches, by the candidate that never saw them
    assert f"the validation people's {len(held)} reaches" in model.training["forecast_spread"]["how"]
    sweep = model.training["grid_sweep"]
    assert sweep["validation"]["subjects"] == [held[0].subject] and sweep["validation"]["episodes"] == len(held)
    assert "(held-out people)" in sweep["how"]
    served = sweep["served"]
    assert served["episodes"] == len(train) and served["how"].startswith(f"retrained on all {len(train)} training")
    assert model.training["episodes"]["train"] + model.training["episodes"]["train_left_out"] == len(train)
    assert model.training["episodes"]["valid"] == 0
    assert served["cell_m"] == pytest.approx(sweep["chosen"]["cell_m"], abs=1e-6)
    assert served["actions"] == sweep["chosen"]["actions"] == model.spec.action_set
    assert model.training["seconds"] >= sum(r["seconds"] for r in sweep["candidates"]) + served["seconds"] - 0.05
    assert model.training["seconds_final_fit"] == served["seconds"]
    given = fit_grid_model(dataset, "grid", train, [],
                           replace(opts, cell_size=served["cell_m"], actions=served["actions"]))
    assert "grid_sweep" not in given.training and given.spec.shape == model.spec.shape
    candidate = fit_grid_model(dataset, "grid", fit_on, held,
                               replace(opts, cell_size=served["cell_m"], actions=served["actions"]))
    moved = 0.0
    for e in held[:3] + fit_on[:3]:
        goals = dataset.goals_of(e)
        p = model.predict_proba(e, goals)
        np.testing.assert_allclose(p, given.predict_proba(e, goals), atol=1e-12, rtol=0)
        moved = max(moved, float(np.max(np.abs(p - candidate.predict_proba(e, goals)))))
    assert moved > 1e-6  # the candidate trained without the held-out person is another model
    alone = [replace(e, subject="s01") for e in train]
    model = fit_grid_model(dataset, "grid", alone, [], opts)
    assert model.training["grid_sweep"]["how"].startswith("defaults")
    assert model.spec.cell_size[0] == pytest.approx(0.025) and model.spec.action_set == "mitra5"


def test_explicit_cell_and_actions_skip_the_sweep(tmp_path, dataset):
    """``--grid-cell`` and ``--grid-actions`` given: one training at that grid, no sweep; the
    default command line sweeps and writes the sweep into the model file."""
    from intentd.protocol.dataset import write_dataset
    from intentd.tools.cli import main

    data = tmp_path / "data"
    write_dataset(dataset, data)
    steps = ["--quiet", "--grid-steps-trajectory", "3", "--grid-steps-goal", "3"]
    given, swept = tmp_path / "given.json", tmp_path / "swept.json"
    assert main(["train", "--kind", "grid", "--data", str(data), "--out", str(given), *steps,
                 "--grid-cell", "0.04", "--grid-actions", "king8"]) == 0
    model = GridGoalModel.from_dict(json.loads(given.read_text()))
    assert "grid_sweep" not in model.training
    assert model.spec.cell_size[0] == pytest.approx(0.04) and model.spec.action_set == "king8"
    assert main(["train", "--kind", "grid", "--data", str(data), "--out", str(swept), *steps,
                 "--grid-cell-divisors", "3,5", "--grid-actions", "mitra5"]) == 0
    model = GridGoalModel.from_dict(json.loads(swept.read_text()))
    sweep = model.training["grid_sweep"]
    assert [r["actions"] for r in sweep["candidates"]] == ["mitra5", "mitra5"]
    assert sweep["given"] == {"cell_m": None, "resolution": None, "actions": "mitra5"}
    assert model.spec.cell_size[0] == pytest.approx(sweep["chosen"]["cell_m"], abs=1e-6)
    with pytest.raises(SystemExit, match="--grid-cell"):
        main(["train", "--kind", "grid", "--data", str(data), "--out", str(given), "--grid-cell", "-1"])


def test_the_served_speed_term_is_bounded_by_the_model_files_lapse(dataset, trained):
    """The model file's ``speed.lapse`` reaches the per-step speed term: a speed ratio far off
    every goal's profile costs each goal at most ``-weight log(lapse / R)``, where the same model
    without the lapse charges it far more."""
    from intentd.daemon.model.mitra_features import SPEED_RATIO_RANGE

    d = json.loads(json.dumps(trained["medirl"].to_dict()))
    d["speed"]["weight"] = 1.0
    bounded = GridGoalModel.from_dict(d)
    unbounded = GridGoalModel.from_dict({**d, "speed": {k: v for k, v in d["speed"].items() if k != "lapse"}})
    lapse = bounded.speed["lapse"]
    assert lapse == GridOptions().speed_lapse > 0 and unbounded.speed["lapse"] == 0.0
    goals = dataset.goals_of(dataset.split("test")[0])
    u0, v0 = bounded.spec.plane_coords(dataset.split("test")[0].hand[:1])[0]
    terms = {}
    for name, model in (("bounded", bounded), ("unbounded", unbounded)):
        tab = model.tables(goals)
        reach = model.reach_lengths(tab, u0, v0)
        terms[name] = model.speed_terms(tab, reach, u0 + 0.05, v0 + 0.1, 3.9)
    assert np.all(terms["bounded"] >= np.log(lapse / SPEED_RATIO_RANGE) - 1e-12)
    assert np.min(terms["unbounded"]) < np.log(lapse / SPEED_RATIO_RANGE) - 10.0
