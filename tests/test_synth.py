"""`intentd synth`: deterministic, readable, and human-looking in the ways the docstring promises."""
from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from intentd.protocol.dataset import canonical_files, read_dataset
from intentd.tools import cli
from intentd.tools.synth import (
    HANDOVER_GOALS,
    SCENE_DEFINITIONS,
    _reach_path,
    _subjects,
    minimum_jerk,
    synthesise,
)


@pytest.fixture(scope="module")
def handover():
    return synthesise("handover", 400, 8, seed=3)


@pytest.fixture(scope="module")
def pointing():
    return synthesise("pointing", 300, 6, seed=4)


def nearest_goal(goal_set, point):
    return goal_set.ids[int(np.argmin(np.linalg.norm(goal_set.positions - point, axis=1)))]


def test_same_seed_same_bytes_other_seed_differs():
    a = canonical_files(synthesise("handover", 30, 4, seed=11))
    b = canonical_files(synthesise("handover", 30, 4, seed=11))
    c = canonical_files(synthesise("handover", 30, 4, seed=12))
    assert a == b
    assert a["hand.csv"] != c["hand.csv"] and a["gaze.csv"] != c["gaze.csv"]


def test_command_writes_a_dataset_that_reads_back(tmp_path, capsys):
    out = tmp_path / "pointing"
    code = cli.main(["synth", "--scene", "pointing", "--episodes", "40", "--subjects", "3", "--seed", "5",
                     "--out", str(out)])
    assert code == 0
    assert "40 episodes" in capsys.readouterr().out
    back = read_dataset(out)
    assert canonical_files(back) == canonical_files(synthesise("pointing", 40, 3, seed=5))
    assert all(e.gaze is not None for e in back.episodes)


def test_command_refuses_bad_arguments(tmp_path, capsys):
    assert cli.main(["synth", "--episodes", "0", "--out", str(tmp_path / "x")]) == 2
    assert "at least one episode" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="unknown scene"):
        synthesise("kitchen", 5, 1, seed=0)


def test_hand_is_sampled_at_30_hz_with_jitter_and_drops(handover):
    steps = np.concatenate([np.diff(e.t) for e in handover.episodes])
    assert np.all(steps > 0)
    regular = steps[steps < 1.5 / 30]
    assert abs(np.median(regular) - 1 / 30) < 0.001
    assert 0.001 < np.std(regular) < 0.005  # ~2 ms timing jitter (two captures per step)
    dropped = np.mean(steps > 1.5 / 30)
    assert 0.01 < dropped < 0.05


def test_gaze_is_sampled_at_120_hz_with_blinks(handover):
    steps = np.concatenate([np.diff(e.gaze_t) for e in handover.episodes])
    assert np.all(steps > 0) and abs(np.median(steps) - 1 / 120) < 2e-4
    invalid = [np.isnan(e.gaze).all(axis=1) for e in handover.episodes]
    assert all(np.array_equal(np.isnan(e.gaze).any(axis=1), bad) for e, bad in zip(handover.episodes, invalid))
    assert 0.01 < np.mean(np.concatenate(invalid)) < 0.10

    def longest_run(mask):
        best = run = 0
        for value in mask:
            run = run + 1 if value else 0
            best = max(best, run)
        return best

    runs = [longest_run(bad) for bad in invalid]
    assert max(runs) >= 11  # a 100-150 ms blink spans 12-18 samples
    for e in handover.episodes:  # gaze from slightly before hand onset to its end
        assert e.t[0] - 1.0 < e.gaze_t[0] < e.t[0] and e.gaze_t[-1] <= e.t[-1]


def test_durations_are_human(handover, pointing):
    for ds in (handover, pointing):
        durations = np.array([e.duration for e in ds.episodes])
        assert durations.min() > 0.45 and durations.max() < 2.0
        low, high = np.percentile(durations, [5, 95])
        assert 0.55 < low and high < 1.45
    # Fitts: far targets take longer than near ones, on average.
    far = [e.duration for e in handover.episodes if e.goal in ("yellow", "green")]
    near = [e.duration for e in handover.episodes if e.goal in ("black", "red")]
    assert np.mean(far) > np.mean(near)


def test_reaches_start_at_rest_and_end_near_the_goal(handover, pointing):
    for ds in (handover, pointing):
        rest = np.asarray(ds.extra["synth"]["rest"])
        start = np.array([np.linalg.norm(e.hand[0] - rest) for e in ds.episodes])
        end = np.array([np.linalg.norm(e.hand[-1] - ds.goal_position(e)) for e in ds.episodes])
        assert np.percentile(start, 99) < 0.04
        assert 0.005 < np.median(end) < 0.025  # scattered, about 1-2 cm
        assert np.percentile(end, 99) < 0.05


def test_paths_are_curved(handover):
    lateral = []
    for e in handover.episodes:
        chord = e.hand[-1, :2] - e.hand[0, :2]
        normal = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
        lateral.append(np.max(np.abs((e.hand[:, :2] - e.hand[0, :2]) @ normal)))
    assert np.mean(lateral) > 0.015
    # and lifted over the table
    lift = [np.max(e.hand[:, 2] - np.linspace(e.hand[0, 2], e.hand[-1, 2], len(e.t))) for e in handover.episodes]
    assert np.mean(lift) > 0.02


def test_nearest_goal_is_wrong_early_and_right_at_the_end(handover):
    def accuracy(fraction):
        hits = [nearest_goal(handover.goals_of(e), e.hand[int(round(fraction * (len(e.t) - 1)))]) == e.goal
                for e in handover.episodes]
        return np.mean(hits)

    assert accuracy(0.3) < 0.6
    assert accuracy(1.0) > 0.97


def test_handover_geometry_and_splits(handover):
    goals = handover.goal_sets["handover"]
    assert list(handover.goal_sets) == ["handover"] and goals.ids == ("yellow", "black", "red", "green")
    user = np.zeros(2)
    distance = {g: np.linalg.norm(np.array(HANDOVER_GOALS[g][:2]) - user) for g in goals.ids}
    assert distance["yellow"] == pytest.approx(1.15, abs=1e-3) and distance["black"] == pytest.approx(0.95, abs=1e-3)
    assert distance["green"] == pytest.approx(1.15, abs=1e-3) and distance["red"] == pytest.approx(0.95, abs=1e-3)
    np.testing.assert_allclose(goals.position("yellow") * [-1, 1, 1], goals.position("green"))  # symmetric
    splits = Counter(e.split for e in handover.episodes)
    assert splits == {"train": 280, "valid": 60, "test": 60}
    assert [e.subject for e in handover.episodes[:9]] == [f"s0{k}" for k in range(1, 9)] + ["s01"]
    counts = Counter(e.goal for e in handover.episodes)
    assert set(counts.values()) == {100}  # goals come in shuffled blocks


def test_pointing_test_goals_are_moved(pointing):
    train, test = pointing.goal_sets["pointing"], pointing.goal_sets["pointing-test"]
    assert train.ids == test.ids and len(train.ids) == 10
    assert np.all(np.linalg.norm(train.positions - test.positions, axis=1) > 0.05)
    assert (train.positions[:, 0] < 0).sum() == 5 and (test.positions[:, 0] < 0).sum() == 5
    for e in pointing.episodes:
        assert e.goal_set == ("pointing-test" if e.split == "test" else "pointing")
    assert Counter(e.split for e in pointing.episodes) == {"train": 210, "valid": 45, "test": 45}


def test_gaze_reaches_the_target_before_the_hand_moves(pointing):
    """Balls are far apart in direction, so the gaze during the reach lands on the target."""
    hits = 0
    for e in pointing.episodes:
        during = (e.gaze_t >= e.t[0]) & ~np.isnan(e.gaze[:, 0])
        hits += nearest_goal(pointing.goals_of(e), np.median(e.gaze[during], axis=0)) == e.goal
    assert hits / len(pointing.episodes) > 0.95


def test_some_episodes_look_at_a_distractor_first(pointing):
    looked_away = 0
    for e in pointing.episodes:
        goals = pointing.goals_of(e)
        before = (e.gaze_t < e.t[0]) & ~np.isnan(e.gaze[:, 0])
        distance = np.linalg.norm(e.gaze[before][:, None, :] - goals.positions[None], axis=2)
        close = distance.min(axis=1) < 0.10
        seen = Counter(goals.ids[i] for i in distance.argmin(axis=1)[close])
        looked_away += any(n >= 6 for goal, n in seen.items() if goal != e.goal)  # >= 50 ms
    assert 0.05 < looked_away / len(pointing.episodes) < 0.5


def test_vergence_error_confuses_far_with_near_for_some_subjects(handover):
    """Mitra section 4: gaze on yellow/green lands on black/red for some people, not for all."""
    same_bearing_near = {"yellow": "black", "green": "red"}
    confused_by_subject: Counter = Counter()
    far_by_subject: Counter = Counter()
    for e in handover.episodes:
        if e.goal not in same_bearing_near:
            continue
        during = (e.gaze_t >= e.t[0]) & ~np.isnan(e.gaze[:, 0])
        seen = nearest_goal(handover.goals_of(e), np.median(e.gaze[during], axis=0))
        far_by_subject[e.subject] += 1
        confused_by_subject[e.subject] += seen == same_bearing_near[e.goal]
    rates = np.array([confused_by_subject[s] / far_by_subject[s] for s in far_by_subject])
    assert rates.max() > 0.7 and rates.min() < 0.2  # a habit of some subjects
    near_read_as_far = sum(
        nearest_goal(handover.goals_of(e), np.median(e.gaze[(e.gaze_t >= e.t[0]) & ~np.isnan(e.gaze[:, 0])], axis=0))
        in ("yellow", "green") for e in handover.episodes if e.goal in ("black", "red"))
    assert near_read_as_far < 0.05 * len(handover.episodes)


def test_motor_noise_grows_with_speed():
    """Harris & Wolpert: the velocity perturbation is proportional to the planned speed."""
    scene = SCENE_DEFINITIONS["handover"]
    subject = _subjects(np.random.default_rng(0), 1, scene)[0]
    quiet = replace(subject, motor_noise=0.0)
    start, aim = np.array([0.1, 0.45, 0.02]), np.array([-0.2, 0.93, 0.05])
    low, high = [], []
    for seed in range(20):
        t, noisy = _reach_path(np.random.default_rng(seed), subject, start, aim, 1.0)
        _, clean = _reach_path(np.random.default_rng(seed), quiet, start, aim, 1.0)
        velocity = np.linalg.norm(np.diff(noisy - clean, axis=0), axis=1)
        tau = t[1:]
        low.append(velocity[tau < 0.08].mean())
        high.append(velocity[(tau > 0.4) & (tau < 0.6)].mean())
    speed_ratio = (minimum_jerk(np.array([0.5 + 1e-3])) - minimum_jerk(np.array([0.5])))[0] / (
        minimum_jerk(np.array([0.04 + 1e-3])) - minimum_jerk(np.array([0.04])))[0]
    assert np.mean(high) / np.mean(low) > 0.3 * speed_ratio
