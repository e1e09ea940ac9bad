"""Handover behaviour: the pure takeover choice and the state machine on the real MuJoCo arm."""
from __future__ import annotations

import numpy as np
import pytest

from intentd.sim_bridge.handover import (
    HandoverBehaviour,
    HandoverConfig,
    HandoverPrediction,
    TakeoverChoice,
    capture_probability,
    choose_takeover,
    compare_with_baseline,
    distance_to_path,
    needs_replan,
    run_episode,
)
from intentd.sim_bridge.robot import Robot

GOALS = ("yellow", "black", "red", "green")
# Mitra's geometry: {yellow, green} 1.15 m and {black, red} 0.95 m from the user, symmetric.
POSITIONS = np.array([[-0.45, 1.06, 0.0], [-0.30, 0.90, 0.0], [0.30, 0.90, 0.0], [0.45, 1.06, 0.0]])
REST = np.array([0.0, 0.20, 0.10])
FORECAST_DT = 1 / 30
FORECAST_STEPS = 40
REACH_TIME = 1.6


def reach(goal: int, t: np.ndarray, duration: float = REACH_TIME) -> np.ndarray:
    """A minimum-jerk reach from rest to just above a goal, lifted over the table."""
    s = np.clip(t / duration, 0.0, 1.0)[:, None]
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    p = REST + (POSITIONS[goal] + [0, 0, 0.03] - REST) * s
    p[:, 2] += 0.12 * np.sin(np.pi * s[:, 0])
    return p


def hand_samples(goal: int) -> tuple[np.ndarray, np.ndarray]:
    times = np.arange(0.0, REACH_TIME + 1e-9, 1 / 30)
    return times, reach(goal, times)


def scripted_predictions(belief, sigma: float | None = None):
    """One prediction per new hand sample; ``belief(progress) -> (G,)`` probabilities.

    Each goal's forecast is the minimum-jerk reach to that goal (for the true goal, the real future);
    with ``sigma`` (m) every point carries the isotropic covariance ``sigma^2 I``.
    """
    def source(k: int, t_k: float, position: np.ndarray):
        future = t_k + FORECAST_DT * np.arange(FORECAST_STEPS)  # row 0: now
        means = np.stack([reach(g, future) for g in range(len(GOALS))])
        cov = None if sigma is None else np.broadcast_to(sigma**2 * np.eye(3), means.shape + (3,)).copy()
        return HandoverPrediction(t=t_k, goal_ids=GOALS, probabilities=belief(t_k / REACH_TIME), means=means,
                                  dt=FORECAST_DT, cov=cov)

    return source


def confident_in(goal: int, by: float = 0.15):
    def belief(progress: float) -> np.ndarray:
        p = min(0.97, 0.25 + 0.75 * progress / by)
        probs = np.full(len(GOALS), (1 - p) / (len(GOALS) - 1))
        probs[goal] = p
        return probs

    return belief


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.load()


# ---------------------------------------------------------------- pure functions


def test_choose_takeover_earliest_on_time_point() -> None:
    path = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], axis=1)
    hand_times = np.linspace(0.1, 1.1, 11)
    robot_times = np.full(11, 0.6)  # the robot needs 0.6 s anywhere
    c = choose_takeover(path, hand_times, robot_times, margin=0.15)
    # first k with 0.6 + 0.15 <= 0.1 + 0.1 k  ->  k = 7 (0.8 >= 0.75)
    assert c.index == 7 and c.on_time
    np.testing.assert_allclose(c.point, [0.7, 0, 0])
    assert c.hand_time == pytest.approx(0.8) and c.robot_time == pytest.approx(0.6)
    # A larger margin moves the point later along the path.
    assert choose_takeover(path, hand_times, robot_times, margin=0.35).index == 9


def test_choose_takeover_skips_unreachable_and_falls_back_late() -> None:
    path = np.stack([np.linspace(0, 1, 5), np.zeros(5), np.zeros(5)], axis=1)
    hand_times = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    robot_times = np.array([0.0, np.inf, 0.1, 2.0, 3.0])
    c = choose_takeover(path, hand_times, robot_times, margin=0.15)
    assert c.index == 2 and c.on_time  # index 0 fails the margin, index 1 is unreachable
    late = choose_takeover(path, hand_times, np.array([5.0, 5.0, 5.0, 5.0, np.inf]), margin=0.15)
    assert late.index == 3 and not late.on_time  # the last reachable point
    assert choose_takeover(path, hand_times, np.full(5, np.inf), margin=0.0) is None
    with pytest.raises(ValueError, match="shapes disagree"):
        choose_takeover(path, hand_times[:3], robot_times, 0.1)


def test_choose_takeover_only_among_admissible_points() -> None:
    path = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], axis=1)
    hand_times = np.linspace(0.1, 1.1, 11)
    robot_times = np.full(11, 0.6)
    covered = np.arange(11) >= 9
    c = choose_takeover(path, hand_times, robot_times, margin=0.15, admissible=covered)
    assert c.index == 9 and c.on_time  # index 7 would be on time, but is not covered
    late = choose_takeover(path, hand_times, np.full(11, 5.0), margin=0.15, admissible=np.arange(11) <= 4)
    assert late.index == 4 and not late.on_time  # the last admissible reachable point
    assert choose_takeover(path, hand_times, robot_times, 0.15, admissible=np.zeros(11, bool)) is None


def test_capture_probability_of_a_gaussian_is_the_chi_square_ball() -> None:
    """An isotropic Gaussian centred on the ball: P(|X| <= r) = chi2_3(r^2 / sigma^2); a second goal
    far away adds nothing but its weight's absence."""
    from scipy.stats import chi2

    sigma, r = np.array([0.01, 0.03, 0.06]), 0.05
    means = np.zeros((2, 3, 3))
    means[1] += 1.0
    cov = (sigma**2)[None, :, None, None] * np.eye(3)[None, None] * np.ones((2, 1, 1, 1))
    p = capture_probability(np.array([0.7, 0.3]), means, cov, np.zeros((3, 3)), r)
    np.testing.assert_allclose(p, 0.7 * chi2.cdf(r**2 / sigma**2, df=3), atol=0.05)
    assert p[0] == pytest.approx(0.7)  # a tight spread: all the MAP goal's mass inside
    zero = capture_probability(np.array([1.0, 0.0]), means, np.zeros_like(cov), np.zeros((3, 3)), r)
    np.testing.assert_allclose(zero, 1.0)  # the current position: no spread at all


def test_spread_rule_plans_on_a_tight_spread_and_waits_on_a_wide_one(robot: Robot) -> None:
    true = GOALS.index("red")
    times, hand = hand_samples(true)
    spread = HandoverConfig(rule="spread", confidence=0.8)
    tight = run_episode(robot, times, hand, GOALS, POSITIONS, "red",
                        predictions=scripted_predictions(confident_in(true), sigma=0.01), config=spread)
    assert tight.success and tight.correct_delivery and not tight.recovered
    assert tight.handover_time < REACH_TIME  # met the hand on its way
    # The same paths and probabilities with a spread wider than the capture ball: never covered.
    wide = run_episode(robot, times, hand, GOALS, POSITIONS, "red",
                       predictions=scripted_predictions(confident_in(true), sigma=0.2), config=spread)
    kinds = [e.kind for e in wide.events]
    assert kinds.index("recover") < kinds.index("approach")  # no plan before the hand rested
    assert wide.recovered and wide.handover_time > REACH_TIME
    # No covariance in the predictions: the spread rule has nothing to plan on.
    bare = run_episode(robot, times, hand, GOALS, POSITIONS, "red",
                       predictions=scripted_predictions(confident_in(true)), config=spread)
    assert bare.recovered
    # Unsure between goals whose paths part early: coverage stays below the confidence until late.
    unsure = lambda progress: np.array([0.1, 0.1, 0.7, 0.1])  # noqa: E731
    late = run_episode(robot, times, hand, GOALS, POSITIONS, "red",
                       predictions=scripted_predictions(unsure, sigma=0.01), config=spread)
    assert late.handover_time > tight.handover_time


def test_distance_to_path() -> None:
    path = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0]])
    assert distance_to_path(np.array([0.5, 0.3, 0]), path) == pytest.approx(0.3)
    assert distance_to_path(np.array([1.4, 0.5, 0]), path) == pytest.approx(0.4)
    assert distance_to_path(np.array([-1.0, 0, 0]), path) == pytest.approx(1.0)
    assert distance_to_path(np.array([0.0, 0, 2.0]), path[:1]) == pytest.approx(2.0)


def test_needs_replan_rules() -> None:
    path = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], axis=1)
    here = TakeoverChoice(5, path[5], 1.0, 0.5, True)
    moved_on_path = TakeoverChoice(6, path[6], 1.1, 0.6, True)
    assert needs_replan(None, None, "red", here, path, 0.03)
    assert not needs_replan("red", here, "red", moved_on_path, path, 0.03)  # still on the path
    assert needs_replan("red", here, "green", moved_on_path, path, 0.03)  # MAP switch
    shifted = path + [0, 0.1, 0]
    assert needs_replan("red", here, "red", TakeoverChoice(5, shifted[5], 1.0, 0.5, True), shifted, 0.03)
    late = TakeoverChoice(5, path[5], 1.0, 0.95, False)
    assert needs_replan("red", late, "red", TakeoverChoice(9, path[9], 1.4, 1.0, True), path, 0.03)
    assert not needs_replan("red", here, "red", None, path, 0.03)


def test_prediction_validation() -> None:
    means = np.zeros((4, 5, 3))
    with pytest.raises(ValueError, match="sum to one"):
        HandoverPrediction(0.0, GOALS, np.array([0.5, 0.5, 0.5, 0.5]), means, FORECAST_DT)
    with pytest.raises(ValueError, match="shapes disagree"):
        HandoverPrediction(0.0, GOALS, np.full(4, 0.25), np.zeros((3, 5, 3)), FORECAST_DT)
    with pytest.raises(ValueError, match="dt must be positive"):
        HandoverPrediction(0.0, GOALS, np.full(4, 0.25), means, 0.0)
    with pytest.raises(ValueError, match="covariances"):
        HandoverPrediction(0.0, GOALS, np.full(4, 0.25), means, 0.1, cov=np.zeros((4, 5, 3)))
    p = HandoverPrediction(2.0, GOALS, np.array([0.1, 0.1, 0.7, 0.1]), means, 0.1)
    assert p.map_goal == "red" and p.confidence == pytest.approx(0.7)
    np.testing.assert_allclose(p.forecast_times(), [2.0, 2.1, 2.2, 2.3, 2.4])


# ---------------------------------------------------------------- the state machine on MuJoCo


def test_predictive_handover_beats_the_waiting_baseline(robot: Robot) -> None:
    true = GOALS.index("red")
    times, hand = hand_samples(true)
    res = compare_with_baseline(robot, times, hand, GOALS, POSITIONS, "red",
                                scripted_predictions(confident_in(true)))
    pred, base = res["predict"], res["wait"]
    phases = [e.kind for e in pred.events if e.kind in ("approach", "wait", "carry", "deliver", "done")]
    assert phases == ["approach", "wait", "carry", "deliver", "done"]
    assert pred.success and pred.correct_delivery and pred.delivered_goal == "red"
    assert base.success and base.correct_delivery
    # The robot met the hand before the reach ended; the baseline only after it came to rest.
    assert pred.handover_time < REACH_TIME < base.handover_time
    assert res["time_saved"] == pytest.approx(base.handover_time - pred.handover_time)
    assert res["time_saved"] > 0.5
    # The block physically lies on the table at the red target.
    assert np.linalg.norm(pred.block_position[:2] - POSITIONS[true][:2]) < 0.06
    assert pred.block_position[2] == pytest.approx(robot.block_half_size, abs=3e-3)


def test_takeover_point_lies_on_the_predicted_path(robot: Robot) -> None:
    true = GOALS.index("black")
    times, hand = hand_samples(true)
    res = run_episode(robot, times, hand, GOALS, POSITIONS, "black", predictions=scripted_predictions(confident_in(true)))
    approach = next(e for e in res.events if e.kind == "approach")
    point = np.array(approach.detail["point"])
    assert approach.detail["goal"] == "black"
    assert distance_to_path(point, hand) < 0.01
    grasp = next(e for e in res.events if e.kind == "grasp")
    assert np.linalg.norm(np.array(grasp.detail["hand"]) - point) < HandoverConfig().capture_radius + 0.01
    assert res.correct_delivery


def test_map_switch_replans_and_delivers_to_the_new_goal(robot: Robot) -> None:
    true = GOALS.index("red")
    times, hand = hand_samples(true)

    def belief(progress: float) -> np.ndarray:  # confidently green first, red from 40% on
        goal = GOALS.index("green") if progress < 0.4 else true
        return confident_in(goal, by=0.1)(progress)

    res = run_episode(robot, times, hand, GOALS, POSITIONS, "red", predictions=scripted_predictions(belief))
    approaches = [e.detail["goal"] for e in res.events if e.kind == "approach"]
    assert approaches[0] == "green"
    assert res.replans >= 1 and any(e.kind == "replan" and e.detail["goal"] == "red" for e in res.events)
    assert res.success and res.delivered_goal == "red" and res.correct_delivery


def test_low_confidence_never_plans_and_falls_back_to_the_resting_hand(robot: Robot) -> None:
    true = GOALS.index("red")
    times, hand = hand_samples(true)
    unsure = lambda progress: np.array([0.1, 0.1, 0.7, 0.1])  # below the 0.8 threshold
    strict = run_episode(robot, times, hand, GOALS, POSITIONS, "red", predictions=scripted_predictions(unsure),
                         config=HandoverConfig(recover=False))
    assert not any(e.kind == "approach" for e in strict.events)
    assert strict.final_phase == "missed" and not strict.success and not strict.correct_delivery
    # By default the robot goes to the hand once it rests, as the baseline would.
    fallback = run_episode(robot, times, hand, GOALS, POSITIONS, "red", predictions=scripted_predictions(unsure))
    kinds = [e.kind for e in fallback.events]
    assert kinds.index("recover") < kinds.index("approach") < kinds.index("grasp")
    assert fallback.success and fallback.recovered and fallback.correct_delivery
    assert fallback.handover_time > REACH_TIME  # only after the hand stopped
    # With a lower threshold the same predictions are enough to meet the hand on its way.
    res = run_episode(robot, times, hand, GOALS, POSITIONS, "red", predictions=scripted_predictions(unsure),
                      config=HandoverConfig(threshold=0.6))
    assert res.success and res.correct_delivery and not res.recovered
    assert res.handover_time < fallback.handover_time


def test_wrong_confident_prediction_misses_the_hand_then_recovers(robot: Robot) -> None:
    true = GOALS.index("red")
    times, hand = hand_samples(true)
    wrong = scripted_predictions(confident_in(GOALS.index("yellow")))
    strict = run_episode(robot, times, hand, GOALS, POSITIONS, "red", predictions=wrong,
                         config=HandoverConfig(recover=False))
    assert strict.final_phase == "missed" and not strict.success and strict.handover_time is None
    assert next(e for e in strict.events if e.kind == "approach").detail["goal"] == "yellow"
    res = run_episode(robot, times, hand, GOALS, POSITIONS, "red",
                      predictions=scripted_predictions(confident_in(GOALS.index("yellow"))))
    assert res.recovered and res.success
    # After the fallback the block goes where the hand came to rest, not to the wrong prediction.
    assert res.delivered_goal == "red" and res.correct_delivery


def test_delivery_next_to_the_base_is_reported(robot: Robot) -> None:
    """A goal right beside the base: the lift after the release is clamped (a ``clamped`` event
    after ``done``), and the delivery is still read from where the block came to rest."""
    near = np.array([[-0.2391, 1.1249, 0.05], [-0.12, 0.98, 0.05], [0.1975, 0.9292, 0.05], [0.2391, 1.1249, 0.05]])
    t = np.arange(0.0, 1.2 + 1e-9, 1 / 30)
    s = np.clip(t / 1.2, 0, 1)[:, None]
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    start = np.array([0.12, 0.45, 0.02])
    hand = start + (near[1] - start) * s
    hand[:, 2] += 0.1 * np.sin(np.pi * s[:, 0])

    def source(k, t_k, position):
        future = t_k + FORECAST_DT * np.arange(FORECAST_STEPS)
        u = np.clip(future / 1.2, 0, 1)[:, None]
        u = 10 * u**3 - 15 * u**4 + 6 * u**5
        means = np.stack([start + (g - start) * u for g in near])
        means[:, :, 2] += 0.1 * np.sin(np.pi * u[:, 0])
        return HandoverPrediction(t_k, GOALS, confident_in(1, by=0.2)(t_k / 1.2), means, FORECAST_DT)

    res = run_episode(robot, t, hand, GOALS, near, "black", predictions=source)
    kinds = [e.kind for e in res.events]
    assert "clamped" in kinds[kinds.index("release"):]
    assert res.final_phase == "done" and res.delivered_goal == "black" and res.correct_delivery


def test_behaviour_rejects_bad_configuration(robot: Robot) -> None:
    with pytest.raises(ValueError, match="mode"):
        HandoverBehaviour(robot, GOALS, POSITIONS, mode="teleport")
    with pytest.raises(ValueError, match="positions of shape"):
        HandoverBehaviour(robot, GOALS, POSITIONS[:2])
    with pytest.raises(ValueError, match="takeover rule"):
        HandoverBehaviour(robot, GOALS, POSITIONS, HandoverConfig(rule="guess"))
    with pytest.raises(ValueError, match="confidence"):
        HandoverBehaviour(robot, GOALS, POSITIONS, HandoverConfig(rule="spread", confidence=1.0))


# ---------------------------------------------------------------- with a learnt model


@pytest.fixture(scope="module")
def learnt(small_inverse_lqr):
    return small_inverse_lqr


def test_model_predictions_equal_the_batch_posterior(learnt) -> None:
    from intentd.sim_bridge.handover import predictions_from_model

    data, model = learnt
    episode = data.split("test")[0]
    goals = data.goals_of(episode)
    batch = model.predict_proba(episode, goals)
    source = predictions_from_model(model, goals.ids, goals.positions, forecast_steps=20)
    emitted = 0
    for k, (t, p) in enumerate(zip(episode.t, episode.hand)):
        prediction = source(k, t, p)
        if prediction is None:
            continue
        emitted += 1
        np.testing.assert_allclose(prediction.probabilities, batch[k], atol=1e-12)
        assert prediction.means.shape == (len(goals.ids), 21, 3)
        assert prediction.t <= t  # the newest model-grid state is not in the future
        np.testing.assert_allclose(prediction.probabilities.sum(), 1.0)
    assert emitted >= len(episode.t) // 2


def test_evaluate_episodes_summary(learnt, robot: Robot) -> None:
    from intentd.sim_bridge.handover import evaluate_episodes, predictions_from_model

    data, model = learnt
    episodes = data.split("test")[:3]
    out = evaluate_episodes(robot, episodes, data.goals_of,
                            lambda e, g: predictions_from_model(model, g.ids, g.positions))
    summary = out["summary"]
    assert summary["episodes"] == 3 and len(out["results"]) == 3
    for mode in ("predict", "wait"):
        runs = [r[mode] for r in out["results"]]
        assert summary[mode]["success_rate"] == pytest.approx(np.mean([r.success for r in runs]))
        assert summary[mode]["correct_delivery_rate"] == pytest.approx(np.mean([r.correct_delivery for r in runs]))
    assert summary["wait"]["success_rate"] == 1.0  # the hand always comes to rest within reach
    saved = [r["time_saved"] for r in out["results"] if r["time_saved"] is not None]
    assert summary["median_time_saved_s"] == pytest.approx(np.median(saved))


def test_model_predictions_carry_the_calibrated_spread(learnt) -> None:
    from intentd.sim_bridge.handover import predictions_from_model

    data, model = learnt
    episode = data.split("test")[0]
    goals = data.goals_of(episode)
    seen = []

    def spread(posterior, forecast):
        seen.append(forecast.cov.shape)
        return 4.0 * forecast.cov + 1e-6 * np.eye(3)

    source = predictions_from_model(model, goals.ids, goals.positions, forecast_steps=20, spread=spread)
    plain = predictions_from_model(model, goals.ids, goals.positions, forecast_steps=20)
    for k, (t, p) in enumerate(zip(episode.t, episode.hand)):
        a, b = source(k, t, p), plain(k, t, p)
        if a is None:
            assert b is None
            continue
        assert b.cov is None and a.cov.shape == (len(goals.ids), 21, 3, 3)
        np.testing.assert_array_equal(a.means, b.means)
    assert seen and all(s == (len(goals.ids), 21, 3, 3) for s in seen)
