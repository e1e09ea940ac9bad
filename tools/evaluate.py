"""``intentd eval``: train every selected method, score it on held-out episodes, write JSON, a
Markdown report and PNG plots.

Protocol (both seeds): at fraction f of an episode's time a method sees the hand (and gaze)
samples with t <= t_first + f (t_last - t_first); its posterior then is the row of the last such
hand sample. The per-fraction scores are computed from a call on the episode cut at that time, so
no method can see the future even by accident; one more call on the whole episode gives the
per-sample posterior for the lead time, the 1%-step accuracy curve and the plots, and the largest
difference between the two at the fractions is reported as a causality check (it must be 0).
An episode is a whole reach, so at 100% its last sample is the reach's known end
(``Episode.ended``, what a sample marked ``reach: "end"`` tells the daemon); the cut at an
earlier fraction is not ended.

Methods are a registry of small factories ``fit(train_episodes, dataset, seed) -> GoalPredictor``
(plus the validation episodes, by keyword, when ``--split`` provides them).
Factories for models built elsewhere import them when called: a method whose code is missing is
reported as unavailable with the reason, and a method that raises is reported as failed; neither
stops the others.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.predictor import GoalPredictor, person_rest_kwargs
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools import forecast_eval, metrics
from intentd.tools.baselines import BASELINES, fuse_prior

DEFAULT_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
#: The accuracy curve (Mitra's sensitivity) and the average accuracy use this grid of fractions.
FINE_FRACTIONS = np.arange(101) / 100.0  # exact: 20 / 100 is the double nearest 0.2
#: A scoring that runs longer says how far it is this often (seconds).
PROGRESS_EVERY_S = 30.0


class MethodUnavailable(RuntimeError):
    """The code a method needs is not installed (yet), or the data lacks what it needs."""


@dataclass(frozen=True)
class Method:
    """A named way to get a trained ``GoalPredictor`` from training episodes.

    ``fit(train_episodes, dataset, seed, valid_episodes=None)``: models with early stopping keep
    the validation episodes for it; the others train on both.
    """

    name: str
    fit: Callable[..., GoalPredictor]
    description: str
    needs_gaze: bool = False
    hand_method: str | None = None  # a "+gaze" method reuses this method's model when it was fitted
    by_default: bool = True  # scored when no methods are named


# ---------------------------------------------------------------------------------------------
# Gaze predictors (Mitra eq. 1, 2) around the gaze pipeline of ``intentd.daemon.gaze``


#: Gaze is averaged down to about this rate before fixation detection (Mitra section 4: 120 Hz
#: gaze averaged over 4 frames to 30 Hz); raw high-rate tracker noise breaks velocity thresholds.
GAZE_RATE_HZ = 30.0


def _gaze_functions():
    try:
        from intentd.daemon.gaze import downsample_average, gaze_prior_at
    except ImportError as exc:
        raise MethodUnavailable(f"needs intentd.daemon.gaze.gaze_prior_at ({exc})") from exc
    return downsample_average, gaze_prior_at


def episode_gaze_prior(episode: Episode, goals: GoalSet, *, rate_hz: float | None = GAZE_RATE_HZ, **options) -> np.ndarray:
    """(T, G) gaze prior (Mitra eq. 1, AFD with a uniform floor) available at each hand sample.

    The gaze is first averaged over blocks of round(gaze rate / ``rate_hz``) frames (none when
    that is 1, or ``rate_hz`` is None); a block is dated by its last frame, so it stays causal.
    """
    if episode.gaze_t is None or episode.gaze is None or len(episode.gaze_t) == 0:
        raise ValueError(f"episode {episode.episode!r} has no gaze samples")
    downsample_average, gaze_prior_at = _gaze_functions()
    gaze_t, gaze = np.asarray(episode.gaze_t, dtype=float), np.asarray(episode.gaze, dtype=float)
    if rate_hz and len(gaze_t) > 1:
        factor = int(round(1.0 / (float(np.median(np.diff(gaze_t))) * rate_hz)))
        if factor > 1:  # fewer frames than a block: no gaze yet, as in the whole-episode call
            gaze_t, gaze = downsample_average(gaze_t, gaze, factor)
    return gaze_prior_at(episode.t, gaze_t, gaze, goals.positions, **options)


def fitted_gaze_options(episodes: list[Episode], dataset: Dataset) -> dict:
    """Gaze settings learnt from training gaze: the viewpoint (head position) that the training
    gaze rays meet at (``estimate_viewpoint``), when depth noise makes it visible, so that test
    fixations are found on directions; {} when the data cannot tell (fixations then use the
    point speed, which works when depth is clean). Per goal set, the one with the most samples."""
    from intentd.daemon.gaze import estimate_viewpoint

    by_set: dict[str, list[np.ndarray]] = {}
    for e in episodes:
        if e.gaze is not None and len(e.gaze):
            by_set.setdefault(e.goal_set, []).append(np.asarray(e.gaze, dtype=float))
    if not by_set:
        return {}
    name = max(by_set, key=lambda n: sum(len(g) for g in by_set[n]))
    viewpoint = estimate_viewpoint(np.concatenate(by_set[name]), dataset.goal_sets[name].positions)
    return {} if viewpoint is None else {"viewpoint": viewpoint}


class GazeOnlyPredictor:
    """Goal posterior from gaze alone: the AFD prior itself (Mitra section 3, "Eye")."""

    kind = "gaze_only"

    def __init__(self, **gaze_options):
        self.gaze_options = gaze_options

    def fit(self, episodes: list[Episode], dataset: Dataset):
        _gaze_functions()  # fail at fit time, not on the first test episode
        self.n_train_episodes_ = len(episodes)  # the AFD prior itself has no parameters
        self.gaze_options = {**fitted_gaze_options(episodes, dataset), **self.gaze_options}
        return self

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        gaze = episode_gaze_prior(episode, goals, **self.gaze_options)
        return fuse_prior(np.log(gaze), prior)


class GazeFusedPredictor:
    """A hand model with the gaze prior fused in by Bayes at every sample (Mitra eq. 2)."""

    def __init__(self, hand_model: GoalPredictor, **gaze_options):
        self.hand_model = hand_model
        self.gaze_options = gaze_options
        self.kind = f"{getattr(hand_model, 'kind', 'model')}+gaze"
        self.anchor = getattr(hand_model, "anchor", None)  # a person-anchored hand model takes the rest

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None,
                      **person) -> np.ndarray:
        gaze = episode_gaze_prior(episode, goals, **self.gaze_options)
        if prior is not None:  # an outside prior multiplies in as well
            gaze = fuse_prior(np.log(gaze), prior)
        return self.hand_model.predict_proba(episode, goals, prior=gaze, **person)


# ---------------------------------------------------------------------------------------------
# The registry


def _baseline(name: str):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        # nothing to select on held-out data: the validation episodes are training data too
        estimator = BASELINES[name]()
        if "random_state" in estimator.get_params():
            estimator.set_params(random_state=seed)
        return estimator.fit(list(train) + list(valid_episodes or []), dataset)

    return fit


def _inverse_lqr(objective: str, **options):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        try:
            from intentd.tools.train import fit_inverse_lqr
        except ImportError as exc:
            raise MethodUnavailable(f"needs intentd.tools.train.fit_inverse_lqr ({exc})") from exc
        return fit_inverse_lqr(train, dataset, objective=objective, seed=seed, valid_episodes=valid_episodes or None,
                               **options)

    return fit


def _grid(kind: str, objective: str = "both", **options):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        try:
            from intentd.tools.train_grid import fit_grid
        except ImportError as exc:
            raise MethodUnavailable(f"needs intentd.tools.train_grid.fit_grid ({exc})") from exc
        # the sweep's candidates in parallel, one process per core (a command, not a library call)
        return fit_grid(train, dataset, kind=kind, objective=objective, seed=seed, valid_episodes=valid_episodes or None,
                        jobs=0, **options)

    return fit


def _generator_oracle(knows: str, tempo_factor: float = 1.0):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        from intentd.tools.generator_oracle import GeneratorOracle

        try:  # it refuses a dataset not written by `intentd synth`
            return GeneratorOracle(knows=knows, tempo_factor=tempo_factor).fit(list(train) + list(valid_episodes or []),
                                                                                dataset)
        except ValueError as exc:
            raise MethodUnavailable(str(exc)) from exc

    return fit


def _reach_shape(**options):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        from intentd.tools.reach_shape_predictor import ReachShapePredictor

        # the validation people stop the fit early and set the temperature
        return ReachShapePredictor(seed=seed, progress=_print_to_stderr, **options).fit(list(train), dataset,
                                                                                      valid_episodes=valid_episodes)

    return fit


def _pooled(*names: str):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        from intentd.tools.pooled_predictor import PooledPredictor

        # the weights are learnt on the validation people, by components that did not train on them
        return PooledPredictor({n: METHODS[n].fit for n in names}, seed=seed,
                               progress=_print_to_stderr).fit(list(train), dataset, valid_episodes=valid_episodes)

    return fit


def _print_to_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _gaze_only(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
    return GazeOnlyPredictor().fit(list(train) + list(valid_episodes or []), dataset)


def _with_gaze(hand_fit):
    def fit(train: list[Episode], dataset: Dataset, seed: int, valid_episodes: list[Episode] | None = None):
        _gaze_functions()  # report a missing gaze pipeline before spending time on training
        return GazeFusedPredictor(hand_fit(train, dataset, seed, valid_episodes=valid_episodes),
                                  **fitted_gaze_options(list(train) + list(valid_episodes or []), dataset))

    return fit


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("nearest_goal", _baseline("nearest_goal"), "nearest goal, hard, ties shared (Gaurav 4.6)"),
        Method("direction", _baseline("direction"), "cosine of displacement to goal direction, fitted softmax"),
        Method("heading_ray", _baseline("heading_ray"), "distance of each goal from the hand's heading ray, fitted softmax"),
        Method("logistic_regression", _baseline("logistic_regression"), "conditional logit on kinematics (Gaurav ref. [8])"),
        Method("markov", _baseline("markov"), "goal-conditioned Markov model, pseudo-counts (Gaurav 2.2)"),
        Method("trajectory_likelihood", _inverse_lqr("trajectory"), "inverse LQR, trajectory likelihood (Gaurav eq. 8)"),
        Method(
            "goal_likelihood",
            _inverse_lqr("both"),
            "inverse LQR, goal likelihood from the trajectory optimum (Gaurav Thm 3.2, 4.3)",
        ),
        Method(
            "goal_likelihood@seed",
            _inverse_lqr("both", hypotheses=12, speed_range=1.0, tail="hold", temperature=1.0),
            "the goal-likelihood recipe before person transfer: 12 hypotheses over the training range, "
            "hypotheses die past their length, no tempering",
        ),
        Method(
            "goal_likelihood@one_scale",
            _inverse_lqr("both", time_scales=1),
            "the goal-likelihood recipe before within-reach time scales: the training scale alone, "
            "the speed spread in the horizon's deviations",
        ),
        Method(
            "goal_likelihood@tempo_stand_ins",
            _inverse_lqr("both", stand_in_sizes=()),
            "the goal-likelihood recipe before the size stand-ins: one training person's cue pool "
            "learns on their reaches at three tempos alone",
        ),
        Method(
            "goal_likelihood@unshrunk",
            _inverse_lqr("both", model_weight_shrink=1.0),
            "the goal-likelihood recipe before the evidence shrink: one training person's cue pool "
            "serves the model weight as fitted on their own reaches",
        ),
        Method(
            "goal_likelihood@stationary",
            _inverse_lqr("both", horizon_mode="stationary"),
            "goal likelihood served with the horizon-free DARE policy",
        ),
        Method("generator_oracle", _generator_oracle("person"),
               "the synthetic generator's own posterior, knowing each person's habits: the ceiling on an "
               "`intentd synth` set for its own people (hand only; scored when named)", by_default=False),
        Method("generator_oracle@new_person", _generator_oracle("population"),
               "the synthetic generator's own posterior for a person it does not know (their habits "
               "marginalised over its population): the ceiling on new people (hand only; scored when named)",
               by_default=False),
        Method("generator_oracle@any_tempo", _generator_oracle("population", tempo_factor=2.0),
               "the generator's posterior for a new person of unknown tempo, from twice as fast to twice as "
               "slow as its population: the ceiling of a model that must serve all of them (hand only; scored "
               "when named)", by_default=False),
        Method("reach_shape", _reach_shape(),
               "the whole reach's shape: a minimum-jerk Gaussian process per goal, its population moments "
               "learnt from the training people, the duration flat in log time (scored when named)",
               by_default=False),
        Method("reach_shape@aim_offset", _reach_shape(aim_offset=True),
               "the reach-shape model with the aim's mean offset from the goal learnt too (scored when named)",
               by_default=False),
        Method("goal_likelihood+reach_shape", _pooled("goal_likelihood", "reach_shape"),
               "the default model and the reach shape in one log-linear pool, its weights learnt on the "
               "validation people by components that did not train on them (scored when named)",
               by_default=False),
        Method("medirl+reach_shape", _pooled("medirl", "reach_shape"),
               "MEDIRL and the reach shape in one log-linear pool, its weights learnt on the validation "
               "people by components that did not train on them (scored when named)", by_default=False),
        Method("gaze_only", _gaze_only, "AFD gaze prior alone (Mitra eq. 1)", needs_gaze=True),
        Method(
            "goal_likelihood+gaze",
            _with_gaze(_inverse_lqr("both")),
            "goal-likelihood inverse LQR fused with the gaze prior (Mitra eq. 2)",
            needs_gaze=True,
            hand_method="goal_likelihood",
        ),
        Method("grid", _grid("grid"), "grid MaxEnt IRL, linear reward, goal likelihood (Gaurav Thm 3.2)"),
        Method("medirl", _grid("medirl"), "deep MaxEnt IRL, MLP reward (Mitra 2.1)"),
        Method("medirl@pooled_anchor", _grid("medirl", anchor="pooled"),
               "MEDIRL before the person anchor: the detour (Mitra eq. 9) from one pooled training start"),
        Method("medirl@time_window", _grid("medirl", speed_chord=None, speed_share=None, profile_tempos=(0.5, 1.0, 2.0),
                                           speed_lapse=0.0),
               "MEDIRL before the speed chord and lapse: speeds over the last 0.1 s, the eq. 10-11 profile "
               "fitted at three tempos, a normal speed emission"),
        Method("medirl@two_point_chord", _grid("medirl", speed_share=None),
               "MEDIRL before the share window: each sample's speed the two-point difference over the chord alone"),
        Method("medirl@no_speed_lapse", _grid("medirl", speed_lapse=0.0),
               "MEDIRL with a normal speed emission, without its lapse (one step's speed cost unbounded)"),
        Method("medirl@unshrunk", _grid("medirl", model_weight_shrink=1.0),
               "MEDIRL before the evidence shrink: one training person's cue pool serves the model weight as "
               "fitted on their own reaches"),
        Method("medirl@no_cues", _grid("medirl", cues=False),
               "MEDIRL's own posterior, without the kinematic cues pooled in (Mitra eq. 2 and 8 alone)"),
        Method("medirl+gaze", _with_gaze(_grid("medirl")), "MEDIRL fused with the gaze prior (Mitra eq. 2)",
               needs_gaze=True, hand_method="medirl"),
    )
}


# ---------------------------------------------------------------------------------------------
# Scoring


@dataclass
class MethodScores:
    """Everything measured for one method on the test episodes."""

    name: str
    measures: dict[str, list[float]]  # measure -> one value per fraction
    lead_times_s: np.ndarray  # (N,) per test episode
    sensitivity: np.ndarray  # accuracy at FINE_FRACTIONS
    causality_gap: float  # max |posterior from the cut episode - row of the whole-episode call|
    fit_seconds: float
    predict_seconds: float
    posteriors: dict[str, np.ndarray] = field(default_factory=dict)  # episode id -> (T, G)
    # (F, N) per fraction and test episode: the MAP confidence and its correctness credit (the
    # reliability diagram's points)
    confidence: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    credit: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    prequential: list | None = None  # tools.prequential records, when asked for and the model adapts

    @cached_property
    def reliability(self) -> dict:
        """:func:`reliability_json` of these scores, computed once: the JSON, the plots and the
        report all read it, and its calibrated reference draws thousands of resamples per fraction."""
        return _reliability_block(self)


@dataclass
class Evaluation:
    train_name: str
    test_name: str
    fractions: list[float]
    n_train: int
    n_test: int
    seed: int
    test_episode_ids: list[str] = field(default_factory=list)
    scores: dict[str, MethodScores] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    folds: "CrossValidation | None" = None  # set when the measures are means over subject folds
    forecast: dict | None = None  # the hand-path forecast block (tools/forecast_eval.py)

    def to_json(self) -> dict:
        """The JSON document of ``intentd eval --json`` (NaN written as null)."""
        doc = {
            "dataset": self.test_name,
            "train_dataset": self.train_name,
            "episodes": {"train": self.n_train, "test": self.n_test},
            "seed": self.seed,
            "fractions": list(self.fractions),
            "methods": {n: s.measures for n, s in self.scores.items()},
            "lead_time_s": {n: lead_time_summary(s.lead_times_s) for n, s in self.scores.items()},
            "lead_time_per_episode_s": {
                n: dict(zip(self.test_episode_ids, s.lead_times_s.tolist())) for n, s in self.scores.items()
            },
            "sensitivity": {"fractions": FINE_FRACTIONS.tolist()}
            | {n: s.sensitivity.tolist() for n, s in self.scores.items()},
            "checks": {n: {"causality_max_abs_diff": s.causality_gap} for n, s in self.scores.items()},
            "timing_s": {n: {"fit": s.fit_seconds, "predict": s.predict_seconds} for n, s in self.scores.items()},
            "reliability": {n: reliability_json(s) for n, s in self.scores.items()},
            "unavailable": dict(self.unavailable),
            "failed": dict(self.failed),
        }
        if self.folds is not None:
            doc["folds"] = self.folds.to_json()
        adapted = {n: s.prequential for n, s in self.scores.items() if s.prequential is not None}
        if adapted:
            from intentd.tools import prequential

            doc["prequential"] = {n: prequential.summary(r, self.fractions) for n, r in adapted.items()}
            doc["prequential_by_subject"] = {n: prequential.summary_by_subject(r, self.fractions)
                                             for n, r in adapted.items()}
        if self.forecast is not None:
            doc["forecast"] = self.forecast
        return _json_safe(doc)


def lead_time_summary(lead_times: np.ndarray) -> dict[str, float]:
    """Median and 10th percentile (the pessimistic tail) of per-episode lead times, seconds, and
    the share of reaches in which the true goal never becomes (and stays) the MAP goal with
    probability >= ``metrics.LEAD_TIME_CONFIDENCE`` before the end (lead time 0)."""
    lead_times = np.asarray(lead_times, dtype=float)
    if lead_times.size == 0:
        return {"median": float("nan"), "p10": float("nan"), "mean": float("nan"), "never": float("nan"),
                "n": 0, "confidence": metrics.LEAD_TIME_CONFIDENCE}
    return {
        "median": float(np.median(lead_times)),
        "p10": float(np.percentile(lead_times, 10)),
        "mean": float(np.mean(lead_times)),
        "never": float(np.mean(lead_times <= 0.0)),
        "n": int(lead_times.size),
        "confidence": metrics.LEAD_TIME_CONFIDENCE,
    }


def reliability_json(scores: MethodScores) -> dict:
    """Per fraction, the reliability diagram's bins (``metrics.reliability``) of one method over all
    its test predictions (pooled over folds), their ECE, and the ECE a calibrated predictor with the
    same confidences scores on as many predictions (``metrics.calibrated_ece``: mean and 95th
    percentile; an ECE at or below the percentile is consistent with calibration). Computed once
    per :class:`MethodScores` (its ``reliability``)."""
    return scores.reliability


def _reliability_block(scores: MethodScores) -> dict:
    if scores.confidence.size == 0:
        return {}
    out = {"bins": metrics.ECE_BINS, "count": [], "confidence": [], "accuracy": [],
           "ece": [], "ece_calibrated": [], "ece_calibrated_q95": []}
    for conf, credit in zip(scores.confidence, scores.credit):
        r = metrics.reliability(conf, credit)
        for key in ("count", "confidence", "accuracy"):
            out[key].append(r[key].tolist())
        gap = np.nan_to_num(r["count"] * (r["accuracy"] - r["confidence"]))  # empty bins: 0
        out["ece"].append(float(np.sum(np.abs(gap)) / len(conf)))
        mean, q95 = metrics.calibrated_ece(conf)
        out["ece_calibrated"].append(mean)
        out["ece_calibrated_q95"].append(q95)
    return out


def calibration_lines(result: Evaluation) -> list[str]:
    """The report's calibration section: per method and fraction, the ECE over all test predictions
    against the ECE a calibrated predictor with the same confidences would score on as many."""
    heads = " | ".join(f"{round(100 * f):d}%" for f in result.fractions)
    lines = ["", "## Calibration against a calibrated predictor's ECE", "",
             f"ECE over all {result.n_test} test episodes (pooled over folds) / the ECE a perfectly calibrated "
             "predictor with the same confidences scores on as many, mean [95th percentile] of "
             f"{metrics.CONSISTENCY_DRAWS} draws (consistency resampling, Broecker & Smith 2007). "
             "ECE is biased upwards on a finite test set; an ECE at or below the percentile (marked *) is "
             "consistent with calibration, and no predictor can be expected below the mean.", "",
             f"| Method | {heads} |", "|---|" + "---|" * len(result.fractions)]
    for name, scores in result.scores.items():
        r = reliability_json(scores)
        if not r:
            continue
        cells = " | ".join(f"{e:.3f}{'*' if e <= q else ''} / {m:.3f} [{q:.3f}]"
                           for e, m, q in zip(r["ece"], r["ece_calibrated"], r["ece_calibrated_q95"]))
        lines.append(f"| {name} | {cells} |")
    return lines


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def cut_episode(episode: Episode, t_end: float) -> Episode:
    """The episode as seen up to time ``t_end``: hand and gaze samples with t <= t_end; ended only
    if the episode is and nothing was cut."""
    n = int(np.searchsorted(episode.t, t_end, side="right"))
    gaze_t = gaze = None
    if episode.gaze_t is not None and episode.gaze is not None:
        m = int(np.searchsorted(episode.gaze_t, t_end, side="right"))
        gaze_t, gaze = episode.gaze_t[:m], episode.gaze[:m]
    return Episode(
        episode.episode, episode.goal_set, episode.goal, episode.t[:n], episode.hand[:n],
        subject=episode.subject, split=episode.split, gaze_t=gaze_t, gaze=gaze,
        ended=episode.ended and n == len(episode.t),
    )


def _checked(proba, episode: Episode, goals: GoalSet, name: str) -> np.ndarray:
    proba = np.asarray(proba, dtype=float)
    expected = (len(episode.t), len(goals.ids))
    if proba.shape != expected:
        raise ValueError(f"{name} returned shape {proba.shape} for episode {episode.episode!r}, expected {expected}")
    if not np.all(np.isfinite(proba)) or np.any(proba < 0) or not np.allclose(proba.sum(axis=1), 1.0, atol=1e-6):
        raise ValueError(f"{name} returned rows that are not probability distributions (episode {episode.episode!r})")
    return proba


def label_space(dataset: Dataset, episodes: list[Episode]) -> tuple[list[str], list[np.ndarray]]:
    """Goal ids scored (first-seen order over the episodes' goal sets) and, per episode, the
    columns its goal set's goals occupy. Macro averages run over goal ids."""
    labels: dict[str, int] = {}
    columns = []
    for e in episodes:
        goals = dataset.goals_of(e)
        columns.append(np.array([labels.setdefault(g, len(labels)) for g in goals.ids]))
    return list(labels), columns


def score_method(
    name: str,
    predictor: GoalPredictor,
    test: Dataset,
    episodes: list[Episode],
    fractions: np.ndarray,
    keep_posteriors: tuple[str, ...] = (),
    log: Callable[[str], None] | None = None,
) -> MethodScores:
    """Score one trained predictor on ``episodes`` at ``fractions`` (module docstring). Each is
    a whole reach, so its last sample is its known end (``Episode.ended``), as a replay that
    marks its reaches tells the daemon; a cut at an earlier fraction is not ended. ``log``
    hears how many episodes are scored, every ``PROGRESS_EVERY_S`` seconds of a long scoring."""
    episodes = [e.whole() for e in episodes]
    labels, columns = label_space(test, episodes)
    n, n_labels = len(episodes), len(labels)
    at_fraction = np.zeros((len(fractions), n, n_labels))
    y_true = np.empty(n, dtype=int)
    grid = np.union1d(FINE_FRACTIONS, fractions)  # Mitra's average starts exactly at each fraction
    grid_credit = np.empty((n, len(grid)))
    lead_times = np.empty(n)
    gap = 0.0
    kept = {}
    started = reported = time.perf_counter()
    # a person-anchored grid model hears each person's rest as a daemon serving the test reaches
    # in order would (the mean first sample of their reaches so far); other methods nothing
    person = person_rest_kwargs(predictor, episodes)
    for k, e in enumerate(episodes):
        goals = test.goals_of(e)
        true = goals.index(e.goal)
        y_true[k] = columns[k][true]
        full = _checked(predictor.predict_proba(e, goals, **person[k]), e, goals, name)
        cut_times = e.t[0] + fractions * (e.t[-1] - e.t[0])
        rows = metrics.fraction_rows(e.t, fractions)
        for f, (t_end, row) in enumerate(zip(cut_times, rows)):
            seen = cut_episode(e, max(t_end, e.t[row]))  # the sample on the cut-off stays in
            last = _checked(predictor.predict_proba(seen, goals, **person[k]), seen, goals, name)[-1]
            gap = max(gap, float(np.max(np.abs(last - full[row]))))
            at_fraction[f, k, columns[k]] = last
        grid_credit[k] = metrics.map_weights(full[metrics.fraction_rows(e.t, grid)])[:, true]
        lead_times[k] = metrics.lead_time(e.t, full, true, metrics.LEAD_TIME_CONFIDENCE)
        if e.episode in keep_posteriors:
            kept[e.episode] = full
        if log is not None and time.perf_counter() - reported > PROGRESS_EVERY_S:
            reported = time.perf_counter()
            log(f"eval: {name}: scored {k + 1} of {n} episodes")
    seconds = time.perf_counter() - started

    measures: dict[str, list[float]] = {m: [] for m in metrics.MEASURES}
    confidence = at_fraction.max(axis=2)
    credit = np.stack([metrics.correct_credit(at_fraction[f], y_true) for f in range(len(fractions))])
    for f in range(len(fractions)):
        for measure, value in metrics.score_fraction(at_fraction[f], y_true).items():
            measures[measure].append(value)
    grid_accuracy = metrics.sensitivity(grid_credit)
    sensitivity = grid_accuracy[np.isin(grid, FINE_FRACTIONS)]
    average = metrics.average_accuracy(grid, grid_accuracy)
    measures["average_accuracy"] = average[np.searchsorted(grid, fractions)].tolist()
    return MethodScores(name, measures, lead_times, sensitivity, gap, 0.0, seconds, kept, confidence, credit)


def evaluate(
    train: Dataset,
    train_episodes: list[Episode],
    test: Dataset,
    test_episodes: list[Episode],
    methods: list[str],
    fractions=DEFAULT_FRACTIONS,
    seed: int = 0,
    valid_episodes: list[Episode] | None = None,
    registry: dict[str, Method] | None = None,
    keep_posteriors: tuple[str, ...] = (),
    log: Callable[[str], None] = lambda line: None,
    prequential: bool = False,
    ablate: bool = False,
    forecast: bool = True,
) -> Evaluation:
    """Fit each method on ``train_episodes`` (and ``valid_episodes``) and score it on ``test_episodes``;
    with ``ablate``, also each inverse-LQR, grid or MEDIRL model re-served with one run-time lever
    undone (``ablations``);
    with ``prequential``, also replay each test person's reaches in order with online adaptation
    (``tools.prequential``) for the methods that adapt."""
    registry = METHODS if registry is None else registry
    fractions = check_fractions(fractions)
    if not train_episodes:
        raise ValueError("no training episodes")
    if not test_episodes:
        raise ValueError("no test episodes")
    unknown = [m for m in methods if m not in registry]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {', '.join(registry)}")
    valid_episodes = list(valid_episodes or [])
    n_train = len(train_episodes) + len(valid_episodes)
    result = Evaluation(train.name, test.name, fractions.tolist(), n_train, len(test_episodes), seed,
                        [e.episode for e in test_episodes])
    has_gaze = all(e.gaze_t is not None and len(e.gaze_t) > 0 for e in test_episodes)
    fitted: dict[str, GoalPredictor] = {}
    scored: dict[str, GoalPredictor] = {}
    for name in methods:
        method = registry[name]
        if method.needs_gaze and not has_gaze:
            result.unavailable[name] = "needs gaze, and some test episodes have none"
            log(f"eval: {name}: unavailable: {result.unavailable[name]}")
            continue
        started = time.perf_counter()
        try:
            if method.hand_method in fitted:  # same data, same seed: the same hand model
                log(f"eval: {name}: the gaze prior fused with the fitted {method.hand_method} model")
                predictor = GazeFusedPredictor(fitted[method.hand_method],
                                               **fitted_gaze_options(train_episodes + valid_episodes, train))
            else:
                log(f"eval: {name}: fitting on {n_train} episodes")
                predictor = method.fit(train_episodes, train, seed, valid_episodes=valid_episodes)
                fitted[name] = predictor
            fit_seconds = time.perf_counter() - started
            if hasattr(predictor, "for_test_set"):  # an oracle of the test set's generator
                try:
                    predictor = predictor.for_test_set(test)
                except ValueError as exc:
                    raise MethodUnavailable(str(exc)) from exc
            log(f"eval: {name}: fitted in {fit_seconds:.1f} s; scoring {len(test_episodes)} episodes")
            scores = score_method(name, predictor, test, test_episodes, fractions, keep_posteriors, log=log)
        except MethodUnavailable as exc:
            result.unavailable[name] = str(exc)
            log(f"eval: {name}: unavailable: {exc}")
            continue
        except ImportError as exc:
            result.unavailable[name] = f"{type(exc).__name__}: {exc}"
            log(f"eval: {name}: unavailable: {result.unavailable[name]}")
            continue
        except Exception as exc:  # one broken method must not lose the others' results
            result.failed[name] = f"{type(exc).__name__}: {exc}"
            log(f"eval: {name}: FAILED: {result.failed[name]}")
            continue
        scores.fit_seconds = fit_seconds
        if ablate:
            for variant, settings in ablations(predictor).items():
                label = f"{name}~{variant}"
                result.scores[label] = score_method(label, settings, test, test_episodes, fractions)
                log(f"eval: {label}: the fitted {name} re-served without one lever")
        if prequential and hasattr(predictor, "expected_duration"):
            from intentd.tools.prequential import prequential as replay

            scores.prequential = replay(predictor, test, test_episodes, fractions)
            log(f"eval: {name}: prequential replay of {len(scores.prequential)} reaches with adaptation")
        result.scores[name] = scores
        scored[name] = predictor
        acc = ", ".join(f"{f:g}: {a:.3f}" for f, a in zip(fractions, scores.measures["accuracy"]))
        log(f"eval: {name}: scored in {scores.predict_seconds:.1f} s; accuracy {acc}")
        if scores.causality_gap > 1e-9:
            log(f"eval: {name}: WARNING posterior rows depend on later samples (max diff {scores.causality_gap:.3g})")
    if forecast:
        forecasters = dict(scored)
        for name, predictor in scored.items():  # the path the model does not serve, beside it
            if isinstance(predictor, InverseLQRPredictor):
                forecasters.update({f"{name}~{k}": v for k, v in ablations(predictor).items() if k.endswith("_path")})
        calibration = valid_episodes or list(train_episodes)
        result.forecast = forecast_eval.evaluate_forecasts(
            forecasters, train, calibration, test, test_episodes,
            fractions,
            calibration_source="valid" if valid_episodes else "train", log=log,
            spread_inflation=forecast_eval.spread_inflation(list(train_episodes), calibration))
    return result


# ---------------------------------------------------------------------------------------------
# Person-held-out evaluation: folds grouped by subject

#: Two-sided 97.5% quantiles of Student's t by degrees of freedom (the 95% interval of a mean over
#: K folds uses K - 1); past 30 the normal quantile.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def fold_interval(values) -> tuple[float, float, float]:
    """(mean, low, high): the mean over folds and its 95% t interval (``low = high = mean`` for one
    fold). Folds, not episodes, are the units: a new person is what the interval is about."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(v.mean())
    if v.size < 2:
        return mean, mean, mean
    half = (_T975[v.size - 2] if v.size - 2 < len(_T975) else 1.96) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return mean, mean - half, mean + half


def subject_folds(episodes: list[Episode], n_folds: int | None = None) -> list[tuple[str, ...]]:
    """The test subjects of each fold: one per subject (leave-one-subject-out) or ``n_folds``
    groups, subjects dealt round-robin in sorted order. Needs at least two subjects."""
    subjects = sorted({e.subject for e in episodes})
    if len(subjects) < 2:
        found = f"only subject {subjects[0]!r}" if subjects and subjects[0] else "no subject column values"
        raise ValueError(f"--cv subject needs episodes of at least two subjects ({found}); "
                         "use --train/--test or --data --split instead")
    if n_folds is None:
        return [(s,) for s in subjects]
    if not 2 <= n_folds <= len(subjects):
        raise ValueError(f"--folds must be between 2 and the number of subjects ({len(subjects)}), got {n_folds}")
    return [tuple(subjects[i::n_folds]) for i in range(n_folds)]


def validation_subjects(train_episodes: list[Episode], fold: int) -> tuple[list[Episode], list[Episode], tuple[str, ...]]:
    """(train, valid, valid subjects) within a fold's training side. With two or more training
    subjects one of them (rotating with the fold) is held out whole, so early stopping and fitted
    settings are chosen on a person the model has not seen; with one subject, every eighth of its
    episodes (a fixed stride, so the split is reproducible and spans the session)."""
    from intentd.tools.train import held_out_split

    train, valid = held_out_split(train_episodes, index=fold)
    held = valid[0].subject not in {e.subject for e in train}  # a person, not a stride of one
    return train, valid, (valid[0].subject,) if held else ()


@dataclass
class CrossValidation:
    """The per-fold evaluations behind a person-held-out ``Evaluation``."""

    scheme: str
    test_subjects: list[tuple[str, ...]]
    valid_subjects: list[tuple[str, ...]]
    evaluations: list[Evaluation]

    def scored_folds(self, method: str) -> list[int]:
        """The folds (numbered from 1) that scored ``method``: a method one fold's model cannot
        make (an ablation of a lever that fold did not keep) is averaged over the others alone."""
        return [k for k, ev in enumerate(self.evaluations, 1) if method in ev.scores]

    def interval(self, method: str, measure: str) -> list[tuple[float, float, float]]:
        """Per fraction, (mean, low, high) over the folds that scored ``method``."""
        per_fold = [ev.scores[method].measures[measure] for ev in self.evaluations if method in ev.scores]
        return [fold_interval(col) for col in zip(*per_fold)]

    def to_json(self) -> dict:
        methods = sorted({n for ev in self.evaluations for n in ev.scores},
                         key=lambda n: list(METHODS).index(n) if n in METHODS else len(METHODS))
        return {
            "scheme": self.scheme,
            "k": len(self.evaluations),
            "folds": [
                {
                    "test_subjects": list(test),
                    "valid_subjects": list(valid),
                    "episodes": {"train": ev.n_train, "test": ev.n_test},
                    "methods": {n: sc.measures for n, sc in ev.scores.items()},
                    "lead_time_s": {n: lead_time_summary(sc.lead_times_s) for n, sc in ev.scores.items()},
                    "unavailable": dict(ev.unavailable),
                    "failed": dict(ev.failed),
                    # the fold's forecast block (tools/forecast_eval.py), calibrated on its validation person
                    "forecast": ev.forecast,
                }
                for test, valid, ev in zip(self.test_subjects, self.valid_subjects, self.evaluations)
            ],
            # methods not scored in every fold: the folds whose mean the combined figures are
            "scored_folds": {n: folds for n in methods
                             if len(folds := self.scored_folds(n)) < len(self.evaluations)},
            "ci95": {
                n: {
                    measure: {"low": [lo for _, lo, _ in iv], "high": [hi for _, _, hi in iv]}
                    for measure in ("accuracy", "log_loss", "ece", "brier")
                    for iv in [self.interval(n, measure)]
                }
                for n in methods
            },
        }


def combine_folds(cv: CrossValidation, dataset: Dataset) -> Evaluation:
    """One ``Evaluation`` of the folds together: every measure the mean over the folds that scored
    the method (the JSON keys of a single split, so readers need not know about folds), lead times,
    reliability points and posteriors pooled over all test episodes (each is tested exactly once)."""
    first = cv.evaluations[0]
    result = Evaluation(dataset.name, dataset.name, first.fractions, sum(ev.n_train for ev in cv.evaluations),
                        sum(ev.n_test for ev in cv.evaluations), first.seed,
                        [i for ev in cv.evaluations for i in ev.test_episode_ids], folds=cv)
    names = [n for n in METHODS if any(n in ev.scores for ev in cv.evaluations)]
    names += [n for ev in cv.evaluations for n in ev.scores if n not in names]
    for name in dict.fromkeys(names):
        parts = [ev.scores[name] for ev in cv.evaluations if name in ev.scores]
        measures = {m: [mean for mean, _, _ in cv.interval(name, m)] for m in parts[0].measures}
        result.scores[name] = MethodScores(
            name, measures,
            np.concatenate([p.lead_times_s for p in parts]),
            np.mean([p.sensitivity for p in parts], axis=0),
            max(p.causality_gap for p in parts),
            sum(p.fit_seconds for p in parts), sum(p.predict_seconds for p in parts),
            {k: v for p in parts for k, v in p.posteriors.items()},
            np.concatenate([p.confidence for p in parts], axis=1),
            np.concatenate([p.credit for p in parts], axis=1),
            None if any(p.prequential is None for p in parts) else [r for p in parts for r in p.prequential],
        )
    for ev in cv.evaluations:
        for name, why in ev.unavailable.items():
            if name not in result.scores:
                result.unavailable.setdefault(name, why)
        for name, why in ev.failed.items():
            result.failed.setdefault(name, why)
    return result


def cross_validate(
    dataset: Dataset,
    methods: list[str],
    fractions=DEFAULT_FRACTIONS,
    seed: int = 0,
    n_folds: int | None = None,
    log: Callable[[str], None] = lambda line: None,
    **options,
) -> Evaluation:
    """Person-held-out evaluation: for each fold of subjects (``subject_folds``) fit every method on
    the other subjects (one of them held out for validation: ``validation_subjects``) and score it
    on the fold's with ``evaluate`` (``options`` are its keywords); returns ``combine_folds`` of them."""
    folds = subject_folds(list(dataset.episodes), n_folds)
    cv = CrossValidation("leave-one-subject-out" if n_folds is None else f"{n_folds} folds by subject", [], [], [])
    for k, test_subjects in enumerate(folds):
        test = [e for e in dataset.episodes if e.subject in test_subjects]
        train, valid, valid_subjects = validation_subjects(
            [e for e in dataset.episodes if e.subject not in test_subjects], k)
        log(f"eval: fold {k + 1}/{len(folds)}: test subjects {', '.join(test_subjects)} ({len(test)} episodes), "
            f"train {len(train)} + valid {len(valid)} episodes"
            + (f" (validation subject {valid_subjects[0]})" if valid_subjects else ""))
        cv.test_subjects.append(test_subjects)
        cv.valid_subjects.append(valid_subjects)
        cv.evaluations.append(evaluate(dataset, train, dataset, test, methods, fractions, seed, valid,
                                       log=log, **options))
    return combine_folds(cv, dataset)


def ablations(predictor) -> dict:
    """The fitted model with one run-time lever of person transfer undone at a time (the same
    parameters, so the difference is that lever's alone). An inverse-LQR model: no evidence
    temperature, and the seed's tail (hypotheses die past their length), and the training time
    scale alone (no within-reach time-scale hypotheses; the same model when it has none), and the
    evidence without the kinematic cues pooled with it (when it has them; the arrival goes with
    them), and without the goal spread and without its hedge (when it has them), and with the
    forecast path it does not serve (``closed_loop_path`` or ``minimum_jerk_path``: the same
    posterior, another forecast; ``intentd eval`` scores its forecast beside the served one).
    Either kind:
    the cue pool without its arrival (when it has one; the evidence alone when the pool is only
    there to serve it)."""
    from dataclasses import replace

    from intentd.daemon.model.grid_predictor import GridGoalModel
    from intentd.daemon.model.paths import ForecastPath

    cues = getattr(predictor, "cues", None) if isinstance(predictor, GridGoalModel) else None
    if cues is not None and cues.arrival is not None:
        return {"no_arrival": predictor.with_cues(cues.without_arrival())}
    if not hasattr(predictor, "evidence"):
        return {}
    ev = predictor.evidence
    out = {"one_time_scale": predictor.with_settings(
        horizon=replace(predictor.horizon, time_scales=(1.0,), time_scale_log_prior=(0.0,)))}
    if ev.temperature != 1.0:
        out["no_temperature"] = predictor.with_settings(evidence=replace(ev, temperature=1.0))
    if ev.tail != "hold":
        out["hold_tail"] = predictor.with_settings(evidence=replace(ev, tail="hold"))
    if ev.cues is not None and not ev.cues.is_evidence_alone:
        out["no_cues"] = predictor.with_settings(evidence=replace(ev, cues=None))
    if ev.cues is not None and ev.cues.arrival is not None:
        out["no_arrival"] = predictor.with_settings(evidence=replace(ev, cues=ev.cues.without_arrival()))
    if ev.goal_spread > 0:
        out["no_goal_spread"] = predictor.with_settings(evidence=replace(ev, goal_spread=0.0))
    if ev.spread_hedge > 0:
        out["no_spread_hedge"] = predictor.with_settings(evidence=replace(ev, spread_hedge=0.0))
    if predictor.horizon.mode != "stationary":  # the other forecast path (a stationary model has one)
        other = "minimum_jerk" if predictor.forecast_path.kind == "closed_loop" else "closed_loop"
        out[f"{other}_path"] = predictor.with_settings(forecast_path=ForecastPath(other))
    return out


def check_fractions(fractions) -> np.ndarray:
    values = np.asarray([float(f) for f in fractions])
    if values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0) or np.any(values > 1):
        raise ValueError(f"fractions must lie in (0, 1], got {fractions}")
    if np.any(np.diff(values) <= 0):
        raise ValueError(f"fractions must be strictly increasing, got {fractions}")
    return values


# ---------------------------------------------------------------------------------------------
# Markdown report

PERCENT = {"accuracy", "macro_precision", "macro_recall", "average_accuracy", "accuracy_ci_low", "accuracy_ci_high"}
TITLES = {
    "accuracy": "Accuracy (%)",
    "macro_precision": "Macro prec. (%)",
    "macro_recall": "Macro recall (%)",
    "log_loss": "Log loss (nats)",
    "brier": "Brier",
    "ece": "ECE (15 bins)",
    "ece_calibrated": "ECE if calibrated",
    "mean_p_true": "Mean P(true)",
    "average_accuracy": "Average acc. (%)",
    "accuracy_ci_low": "Accuracy 95% CI (%)",
}


def _cell(measure: str, value: float) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{100 * value:.1f}" if measure in PERCENT else f"{value:.3f}"


def _partial_folds(result: Evaluation, name: str) -> str:
    """What the report says of a method that some folds did not score (else nothing)."""
    if result.folds is None:
        return ""
    scored, k = result.folds.scored_folds(name), len(result.folds.evaluations)
    if len(scored) == k:
        return ""
    return (f"(scored in fold{'s' if len(scored) > 1 else ''} "
            f"{', '.join(map(str, scored))} of {k} only: its means are over {'those' if len(scored) > 1 else 'that'})")


def markdown_report(result: Evaluation, plots: dict[str, str], registry: dict[str, Method] | None = None) -> str:
    """The seed-style table (methods x measures x fractions), lead times, checks and plot links."""
    registry = METHODS if registry is None else registry
    heads = " | ".join(f"{round(100 * f):d}%" for f in result.fractions)
    lines = [
        f"# Goal prediction on {result.test_name}",
        "",
        (f"Person-held-out: {result.folds.scheme} over the subjects of `{result.test_name}` "
         f"({len(result.folds.evaluations)} folds, {result.n_test} test episodes in all, seed {result.seed}); "
         "every measure is the mean over folds (per-fold values and 95% t intervals below). "
         if result.folds is not None else
         f"Trained on {result.n_train} episodes of `{result.train_name}`, scored on {result.n_test} "
         f"held-out episodes of `{result.test_name}` (seed {result.seed}). ")
        + "At fraction f a method sees the samples with t <= t_first + f (t_last - t_first).",
        "",
        "| Method | What it is |",
        "|---|---|",
        *[f"| {n} | {' '.join(x for x in (registry[n].description if n in registry else '', _partial_folds(result, n)) if x)} |"
          for n in result.scores],
        "",
        f"| Method | Measure | {heads} |",
        "|---|---|" + "---|" * len(result.fractions),
    ]
    for name, s in result.scores.items():
        for i, measure in enumerate(m for m in metrics.MEASURES if m != "accuracy_ci_high"):
            cells = " | ".join(_cell(measure, v) for v in s.measures[measure])
            if measure == "accuracy_ci_low":  # one row: low-high
                cells = " | ".join(
                    f"{_cell(measure, lo)}-{_cell(measure, hi)}"
                    for lo, hi in zip(s.measures["accuracy_ci_low"], s.measures["accuracy_ci_high"])
                )
            lines.append(f"| {name if i == 0 else ''} | {TITLES[measure]} | {cells} |")
    lines += calibration_lines(result)
    if result.folds is not None:
        lines += fold_lines(result)
    adapted = {n: sc.prequential for n, sc in result.scores.items() if sc.prequential is not None}
    if adapted:
        from intentd.tools import prequential

        lines += ["", "## Online adaptation (prequential)", "",
                  "Each test person's reaches in time order, each predicted before the model adapts on it "
                  "(the person's time scale and end-point offset, learnt from the durations of the reaches they "
                  "completed and where their hand stopped beside the goals; no true label is used to adapt). "
                  "'Without adaptation' scores the same reaches with the model as trained.", ""]
        for name, records in adapted.items():
            lines += prequential.markdown(name, prequential.summary(records, result.fractions), result.fractions) + [""]
            by_subject = prequential.summary_by_subject(records, result.fractions)
            if len(by_subject) > 1:
                for subject, rows in by_subject.items():
                    lines += [f"Test person {subject}:", ""] + prequential.markdown(name, rows, result.fractions) + [""]
    lines += [
        "",
        "## Lead time",
        "",
        f"Seconds before the end of the reach from which the true goal is the MAP goal with probability "
        f">= {metrics.LEAD_TIME_CONFIDENCE:g} and stays so (0 when it never is: the share in the 'never' column).",
        "",
        "| Method | Median (s) | 10th percentile (s) | Mean (s) | Never (%) | Fit (s) | Predict (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in result.scores.items():
        lt = lead_time_summary(s.lead_times_s)
        lines.append(
            f"| {name} | {lt['median']:.3f} | {lt['p10']:.3f} | {lt['mean']:.3f} | {100 * lt['never']:.1f} | "
            f"{s.fit_seconds:.1f} | {s.predict_seconds:.1f} |"
        )
    if result.unavailable or result.failed:
        lines += ["", "## Methods not scored", ""]
        lines += [f"- `{n}`: unavailable: {why}" for n, why in result.unavailable.items()]
        lines += [f"- `{n}`: failed: {why}" for n, why in result.failed.items()]
    leaky = [n for n, s in result.scores.items() if s.causality_gap > 1e-9]
    lines += ["", "## Checks", ""]
    if leaky:
        lines += [
            f"- `{n}`: posterior rows change when later samples are removed (max difference "
            f"{result.scores[n].causality_gap:.3g}); table uses the cut episodes, lead times the whole ones."
            for n in leaky
        ]
    else:
        lines.append("- Every scored method's posterior rows depend only on the samples up to them.")
    lines += forecast_eval.markdown_section(result.forecast)
    if plots:
        lines += ["", "## Plots", ""]
        lines += [f"![{title}]({path})" for title, path in plots.items()]
    lines += [
        "",
        "## Definitions",
        "",
        "- Accuracy: the MAP goal (Gaurav eq. 16) is the true goal; a k-way tie for the maximum "
        "counts 1/k. Sensitivity (Mitra) is this accuracy against the fraction of time; average "
        "accuracy (Mitra) is its mean from that fraction to the end, on a 1% grid.",
        "- Macro precision / recall over goal ids (Gaurav Tables 1-2); a goal never predicted has "
        "precision 0; goals never true are left out of the recall.",
        "- Log loss: mean -log P(true goal), probabilities clipped at 1e-15 (Gaurav Fig. 3). "
        "Brier: sum over goals of squared error (0 best, 2 worst). ECE: top-label, 15 equal-width "
        "confidence bins (Guo et al. 2017); the reliability diagrams plot the same bins. ECE if "
        "calibrated: the mean ECE of a predictor with the same confidences that is right with "
        "probability equal to its confidence, on as many predictions (consistency resampling).",
        "- Accuracy 95% CI: percentile bootstrap over test episodes (2000 resamples, fixed seed); "
        "methods whose intervals overlap are not shown apart by this test set.",
        "",
    ]
    return "\n".join(lines)


def fold_lines(result: Evaluation) -> list[str]:
    """The report's per-fold section: accuracy, log loss and ECE per fold and as mean [95% interval]."""
    cv = result.folds
    heads = " | ".join(f"{round(100 * f):d}%" for f in result.fractions)
    lines = ["", "## Folds (person-held-out)", ""]
    lines += [f"- Fold {k + 1}: test {', '.join(t)}; validation {', '.join(v) if v else 'a stride of the training episodes'}; "
              f"{ev.n_train} training and {ev.n_test} test episodes"
              for k, (t, v, ev) in enumerate(zip(cv.test_subjects, cv.valid_subjects, cv.evaluations))]
    for measure in ("accuracy", "log_loss", "ece", "ece_calibrated"):
        lines += ["", f"{TITLES[measure]}, per fold and mean [95% interval over folds]:", "",
                  f"| Method | Fold | {heads} |", "|---|---|" + "---|" * len(result.fractions)]
        for name in result.scores:
            for k, ev in enumerate(cv.evaluations):
                if name in ev.scores:
                    cells = " | ".join(_cell(measure, v) for v in ev.scores[name].measures[measure])
                    lines.append(f"| {name if k == 0 else ''} | {k + 1} | {cells} |")
            cells = " | ".join(f"{_cell(measure, m)} [{_cell(measure, lo)}, {_cell(measure, hi)}]"
                               for m, lo, hi in cv.interval(name, measure))
            lines.append(f"| | mean | {cells} |")
    for k, (test, ev) in enumerate(zip(cv.test_subjects, cv.evaluations)):
        section = forecast_eval.markdown_section(ev.forecast)  # ["", "## Hand-path forecast", ...]
        if section:
            lines += ["", f"### Fold {k + 1} (test {', '.join(test)}): hand-path forecast"] + section[2:]
    return lines


# ---------------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    data = parser.add_argument_group("data (--train and --test, or --data with --split or --cv subject)")
    data.add_argument("--train", metavar="DIR", help="v1 dataset to train on (all its episodes)")
    data.add_argument("--test", metavar="DIR", help="v1 dataset to score on (all its episodes)")
    data.add_argument("--data", metavar="DIR", help="one v1 dataset, split by its episodes' split column")
    data.add_argument(
        "--split", action="store_true",
        help="with --data: train on the 'train' episodes (models with early stopping validate on the "
        "'valid' ones, the others train on them too), score on the 'test' ones",
    )
    data.add_argument(
        "--cv", choices=("subject",),
        help="with --data: person-held-out cross-validation, leave-one-subject-out (or --folds K groups "
        "of subjects); every measure is the mean over folds, with per-fold values and 95%% intervals",
    )
    data.add_argument("--folds", type=int, metavar="K", help="with --cv subject: K folds of subjects instead of one per subject")
    parser.add_argument(
        "--methods", nargs="+", default=None, metavar="NAME",
        help=f"methods to score, names or comma lists (default: all; with --model: the baselines): {', '.join(METHODS)}",
    )
    parser.add_argument(
        "--model", metavar="M.json",
        help="also score this model file as it is, not retrained (method 'model', and 'model+gaze' "
        "when the test episodes have gaze)",
    )
    parser.add_argument(
        "--fractions", default=",".join(f"{f:g}" for f in DEFAULT_FRACTIONS),
        help="comma-separated fractions of each episode's time (default %(default)s)",
    )
    parser.add_argument("--prequential", action="store_true",
                        help="also replay each test person's reaches in time order with online adaptation "
                        "(predict each, then adapt on it): accuracy against reaches seen")
    parser.add_argument("--ablate", action="store_true",
                        help="also score each fitted model with one run-time lever undone (inverse LQR: "
                        "NAME~no_temperature, NAME~hold_tail, NAME~one_time_scale, NAME~no_cues, NAME~no_arrival, "
                        "NAME~closed_loop_path or NAME~minimum_jerk_path (the forecast path it does not serve, "
                        "whose forecast is scored beside the served one with or without --ablate); "
                        "grid and MEDIRL: NAME~no_arrival)")
    parser.add_argument("--json", metavar="OUT.json", help="write the measures as JSON")
    parser.add_argument("--report", metavar="OUT.md", help="write the Markdown report")
    parser.add_argument("--plots", metavar="DIR", help="write PNG plots into this directory")
    parser.add_argument("--plot-episode", metavar="ID", help="test episode whose posterior is plotted (default: the first)")
    parser.add_argument("--seed", type=int, default=0, help="seed passed to every method's training (default 0)")
    parser.add_argument("--no-forecast", action="store_true",
                        help="skip the hand-path forecast scores (displacement errors, spread calibration, baselines)")


def _load(args) -> tuple[Dataset, list[Episode], list[Episode], Dataset, list[Episode]]:
    """(training dataset, its train episodes, its valid episodes, test dataset, test episodes)."""
    from intentd.protocol.dataset import read_dataset

    if args.folds is not None and not args.cv:
        raise ValueError("--folds goes with --cv subject")
    if args.cv:
        if not args.data or args.train or args.test or args.split:
            raise ValueError("--cv subject goes with --data DIR alone (the folds replace --split and --train/--test)")
        dataset = read_dataset(args.data)
        subject_folds(list(dataset.episodes), args.folds)  # fewer than two subjects: say so before any work
        return dataset, list(dataset.episodes), [], dataset, list(dataset.episodes)
    if args.data:
        if args.train or args.test:
            raise ValueError("give either --data DIR --split, or --train DIR --test DIR, not both")
        if not args.split:
            raise ValueError("--data needs --split (train on its train/valid episodes, score on its test ones)")
        dataset = read_dataset(args.data)
        train, valid, test = dataset.split("train"), dataset.split("valid"), dataset.split("test")
        if not train:
            raise ValueError(f"{args.data}: no episodes in the 'train' split")
        if not test:
            raise ValueError(f"{args.data}: no episodes in the 'test' split")
        return dataset, train, valid, dataset, test
    if not (args.train and args.test):
        raise ValueError("give --train DIR and --test DIR, or --data DIR --split")
    if args.split:
        raise ValueError("--split goes with --data DIR")
    if Path(args.train).resolve() == Path(args.test).resolve():
        raise ValueError("--train and --test name the same dataset: use --data DIR --split")
    train, test = read_dataset(args.train), read_dataset(args.test)
    return train, list(train.episodes), [], test, list(test.episodes)


def model_file_methods(path: str) -> dict[str, Method]:
    """Methods scoring a trained model file as it is (``--model``): nothing is fitted."""
    from intentd.daemon.model.loader import load_model

    model = load_model(path)  # a bad file is reported before any work

    def fit(train, dataset, seed, valid_episodes=None):
        return model

    return {
        "model": Method("model", fit, f"the model file {Path(path).name}, not retrained"),
        "model+gaze": Method("model+gaze", _with_gaze(fit), f"the model file {Path(path).name} fused with the "
                             "gaze prior (Mitra eq. 2)", needs_gaze=True, hand_method="model"),
    }


def _method_names(raw: list[str] | None, extra: dict | None = None) -> list[str]:
    if raw is None:
        return list(BASELINES) + list(extra) if extra else [n for n, m in METHODS.items() if m.by_default]
    names = [n.strip() for item in raw for n in item.split(",") if n.strip()]
    names += [n for n in (extra or {}) if n not in names]
    unknown = [n for n in names if n not in METHODS and n not in (extra or {})]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def run(args) -> int:
    from intentd.tools.allocator import keep_freed_memory

    log = _print_to_stderr
    keep_freed_memory()  # the trainings of every fold reuse their freed temporaries' pages

    try:
        extra = model_file_methods(args.model) if args.model else None
        registry = {**METHODS, **(extra or {})}
        methods = _method_names(args.methods, extra)
        fractions = check_fractions(f for f in str(args.fractions).split(",") if f.strip())
        train, train_episodes, valid_episodes, test, test_episodes = _load(args)
    except (ValueError, OSError) as exc:  # DatasetError is a ValueError listing every problem
        log(f"intentd eval: error: {exc}")
        return 2
    episode_ids = [e.episode for e in test_episodes]
    plot_episode = args.plot_episode or episode_ids[0]
    if plot_episode not in episode_ids:
        log(f"intentd eval: error: --plot-episode {plot_episode!r} is not a test episode")
        return 2
    forecast = not args.no_forecast
    if args.cv:
        log(f"eval: {train.name}: person-held-out folds over {len({e.subject for e in test_episodes})} subjects")
        result = cross_validate(train, methods, fractions, args.seed, args.folds, registry=registry,
                                keep_posteriors=(plot_episode,), log=log,
                                prequential=args.prequential, ablate=args.ablate, forecast=forecast)
    else:
        log(f"eval: train {train.name} ({len(train_episodes)} train + {len(valid_episodes)} valid episodes), "
            f"test {test.name} ({len(test_episodes)} episodes)")
        result = evaluate(
            train, train_episodes, test, test_episodes, methods, fractions, args.seed, valid_episodes,
            registry=registry, keep_posteriors=(plot_episode,), log=log, prequential=args.prequential,
            ablate=args.ablate, forecast=forecast,
        )
    plots: dict[str, str] = {}
    if args.plots and result.scores:
        from intentd.tools import plots as plotting

        written = plotting.write_all(result, test, plot_episode, Path(args.plots))
        written.update(forecast_eval.write_plot(result.forecast, Path(args.plots)))
        base = Path(args.report).resolve().parent if args.report else Path.cwd()
        plots = {title: _relative(path, base) for title, path in written.items()}
        for path in written.values():
            log(f"eval: wrote {path}")
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2, allow_nan=False) + "\n")
        log(f"eval: wrote {args.json}")
    if args.report:
        Path(args.report).write_text(markdown_report(result, plots, registry))
        log(f"eval: wrote {args.report}")
    for name, s in result.scores.items():
        print(f"{name:24s} " + "  ".join(f"{100 * a:5.1f}" for a in s.measures["accuracy"]))
    for name, why in {**result.unavailable, **result.failed}.items():
        print(f"{name:24s} not scored: {why}")
    if not result.scores:
        log("intentd eval: no method could be scored")
        return 1
    return 1 if result.failed else 0


def _relative(path: Path, base: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), base)).as_posix()
