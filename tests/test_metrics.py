"""Goal-prediction measures against hand-computed cases (perfect, uniform, adversarial predictors;
a known ECE; lead time on a built posterior) and against scikit-learn where both define a value."""
from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.metrics import log_loss as sk_log_loss
from sklearn.metrics import precision_score, recall_score

from intentd.tools import metrics as m

G = 4
Y = np.array([0, 1, 2, 3, 0, 1, 2, 3])


def onehot(index: np.ndarray, n: int = G) -> np.ndarray:
    out = np.zeros((len(index), n))
    out[np.arange(len(index)), index] = 1.0
    return out


def test_perfect_predictor_scores_best_on_every_measure():
    proba = onehot(Y)
    scores = m.score_fraction(proba, Y)
    assert scores == {
        "accuracy": 1.0,
        "macro_precision": 1.0,
        "macro_recall": 1.0,
        "log_loss": 0.0,
        "brier": 0.0,
        "ece": 0.0,
        "ece_calibrated": 0.0,  # sure and right: a calibrated predictor this sure cannot miss
        "mean_p_true": 1.0,
        "accuracy_ci_low": 1.0,
        "accuracy_ci_high": 1.0,
    }


def test_uniform_predictor_scores_chance_with_ties_shared():
    proba = np.full((len(Y), G), 1.0 / G)
    scores = m.score_fraction(proba, Y)
    assert scores["accuracy"] == pytest.approx(0.25)  # not 0.5, which first-index arg max gives here
    assert scores["macro_precision"] == pytest.approx(0.25)
    assert scores["macro_recall"] == pytest.approx(0.25)
    assert scores["log_loss"] == pytest.approx(math.log(4))
    assert scores["brier"] == pytest.approx(1 - 1 / G)
    assert scores["ece"] == pytest.approx(0.0)  # confidence 0.25 and credit 0.25 in every bin
    assert scores["mean_p_true"] == pytest.approx(0.25)


def test_confidently_wrong_predictor_scores_worst():
    proba = onehot((Y + 1) % G)
    scores = m.score_fraction(proba, Y)
    assert scores["accuracy"] == 0.0
    assert scores["macro_precision"] == 0.0
    assert scores["macro_recall"] == 0.0
    assert scores["log_loss"] == pytest.approx(-math.log(m.LOG_LOSS_EPS))
    assert scores["brier"] == pytest.approx(2.0)
    assert scores["ece"] == pytest.approx(1.0)
    assert scores["mean_p_true"] == 0.0


def test_ece_on_hand_computed_bins():
    # two samples at confidence 0.9 (one right, one wrong) -> bin (0.8, 0.9]: |0.5 - 0.9| * 2/4
    # two samples at confidence 0.6, both right -> bin (0.5, 0.6]: |1.0 - 0.6| * 2/4
    proba = np.array([[0.9, 0.1], [0.1, 0.9], [0.6, 0.4], [0.4, 0.6]])
    y = np.array([0, 0, 0, 1])
    assert m.expected_calibration_error(proba, y) == pytest.approx(0.2 + 0.2)
    # one bin only: the gap of the means, |0.75 - 0.75|
    assert m.expected_calibration_error(proba, y, n_bins=1) == pytest.approx(abs(0.75 - 0.75))


def test_undefined_precision_is_zero_or_excluded_as_documented():
    y = np.array([0, 1, 2])
    proba = onehot(np.array([0, 1, 0]), 3)  # goal 2 is never predicted
    assert m.macro_precision(proba, y) == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert m.macro_precision(proba, y, undefined="exclude") == pytest.approx((0.5 + 1.0) / 2)
    assert m.macro_recall(proba, y) == pytest.approx((1.0 + 1.0 + 0.0) / 3)
    with pytest.raises(ValueError, match="undefined"):
        m.macro_precision(proba, y, undefined="nan")


def test_hard_predictions_agree_with_scikit_learn():
    rng = np.random.default_rng(3)
    n, g = 200, 5
    y = rng.integers(0, g, n)
    logits = rng.normal(size=(n, g)) + 2.0 * onehot(y, g)
    proba = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    y_pred = proba.argmax(axis=1)  # continuous draws: no ties
    assert m.accuracy(proba, y) == pytest.approx(np.mean(y_pred == y))
    assert m.macro_precision(proba, y) == pytest.approx(
        precision_score(y, y_pred, average="macro", zero_division=0)
    )
    assert m.macro_recall(proba, y) == pytest.approx(recall_score(y, y_pred, average="macro"))
    assert m.log_loss(proba, y) == pytest.approx(sk_log_loss(y, proba, labels=range(g)))


def test_brier_and_true_probability_on_a_two_goal_case():
    proba = np.array([[0.7, 0.3], [0.2, 0.8]])
    y = np.array([0, 0])
    assert m.brier_score(proba, y) == pytest.approx(((0.3**2 + 0.3**2) + (0.8**2 + 0.8**2)) / 2)
    assert m.mean_true_probability(proba, y) == pytest.approx(0.45)
    assert m.log_loss(proba, y) == pytest.approx(-(math.log(0.7) + math.log(0.2)) / 2)


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="sum to one"):
        m.accuracy(np.array([[0.5, 0.4]]), np.array([0]))
    with pytest.raises(ValueError, match="indices"):
        m.accuracy(np.array([[0.5, 0.5]]), np.array([2]))
    with pytest.raises(ValueError, match="integer"):
        m.accuracy(np.array([[0.5, 0.5]]), np.array([0.0]))
    with pytest.raises(ValueError, match="finite"):
        m.accuracy(np.array([[np.nan, 0.5]]), np.array([0]))


def test_bootstrap_interval_of_an_accuracy_matches_its_binomial_width():
    credit = np.array([1.0] * 24 + [0.0] * 6)  # 80% of 30 episodes
    low, high = m.bootstrap_interval(credit)
    assert low < 0.8 < high
    normal_width = 2 * 1.96 * np.sqrt(0.8 * 0.2 / 30)  # 0.286
    assert abs((high - low) - normal_width) < 0.05
    assert m.bootstrap_interval(credit) == (low, high)  # fixed seed: reproducible
    assert m.bootstrap_interval(np.full(5, 0.25)) == (0.25, 0.25)
    with pytest.raises(ValueError, match="non-empty"):
        m.bootstrap_interval(np.array([]))


def test_average_accuracy_is_the_mean_of_the_remaining_curve():
    fractions = np.array([0.25, 0.5, 0.75, 1.0])
    acc = np.array([0.2, 0.4, 0.9, 1.0])
    expected = [np.mean(acc[i:]) for i in range(4)]
    np.testing.assert_allclose(m.average_accuracy(fractions, acc), expected)
    with pytest.raises(ValueError, match="increasing"):
        m.average_accuracy(fractions[::-1], acc)


def test_sensitivity_is_accuracy_per_fraction():
    credit = np.array([[0.0, 1.0, 1.0], [0.5, 0.0, 1.0]])
    np.testing.assert_allclose(m.sensitivity(credit), [0.25, 0.5, 1.0])


def test_fraction_rows_pick_the_last_sample_seen_including_ones_on_the_cut_off():
    t = 10.0 + np.array([0.0, 0.1, 0.25, 0.4, 1.0])
    rows = m.fraction_rows(t, np.array([0.0, 0.2, 0.4, 0.99, 1.0]))
    np.testing.assert_array_equal(rows, [0, 1, 3, 3, 4])


def test_lead_time_on_a_built_posterior():
    t = np.linspace(0.0, 1.0, 11)
    true = 1
    wrong_row, right_row, tied_row = [0.6, 0.4], [0.3, 0.7], [0.5, 0.5]
    rows = [wrong_row] * 3 + [right_row] + [wrong_row] * 2 + [right_row] * 5  # right from t = 0.6
    assert m.lead_time(t, np.array(rows), true) == pytest.approx(1.0 - 0.6)
    rows_tie = [right_row] * 7 + [tied_row] + [right_row] * 3  # a tie breaks the run: right from 0.8
    assert m.lead_time(t, np.array(rows_tie), true) == pytest.approx(1.0 - 0.8)
    assert m.lead_time(t, np.array([right_row] * 11), true) == pytest.approx(1.0)
    assert m.lead_time(t, np.array([right_row] * 10 + [wrong_row]), true) == 0.0


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402


@st.composite
def posteriors(draw):
    n = draw(st.integers(1, 12))
    g = draw(st.integers(1, 5))
    raw = draw(arrays(float, (n, g), elements=st.floats(0, 1, allow_nan=False)))
    raw = np.round(raw, 1) + 1e-3  # coarse values: ties happen often
    y = draw(arrays(np.int64, n, elements=st.integers(0, g - 1)))
    return raw / raw.sum(axis=1, keepdims=True), y


@settings(max_examples=60, deadline=None)
@given(posteriors(), st.randoms(use_true_random=False))
def test_measures_are_bounded_and_do_not_depend_on_goal_order(case, rnd):
    proba, y = case
    scores = m.score_fraction(proba, y)
    assert 0 <= scores["accuracy"] <= 1 and 0 <= scores["brier"] <= 2 and 0 <= scores["ece"] <= 1
    assert scores["log_loss"] >= 0 and 0 <= scores["mean_p_true"] <= 1
    np.testing.assert_allclose(m.map_weights(proba).sum(axis=1), 1.0)
    order = list(range(proba.shape[1]))
    rnd.shuffle(order)
    relabel = np.argsort(order)  # new column of each old goal
    permuted = m.score_fraction(proba[:, order], relabel[y])
    for key, value in scores.items():
        assert permuted[key] == pytest.approx(value, abs=1e-12), key


def test_lead_time_counts_from_the_confidence_a_robot_acts_on():
    t = np.arange(5) * 0.1
    proba = np.array([[0.3, 0.7], [0.6, 0.4], [0.7, 0.3], [0.85, 0.15], [0.9, 0.1]])
    assert m.lead_time(t, proba, 0) == pytest.approx(0.3)  # right from sample 1 on
    assert m.lead_time(t, proba, 0, confidence=0.8) == pytest.approx(0.1)  # >= 0.8 from sample 3
    assert m.lead_time(t, proba, 0, confidence=0.95) == 0.0  # never confident enough


def test_reliability_bins_match_the_ece():
    rng = np.random.default_rng(3)
    proba = rng.dirichlet(np.ones(4), size=200)
    y = rng.integers(0, 4, 200)
    r = m.reliability(proba.max(axis=1), m.correct_credit(proba, y))
    assert r["count"].sum() == 200 and len(r["count"]) == m.ECE_BINS
    keep = r["count"] > 0
    ece = np.sum(r["count"][keep] / 200 * np.abs(r["accuracy"][keep] - r["confidence"][keep]))
    assert ece == pytest.approx(m.expected_calibration_error(proba, y))


def test_calibrated_ece_is_what_a_calibrated_predictor_scores():
    """Labels drawn from the predicted probabilities (a calibrated predictor by construction) give
    an ECE distributed as calibrated_ece says; an overconfident predictor's ECE lies beyond it."""
    rng = np.random.default_rng(5)
    n, goals = 60, 4
    proba = rng.dirichlet(np.ones(goals) * 0.7, size=n)
    confidence = proba.max(axis=1)
    mean, q95 = m.calibrated_ece(confidence)
    assert 0 < mean < q95 < 1
    # ECE of this predictor on labels drawn from its own posterior, over many test sets
    draws = [m.expected_calibration_error(proba, np.array([rng.choice(goals, p=p) for p in proba]))
             for _ in range(400)]
    assert np.mean(draws) == pytest.approx(mean, abs=0.01)
    assert np.mean(np.array(draws) <= q95) == pytest.approx(0.95, abs=0.03)
    # the bias is of order 1/sqrt(N): four times the predictions, about half the ECE
    assert m.calibrated_ece(np.tile(confidence, 4))[0] == pytest.approx(mean / 2, rel=0.15)
    # right on only 60% of the predictions it is sure of: far beyond the calibrated reference
    sure = np.full(n, 0.95)
    y = (rng.random(n) < 0.6).astype(int)
    assert m.expected_calibration_error(np.stack([sure, 1 - sure], axis=1), 1 - y) > m.calibrated_ece(sure)[1]
