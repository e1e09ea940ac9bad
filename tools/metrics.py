"""Measures of goal prediction, as the two seed papers report them; pure numpy, no I/O.

Conventions shared by every function here:

- ``proba`` is an (N, L) array: row n is one episode's posterior over a label space of L goal ids
  (the union of the goal sets scored; a goal outside an episode's goal set has probability 0).
  Each row sums to one.
- ``y_true`` is an (N,) integer array: the column of each episode's true goal.
- The MAP goal is the arg max of a row (Gaurav eq. 16). When several goals share the maximum the
  prediction is shared among them: each tied goal is predicted with weight 1/k. This is the
  expectation under a uniformly random tie-break, so a uniform posterior scores the chance rate
  1/G instead of rewarding whichever goal happens to come first in the file.

Sources: Gaurav & Ziebart 2019, section 4.7, Tables 1-2, Fig. 3 (accuracy, macro precision and
recall, log loss of the true goal, against the fraction of the trajectory); Mitra et al., section 4
(accuracy, average accuracy, sensitivity); Brier 1950 (Brier score); Guo et al. 2017, "On
calibration of modern neural networks" (expected calibration error); Broecker & Smith 2007,
"Increasing the reliability of reliability diagrams" (consistency resampling: the ECE a calibrated
predictor would score on the same number of predictions).
"""
from __future__ import annotations

import numpy as np

#: Relative tolerance under which two posterior entries count as tied for the maximum.
TIE_RTOL = 1e-9
#: Probabilities are clipped below at this value before taking logs (as scikit-learn's log_loss
#: did before 1.5): a predictor that gives the true goal exactly 0 costs -log(1e-15) = 34.5 nats.
LOG_LOSS_EPS = 1e-15


def _check(proba: np.ndarray, y_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    proba = np.asarray(proba, dtype=float)
    y_true = np.asarray(y_true)
    if proba.ndim != 2:
        raise ValueError(f"proba must be (N, L), got shape {proba.shape}")
    if y_true.shape != (proba.shape[0],):
        raise ValueError(f"y_true must be ({proba.shape[0]},), got shape {y_true.shape}")
    if not np.issubdtype(y_true.dtype, np.integer):
        raise ValueError(f"y_true must hold integer column indices, got dtype {y_true.dtype}")
    if proba.shape[0] and (y_true.min() < 0 or y_true.max() >= proba.shape[1]):
        raise ValueError(f"y_true indices must lie in [0, {proba.shape[1]})")
    if not np.all(np.isfinite(proba)) or np.any(proba < 0):
        raise ValueError("proba must be finite and non-negative")
    if not np.allclose(proba.sum(axis=1), 1.0, atol=1e-6):
        raise ValueError("each row of proba must sum to one")
    return proba, y_true


def map_weights(proba: np.ndarray) -> np.ndarray:
    """(N, L) prediction weights: 1/k on each of the k goals tied for the row maximum, else 0.

    The MAP goal of Gaurav eq. 16, with ties shared (module docstring). Rows sum to one. Works on
    any finite scores, not only probabilities (the tolerance is relative to the maximum's size).
    """
    proba = np.asarray(proba, dtype=float)
    top = proba.max(axis=1, keepdims=True)
    tied = proba >= top - TIE_RTOL * np.abs(top)
    return tied / tied.sum(axis=1, keepdims=True)


def correct_credit(proba: np.ndarray, y_true: np.ndarray) -> np.ndarray:
    """(N,) credit of each MAP prediction: 1 if the true goal is the unique maximum, 1/k if it is
    one of k tied maxima, 0 otherwise."""
    proba, y_true = _check(proba, y_true)
    return map_weights(proba)[np.arange(len(y_true)), y_true]


def accuracy(proba: np.ndarray, y_true: np.ndarray) -> float:
    """Fraction of episodes whose MAP goal is the true goal (Gaurav Tables 1-2; Mitra section 4:
    "the percentage of correct target prediction among all predictions"), ties shared."""
    return float(np.mean(correct_credit(proba, y_true)))


def confusion_matrix(proba: np.ndarray, y_true: np.ndarray) -> np.ndarray:
    """(L, L) expected confusion counts: C[i, j] = summed weight of predicting j when i is true."""
    proba, y_true = _check(proba, y_true)
    weights = map_weights(proba)
    counts = np.zeros((proba.shape[1], proba.shape[1]))
    np.add.at(counts, y_true, weights)  # row y_true[n] += weights[n]
    return counts


def macro_precision(
    proba: np.ndarray, y_true: np.ndarray, labels: np.ndarray | None = None, *, undefined: str = "zero"
) -> float:
    """Unweighted mean over goals of precision_j = C[j, j] / sum_i C[i, j] (Gaurav Tables 1-2).

    ``labels`` are the columns averaged over; by default the goals that are true for at least one
    episode or predicted for at least one (scikit-learn's default label set).

    A goal never predicted has an undefined precision (0/0). ``undefined="zero"`` counts it as 0,
    scikit-learn's ``zero_division=0``; ``undefined="exclude"`` averages over the predicted goals
    only. The seed appears to count it as 0: in its Table 1 every macro recall below 100% is exactly
    half the accuracy and every macro precision is 50.0, which is what scikit-learn's macro average
    gives over a binary correct/incorrect labelling with the undefined terms counted as 0. This
    module scores the goals themselves, as Table 1's caption describes, and defaults to "zero".
    Returns NaN when no goal is left to average over.
    """
    if undefined not in ("zero", "exclude"):
        raise ValueError(f"undefined must be 'zero' or 'exclude', got {undefined!r}")
    counts = confusion_matrix(proba, y_true)
    labels = _labels(counts, labels)
    predicted = counts.sum(axis=0)[labels]
    hits = np.diag(counts)[labels]
    defined = predicted > 0
    precision = np.divide(hits, predicted, out=np.zeros_like(hits), where=defined)
    if undefined == "exclude":
        precision = precision[defined]
    return float(np.mean(precision)) if precision.size else float("nan")


def macro_recall(proba: np.ndarray, y_true: np.ndarray, labels: np.ndarray | None = None) -> float:
    """Unweighted mean over goals of recall_i = C[i, i] / sum_j C[i, j] (Gaurav Tables 1-2).

    Goals that are never true have an undefined recall and are left out (only goals with at least
    one true episode are averaged, whatever ``labels`` says). NaN when there are no episodes.
    """
    counts = confusion_matrix(proba, y_true)
    labels = _labels(counts, labels)
    truths = counts.sum(axis=1)[labels]
    keep = truths > 0
    if not np.any(keep):
        return float("nan")
    return float(np.mean(np.diag(counts)[labels][keep] / truths[keep]))


def _labels(counts: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    if labels is None:
        return np.flatnonzero((counts.sum(axis=0) > 0) | (counts.sum(axis=1) > 0))
    return np.asarray(labels, dtype=int)


def true_goal_probability(proba: np.ndarray, y_true: np.ndarray) -> np.ndarray:
    """(N,) posterior probability of each episode's true goal, P(g* | s_1:t) (Gaurav eq. 4)."""
    proba, y_true = _check(proba, y_true)
    return proba[np.arange(len(y_true)), y_true]


def mean_true_probability(proba: np.ndarray, y_true: np.ndarray) -> float:
    """Mean of P(g* | s_1:t) over episodes (the "average probability for the true goal" of
    Gaurav section 1)."""
    return float(np.mean(true_goal_probability(proba, y_true)))


def log_loss(proba: np.ndarray, y_true: np.ndarray, eps: float = LOG_LOSS_EPS) -> float:
    """Mean of -log P(g* | s_1:t) in nats, the "logarithmic loss for true goal probability" of
    Gaurav section 4.7 / Fig. 3a,d. Probabilities are clipped below at ``eps`` (LOG_LOSS_EPS)."""
    return float(np.mean(-np.log(np.maximum(true_goal_probability(proba, y_true), eps))))


def brier_score(proba: np.ndarray, y_true: np.ndarray) -> float:
    """Multi-class Brier score (Brier 1950): mean over episodes of sum_j (p_j - [j = g*])^2.

    0 for a perfect predictor, 1 - 1/G for a uniform one over G goals, 2 for a confident wrong one.
    """
    proba, y_true = _check(proba, y_true)
    onehot = np.zeros_like(proba)
    onehot[np.arange(len(y_true)), y_true] = 1.0
    return float(np.mean(np.sum((proba - onehot) ** 2, axis=1)))


#: Equal-width confidence bins of the ECE and of the reliability diagrams (top-label, as Guo et al.).
ECE_BINS = 15
#: The confidence a robot acts on (the handover bridge commits at 0.8): the lead time counts from
#: when the true goal is the MAP goal with at least this probability, and stays so.
LEAD_TIME_CONFIDENCE = 0.8


def reliability(confidence: np.ndarray, credit: np.ndarray, n_bins: int = ECE_BINS) -> dict[str, np.ndarray]:
    """The reliability diagram of the MAP confidence (Guo et al. 2017, section 2) from each
    prediction's confidence ``max_j p_j`` and correctness credit (``correct_credit``): per
    equal-width bin (as in ``expected_calibration_error``) the count, the mean confidence and the
    accuracy (NaN for an empty bin). A calibrated predictor has accuracy = confidence in every bin."""
    confidence = np.asarray(confidence, dtype=float)
    credit = np.asarray(credit, dtype=float)
    bins = np.clip(np.ceil(confidence * n_bins).astype(int) - 1, 0, n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(bins, weights=confidence, minlength=n_bins) / count
        acc = np.bincount(bins, weights=credit, minlength=n_bins) / count
    return {"edges": np.linspace(0.0, 1.0, n_bins + 1), "count": count, "confidence": conf, "accuracy": acc}


def expected_calibration_error(proba: np.ndarray, y_true: np.ndarray, n_bins: int = ECE_BINS) -> float:
    """Expected calibration error of the MAP confidence (Guo et al. 2017, eq. 3).

    Confidence c_n = max_j p_nj, correctness a_n = ``correct_credit``; the confidences are cut
    into ``n_bins`` equal-width bins (0, 1/B], (1/B, 2/B], ... (the first bin also holds 0) and

        ECE = sum_b |B_b| / N * |mean_{n in B_b} a_n - mean_{n in B_b} c_n|.
    """
    if n_bins < 1:
        raise ValueError("n_bins must be at least 1")
    credit = correct_credit(proba, y_true)
    confidence = np.asarray(proba, dtype=float).max(axis=1)
    n = len(credit)
    if n == 0:
        return float("nan")
    bins = np.clip(np.ceil(confidence * n_bins).astype(int) - 1, 0, n_bins - 1)
    gap = np.bincount(bins, weights=credit - confidence, minlength=n_bins)  # sum of (a - c) per bin
    return float(np.sum(np.abs(gap)) / n)  # sum_b |B_b|/N |mean(a - c)| = sum_b |sum(a - c)| / N


#: Draws of the consistency resampling behind ``calibrated_ece``.
CONSISTENCY_DRAWS = 2000


def calibrated_ece(confidence: np.ndarray, n_bins: int = ECE_BINS, n_draws: int = CONSISTENCY_DRAWS,
                   seed: int = 0) -> tuple[float, float]:
    """The ECE that a perfectly calibrated predictor scores with these MAP confidences, as
    (mean, 95th percentile) over ``n_draws`` draws (consistency resampling, Broecker & Smith 2007).

    ECE is biased upwards on a finite test set: with N predictions a calibrated predictor's bin
    accuracies scatter around their confidences by about sqrt(c (1 - c) / |B_b|), so its ECE is
    of order 1 / sqrt(N), not 0. Each draw makes every prediction n correct with probability c_n
    (what calibration means) and scores it as ``expected_calibration_error`` does:

        ECE* = sum_b |sum_{n in B_b} (a*_n - c_n)| / N,   a*_n ~ Bernoulli(c_n).

    An ECE at or below the 95th percentile is consistent with calibration on this many predictions;
    a target below the mean is out of reach of any predictor with these confidences.
    """
    confidence = np.asarray(confidence, dtype=float).ravel()
    n = confidence.size
    if n == 0:
        return float("nan"), float("nan")
    bins = np.clip(np.ceil(confidence * n_bins).astype(int) - 1, 0, n_bins - 1)
    one_hot = np.zeros((n, n_bins))
    one_hot[np.arange(n), bins] = 1.0
    rng = np.random.default_rng(seed)
    chunk = max(1, min(n_draws, 2_000_000 // n))  # bounded memory for large test sets
    scores = []
    for start in range(0, n_draws, chunk):
        hits = (rng.random((min(chunk, n_draws - start), n)) < confidence) - confidence  # a* - c, (m, N)
        scores.append(np.abs(hits @ one_hot).sum(axis=1) / n)  # per bin sum of (a* - c), (m, B)
    scores = np.concatenate(scores)
    return float(scores.mean()), float(np.quantile(scores, 0.95))


def average_accuracy(fractions: np.ndarray, accuracies: np.ndarray) -> np.ndarray:
    """Mitra's average accuracy: at each fraction, the mean of the accuracies from that fraction to
    the end of the task (Mitra section 4, "Average accuracy at a particular instant is the mean of
    accuracies obtained from that time to the end of the task").

    ``fractions`` must be increasing and should end at 1; the mean is taken over the grid given, so
    pass a fine grid (e.g. every 1%) for a value that does not depend on the grid.
    """
    fractions = np.asarray(fractions, dtype=float)
    accuracies = np.asarray(accuracies, dtype=float)
    if fractions.shape != accuracies.shape or fractions.ndim != 1:
        raise ValueError("fractions and accuracies must be equal-length vectors")
    if np.any(np.diff(fractions) <= 0):
        raise ValueError("fractions must be strictly increasing")
    tail_sums = np.cumsum(accuracies[::-1])[::-1]
    return tail_sums / np.arange(len(accuracies), 0, -1)


def sensitivity(credit: np.ndarray) -> np.ndarray:
    """Mitra's sensitivity: the accuracy at each fraction of the total time (Mitra section 4).

    ``credit`` is (N, F): the correctness credit of episode n at fraction f. Returns (F,).
    """
    credit = np.asarray(credit, dtype=float)
    if credit.ndim != 2:
        raise ValueError("credit must be (N, F)")
    return credit.mean(axis=0)


def bootstrap_interval(values: np.ndarray, level: float = 0.95, n_resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` over episodes (Efron & Tibshirani
    1993, ch. 13): resample the N episodes with replacement ``n_resamples`` times, take the
    (1 - level)/2 and (1 + level)/2 quantiles of the resampled means. Fixed ``seed``: the same
    data always give the same interval. With 30 test episodes an accuracy of 0.8 has an interval
    about 0.3 wide, which is what a difference between two methods must beat.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim != 1 or values.size == 0:
        raise ValueError("values must be a non-empty vector")
    if not 0 < level < 1:
        raise ValueError("level must lie in (0, 1)")
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, values.size, (n_resamples, values.size))].mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


def fraction_rows(t: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Index of the last sample with t <= t_0 + f (t_last - t_0), for each fraction f.

    The posterior row a method has produced once it has seen that fraction of the episode's time.
    A sample within 1e-9 of the duration past the cut-off still counts as seen, so that a sample
    lying on the cut-off in exact arithmetic is not lost to rounding (10.4 - 10 > 0.4 in floats).
    """
    t = np.asarray(t, dtype=float)
    elapsed = t - t[0]
    cutoffs = np.asarray(fractions, dtype=float) * elapsed[-1] * (1.0 + 1e-9)
    return np.searchsorted(elapsed, cutoffs, side="right") - 1


def lead_time(t: np.ndarray, proba: np.ndarray, true_index: int, confidence: float = 0.0) -> float:
    """Seconds before the episode's end from which the MAP goal is right and stays right.

    ``proba`` is the (T, G) posterior after each sample at times ``t``. A sample is right when its
    unique MAP goal is the true goal (a tie is not right) with probability >= ``confidence`` (the
    evaluation uses ``LEAD_TIME_CONFIDENCE``: when a robot would act). With i the first sample of
    the final run of right samples, the lead time is t_last - t_i; it is 0 when the last sample is
    not right (the prediction is never ahead of the end). An episode right from its first sample
    scores its whole duration.
    """
    t = np.asarray(t, dtype=float)
    proba = np.asarray(proba, dtype=float)
    if proba.ndim != 2 or proba.shape[0] != t.shape[0]:
        raise ValueError(f"proba must be ({t.shape[0]}, G), got {proba.shape}")
    right = (map_weights(proba)[:, true_index] == 1.0) & (proba[:, true_index] >= confidence)
    wrong = np.flatnonzero(~right)
    if wrong.size == 0:
        return float(t[-1] - t[0])
    if wrong[-1] == len(t) - 1:
        return 0.0
    return float(t[-1] - t[wrong[-1] + 1])


#: The measures computed per method and fraction, in report order.
MEASURES = (
    "accuracy",
    "macro_precision",
    "macro_recall",
    "log_loss",
    "brier",
    "ece",
    "ece_calibrated",
    "mean_p_true",
    "average_accuracy",
    "accuracy_ci_low",
    "accuracy_ci_high",
)


def score_fraction(proba: np.ndarray, y_true: np.ndarray) -> dict[str, float]:
    """Every per-fraction measure except average accuracy (which needs the whole curve)."""
    low, high = bootstrap_interval(correct_credit(proba, y_true))
    return {
        "accuracy": accuracy(proba, y_true),
        "macro_precision": macro_precision(proba, y_true),
        "macro_recall": macro_recall(proba, y_true),
        "log_loss": log_loss(proba, y_true),
        "brier": brier_score(proba, y_true),
        "ece": expected_calibration_error(proba, y_true),
        "ece_calibrated": calibrated_ece(np.asarray(proba, dtype=float).max(axis=1))[0],
        "mean_p_true": mean_true_probability(proba, y_true),
        "accuracy_ci_low": low,
        "accuracy_ci_high": high,
    }
