"""Online adaptation: a person's time scale from their completed reaches, bounded and reversible;
the prequential replay predicts every reach before it teaches."""
import math

import numpy as np
import pytest

from intentd.daemon.model.adaptation import AdaptationSettings, TimeScale, stopped_at, teach_reach
from intentd.daemon.model.loader import load_model
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools import prequential
from intentd.tools.bench_zenoh import write_random_model


def test_time_scale_is_a_shrunk_bounded_mean_of_log_ratios():
    scale = TimeScale(AdaptationSettings(prior_reaches=1.0, max_factor=3.0))
    assert scale.factor == 1.0 and scale.warp(5.0, 1.0) == 5.0  # the model as trained, exactly
    assert scale.learn(2.0, 1.0)  # one reach twice as slow: halfway in log space (one pseudo-reach)
    assert scale.factor == pytest.approx(math.sqrt(2.0))
    assert scale.learn(2.0, 1.0)
    assert scale.factor == pytest.approx(2.0 ** (2 / 3))
    np.testing.assert_allclose(scale.warp(np.array([1.0, 3.0]), 1.0), [1.0, 1.0 + 2.0 / 2.0 ** (2 / 3)])
    # one absurd reach moves the estimate by at most log(max_factor) / (n + n0)
    before = math.log(scale.factor)
    assert scale.learn(1e6, 1.0)
    assert math.log(scale.factor) - before <= math.log(3.0) / 4 + 1e-12
    for _ in range(50):
        scale.learn(1e6, 1.0)
    assert scale.factor <= 3.0 + 1e-12  # the bound holds however many absurd reaches
    assert not scale.learn(float("nan"), 1.0) and not scale.learn(1.0, 0.0)
    scale.reset()
    assert scale.factor == 1.0 and scale.reaches == 0


def test_state_round_trip_and_corrupt_states_refused():
    scale = TimeScale()
    scale.learn(0.5, 1.0)
    assert TimeScale.from_dict(scale.to_dict()).factor == scale.factor
    for bad in ({"log_ratio_sum": 5.0, "reaches": 1}, {"log_ratio_sum": "x", "reaches": 1},
                {"log_ratio_sum": 0.0, "reaches": -1}, {"reaches": 2}, [], {"log_ratio_sum": float("nan"), "reaches": 1}):
        with pytest.raises(ValueError):
            TimeScale.from_dict(bad)


def test_a_reach_teaches_only_when_it_stops_at_a_goal():
    goals = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])
    assert stopped_at(goals, [0.49, 0.01, 0.0], 0.15) == 0 and stopped_at(goals, [0.3, 0.3, 0.0], 0.15) is None

    class Expect:  # the model's expected duration: one second per metre
        def expected_duration(self, start, goal):
            return float(np.linalg.norm(goal - start))

    scale = TimeScale()
    assert not teach_reach(scale, Expect(), 0.0, 1.0, [0, 0, 0], [0.3, 0.3, 0.0], goals)
    assert scale.reaches == 0
    assert teach_reach(scale, Expect(), 0.0, 1.0, [0, 0, 0], [0.5, 0.0, 0.0], goals)  # 1 s for 0.5 s expected
    assert scale.factor == pytest.approx(math.sqrt(2.0))


def test_prequential_predicts_each_reach_before_it_teaches(tmp_path):
    model = load_model(write_random_model(tmp_path / "m.json", dt=1 / 30))
    goals = GoalSet("g", ("a", "b", "c"), np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]]))
    rng = np.random.default_rng(0)
    episodes = []
    for k in range(6):
        g = k % 3
        t = 10.0 * k + np.arange(0, 1.2, 1 / 30)
        s = (t - t[0]) / (t[-1] - t[0])
        hand = np.array([0.1, 0.0, 0.2]) + (goals.positions[g] - [0.1, 0.0, 0.2]) * (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None]
        episodes.append(Episode(f"e{k}", "g", goals.ids[g], t, hand + rng.normal(0, 0.001, hand.shape),
                                subject="p" if k % 2 == 0 else "q"))
    dataset = Dataset("d", {"g": goals}, episodes)
    records = prequential.prequential(model, dataset, episodes, [0.4, 1.0])
    assert [r.seen for r in records] == [0, 1, 2, 0, 1, 2]  # per person, in time order
    assert records[0].time_scale == 1.0 and records[1].time_scale != 1.0
    # each reach on the clock learnt from the reaches before it, nothing later
    scale = TimeScale()
    for e in [e for e in episodes if e.subject == "p"]:
        want = model.predict_proba(prequential.warped(e, scale), goals)
        r = next(r for r in records if r.episode == e.episode)
        rows = [int(np.searchsorted(e.t - e.t[0], f * (e.t[-1] - e.t[0]) * (1 + 1e-9), side="right")) - 1 for f in (0.4, 1.0)]
        np.testing.assert_allclose(r.p_true, want[rows, goals.index(e.goal)], rtol=1e-12)
        teach_reach(scale, model, e.t[0], e.t[-1], e.hand[0], e.hand[-1], goals.positions)
    rows = prequential.summary(records, [0.4, 1.0])
    assert [r["reaches"] for r in rows] == [2, 2, 2] and rows[0]["accuracy"] == rows[0]["accuracy_static"]
    assert "| Reaches seen |" in prequential.markdown("m", rows, [0.4, 1.0])[0]


def test_the_end_point_offset_widens_the_spread_only_beyond_the_training_people_s():
    settings = AdaptationSettings(prior_reaches=1.0, stop_radius_m=0.15)
    scale = TimeScale(settings)
    goals, ids = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]), ("a", "b")
    assert scale.goal_spread(0.01, 1e-4) == 0.01  # nothing taught: the model's spread, exactly
    lesson = scale.offset_lesson("s", ids, goals, [0.5, 0.03, 0.04])  # 5 cm beside goal a
    assert lesson[0] == "s/a" and np.sum(np.square(lesson[1])) == pytest.approx(0.0025)
    scale.add_offset(lesson)
    # m = (n0 m_train + q / 3) / (n0 + 1); sigma^2 = sigma_model^2 + max(0, m - m_train)
    m = (1e-4 + 0.0025 / 3) / 2
    assert scale.goal_spread(0.01, 1e-4) == pytest.approx(np.sqrt(0.01 ** 2 + m - 1e-4))
    # a person who ends where the training people did keeps the model's spread
    same = TimeScale(settings)
    for _ in range(5):
        same.add_offset(("s/a", (0.03, 0.0, 0.0)))  # 3e-4 m^2 per axis against 1e-4 per axis x 3
    assert same.goal_spread(0.01, 3e-4) == 0.01
    # a label replaces a reach's lesson; a reset forgets it
    scale.revise_offset(lesson, ("s/a", (0.0, 0.0, 0.0)))
    assert scale.goal_spread(0.0, 1e-4) == 0.0
    scale.reset()
    assert scale.goal_offsets == {} and scale.goal_spread(0.01, 1e-4) == 0.01


def test_offset_state_round_trip_old_states_and_corrupt_offsets():
    settings = AdaptationSettings()
    scale = TimeScale(settings, log_ratio_sum=0.3, reaches=2)
    scale.add_offset(("s/a", (0.03, 0.0, 0.04)))
    again = TimeScale.from_dict(scale.to_dict(), settings)
    assert again.goal_offsets == scale.goal_offsets and again.goal_spread(0.0, 0.0) == scale.goal_spread(0.0, 0.0)
    old = TimeScale.from_dict({"log_ratio_sum": 0.3, "reaches": 2}, settings)  # written before the offsets
    assert old.goal_offsets == {}
    for bad in ({"s/a": [0.0, 0.0, 0.0, 0.0, 0]}, {"s/a": [0.0, 0.0, 0.0, 0.0]}, {"s/a": [1.0, 0.0, 0.0, 0.0, 1]},
                {"s/a": [0.0, 0.0, 0.0, 1.0, 1]}, {"s/a": [0.0, 0.0, 0.0, -1.0, 1]}, [],
                {"s/a": [float("nan"), 0.0, 0.0, 0.0, 1]}, {"s/a": [0.0, 0.0, 0.0, 0.0, True]}):
        with pytest.raises(ValueError):  # malformed, or more than that many bounded reaches can add
            TimeScale.from_dict({"log_ratio_sum": 0.0, "reaches": 0, "goal_offsets": bad}, settings)


def test_per_goal_offsets_are_shrunk_means_of_where_the_person_stops():
    settings = AdaptationSettings(prior_reaches=1.0, stop_radius_m=0.15)
    scale = TimeScale(settings)
    goals, ids = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]), ("a", "b")
    assert scale.goal_offsets_for("s", ids) is None  # nothing taught: the goals as registered
    lesson = scale.offset_lesson("s", ids, goals, [0.53, 0.0, 0.04])
    assert lesson[0] == "s/a" and np.allclose(lesson[1], [0.03, 0.0, 0.04])
    assert scale.offset_lesson("s", ids, goals, [0.3, 0.3, 0.0]) is None  # near no goal
    far = scale.offset_lesson("s", ids, goals, [0.5, 0.5, 0.5], goal=0)  # labelled, clipped
    assert np.isclose(np.linalg.norm(far[1]), 0.15)
    scale.add_offset(lesson)
    scale.add_offset(lesson)
    got = scale.goal_offsets_for("s", ids)
    np.testing.assert_allclose(got, [[0.02, 0.0, 0.04 * 2 / 3], [0.0, 0.0, 0.0]])  # 2 / (n0 + 2)
    assert scale.goal_offsets_for("other", ids) is None  # keyed by goal set
    # a label moves a reach's lesson to another goal
    moved = scale.offset_lesson("s", ids, goals, [0.53, 0.0, 0.04], goal=1)
    scale.revise_offset(lesson, moved)
    got = scale.goal_offsets_for("s", ids)
    np.testing.assert_allclose(got[0], [0.015, 0.0, 0.02])
    assert np.isclose(np.linalg.norm(moved[1]), 0.15)  # 73 cm from the labelled goal: clipped
    np.testing.assert_allclose(got[1], np.asarray(moved[1]) / 2)
    again = TimeScale.from_dict(scale.to_dict(), settings)
    np.testing.assert_array_equal(again.goal_offsets_for("s", ids), got)
    scale.reset()
    assert scale.goal_offsets_for("s", ids) is None


def test_a_posterior_over_shifted_goals_is_the_posterior_of_the_shifted_goal_set(tmp_path):
    model = load_model(write_random_model(tmp_path / "m.json", dt=1 / 30))
    goals = np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]])
    offsets = np.array([[0.0, 0.02, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    t = np.arange(40) / 60.0
    p = np.linspace([0.1, 0.0, 0.2], goals[1] + offsets[1], 40)
    shifted = model.new_posterior(goals)
    shifted.set_goal_offsets(offsets)
    shifted.reset()
    plain = model.new_posterior(goals + offsets)
    for post in (shifted, plain):
        track = model.new_track()
        for i in range(len(t)):
            post.observe(t[i], p[i])
            for _, x in track.push(t[i], p[i]):
                post.update(x)
    np.testing.assert_array_equal(shifted.probabilities, plain.probabilities)
    np.testing.assert_array_equal(shifted.registered_goals, goals)
    read = shifted.goals
    shifted.set_goal_offsets(offsets.copy())  # the same offsets at the next reach onset
    shifted.reset()
    assert shifted.goals is read  # nothing rebuilt
    shifted.set_goal_offsets(None)
    shifted.reset()
    np.testing.assert_array_equal(shifted.goals, goals)
