"""One person as the daemon knows them: their streams' clocks, their track and belief, their reach.

A :class:`Subject` owns its life cycle and nothing else (no I/O, no counters): a reach starts
(``start_reach``: track and posterior reset), absorbs hand samples (``absorb``: resample and
smooth by the model's track, one posterior update per state, Gaurav eq. 12 for the inverse-LQR
model), and finishes (``finish_reach``). What a reach start or end means for the outside world
(counts, the "idle" answer, the time scale a completed reach teaches) is the runtime's.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from intentd.daemon.config import GoalSetConfig, PosteriorSettings
from intentd.daemon.model.adaptation import TimeScale
from intentd.daemon.model.served import ServedModel, ServedPosterior, ServedTrack
from intentd.daemon.model.switching import IntentSwitchFilter
from intentd.daemon.admission import ModalityClock
from intentd.daemon.reach import ReachDetector
from intentd.protocol import messages as m

__all__ = ["GoalSetState", "Subject", "AnswerCache", "CompletedReach"]


@dataclass
class GoalSetState:
    name: str
    ids: tuple[str, ...]
    positions: np.ndarray  # (G, 3)

    @classmethod
    def of(cls, g: GoalSetConfig | m.GoalSetMsg) -> "GoalSetState":
        positions = np.array(g.positions, dtype=float)
        return cls(g.name, tuple(g.ids), positions)


@dataclass
class CompletedReach:
    """The subject's last completed reach, kept so that a label arriving after its end can correct
    what it taught: sender times and points of its first and last samples, the goal set it ran
    over and the lessons it taught (``TimeScale.lesson`` and ``offset_lesson``; None: nothing)."""

    t0: float
    t1: float
    p0: tuple
    p1: tuple
    goal_set: GoalSetState
    lesson: float | None = None
    offset_lesson: tuple | None = None  # (goal key, end-point offset): ``TimeScale.offset_lesson``


@dataclass
class AnswerCache:
    """What answering a subject's samples re-uses while the belief stays the same (daemon.answering)."""

    last_forecast: m.Forecast | None = None
    # (posterior steps, means, cov, validated Forecast or None) of the last forecast: the paths
    # change only with a new state
    forecast_cache: tuple | None = None
    forecast_weights: list | None = None  # the posterior last_forecast's mixture was weighted with
    # the goal set whose names and ids passed the validating Prediction constructor: from then on
    # its predictions are built with Prediction.trusted
    checked_goal_set: GoalSetState | None = None
    # the encoded prediction of the current belief, and the (goal set, state, forecast, prob) it
    # encodes: answers re-use it while those stay the same
    template: m.PredictionTemplate | None = None
    template_for: tuple | None = None
    last_proc_us: float = 0.0
    last_overrun: bool = False

    def forget_forecast(self) -> None:
        self.last_forecast = None
        self.forecast_cache = None


@dataclass
class Subject:
    """Everything the daemon knows about one person."""

    name: str
    goal_set: GoalSetState | None
    own_goal_set: bool  # from {prefix}/{subject}/goals (else a named or configured set)
    track: ServedTrack
    posterior: ServedPosterior | None  # None until a goal set is known
    detector: ReachDetector
    gaze: object | None = None  # GazePrior, when the gaze model is installed and enabled
    switch: IntentSwitchFilter | None = None
    gaze_fresh: bool = False
    external_prior: bool = False  # whether a gaze prior is set on the posterior (set_prior)
    hand: ModalityClock = field(default_factory=ModalityClock)
    gaze_clock: ModalityClock = field(default_factory=ModalityClock)
    # the current reach
    reaching: bool = False
    reach_t0: float = -math.inf  # sender's time of the reach's first sample
    states: list = field(default_factory=list)  # model states of the reach (for replays)
    samples: list = field(default_factory=list)  # (t on the person's clock, point) of the reach (replays)
    rest: deque = field(default_factory=lambda: deque(maxlen=256))  # (t, p, seq) before onset
    samples_in_reach: int = 0
    # first and last (t, point) absorbed in the reach: what a completed reach teaches
    reach_first: tuple | None = None
    reach_last: tuple | None = None
    last_sample: tuple[float, int] | None = None  # (t, seq) of the last hand sample absorbed
    last_prob: np.ndarray | None = None
    last_input: float = -math.inf  # daemon clock of the last input (forgetting)
    last_goal_set_replay: float = -math.inf  # daemon clock of the last replay on a goal-set change
    time_scale: TimeScale | None = None  # None: adaptation off, or the model cannot adapt
    pending_label: int | None = None  # goal index a label gave the reach in progress
    last_reach: CompletedReach | None = None
    answer: AnswerCache = field(default_factory=AnswerCache)

    @classmethod
    def new(cls, name: str, model: ServedModel, goal_set: GoalSetState | None, own: bool,
            detector: ReachDetector, settings: PosteriorSettings, stale_gaze_s: float) -> "Subject":
        post = model.new_posterior(goal_set.positions) if goal_set is not None else None
        subject = cls(name=name, goal_set=goal_set, own_goal_set=own, track=model.new_track(), posterior=post,
                      detector=detector)
        subject.attach_goal_models(settings, stale_gaze_s)
        return subject

    # -- goal sets ----------------------------------------------------------------------------
    def attach_goal_models(self, settings: PosteriorSettings, stale_gaze_s: float) -> None:
        """The per-goal-set parts beside the posterior: the intent-switch filter and the gaze prior."""
        G = len(self.goal_set.ids) if self.goal_set is not None else 0
        hazard = settings.intent_switch_hazard
        self.switch = IntentSwitchFilter(hazard, G) if hazard > 0 and G else None
        self.gaze = None
        self.gaze_fresh = False
        if G and settings.use_gaze:
            try:
                from intentd.daemon.gaze import GazePrior
            except ImportError:  # gaze model not installed: gaze is validated and counted only
                return
            self.gaze = GazePrior(self.goal_set.positions, stale_after_s=stale_gaze_s,
                                  average_frames=settings.gaze_average_frames,
                                  viewpoint=settings.gaze_viewpoint or None)

    def take_goal_set(self, goal_set: GoalSetState, own: bool, model: ServedModel,
                      settings: PosteriorSettings, stale_gaze_s: float) -> None:
        """Adopt ``goal_set``: the posterior restarts over its goals (the reach's states are kept
        for :meth:`replay_reach`)."""
        self.goal_set, self.own_goal_set = goal_set, own
        if self.posterior is None:
            self.posterior = model.new_posterior(goal_set.positions)
        else:
            self.posterior.reset(goal_positions=goal_set.positions)
        self.attach_goal_models(settings, stale_gaze_s)
        self.answer.forget_forecast()
        self.last_prob = None

    def replay_reach(self) -> None:
        """Feed the reach's states again into the (reset) posterior, without the gaze prior."""
        post = self.posterior
        post.set_prior(None)
        self.external_prior = False
        for t, point in self.samples:  # the cues read the sequence of samples alone
            post.observe(t, point)
        for x in self.states:
            post.update(x)
            if self.switch is not None:
                self.switch.step(post.log_likelihood)
        self.last_prob = self.probabilities()

    def drop_reach_states(self) -> None:
        """The belief restarts from the next sample (the reach goes on), without the gaze prior."""
        self.posterior.set_prior(None)
        self.external_prior = False
        self.states.clear()
        self.samples.clear()
        self.track.reset()
        self.samples_in_reach = 0
        self.last_prob = None

    # -- the reach ----------------------------------------------------------------------------
    def start_reach(self, t0: float = -math.inf) -> None:
        self.reach_t0 = t0
        self.answer.forecast_cache = None
        self.track.reset()
        self.posterior.reset()
        self.states.clear()
        self.samples.clear()
        self.samples_in_reach = 0
        self.reach_first = self.reach_last = None
        if self.switch is not None:
            self.switch.reset(len(self.goal_set.ids))
        self.reaching = True

    def finish_reach(self) -> bool:
        """End the reach (track and belief reset); returns whether one was going on."""
        was = self.reaching
        self.reaching = False
        self.pending_label = None
        self.track.reset()
        self.states.clear()
        self.samples.clear()
        self.samples_in_reach = 0
        self.answer.forget_forecast()
        if self.posterior is not None:
            self.posterior.reset()
            if self.switch is not None:
                self.switch.reset(len(self.goal_set.ids))
            self.last_prob = None
        return was

    def absorb(self, t: float, point, seq: int) -> None:
        """Resample, smooth, differentiate (the model's track) and update the posterior per state."""
        post = self.posterior
        if self.gaze_fresh or self.external_prior:
            self.apply_gaze_prior(t)
        if self.reach_first is None:
            self.reach_first = (t, point)
        self.reach_last = (t, point)
        scale = self.time_scale
        # the person's own clock (identity until a reach has taught a time scale)
        t_model = t if scale is None else scale.warp(t, self.reach_first[0])
        post.observe(t_model, point)
        self.samples.append((t_model, point))
        for _, x in self.track.push(t_model, point):
            post.update(x)
            self.states.append(x)
            if self.switch is not None:
                self.switch.step(post.log_likelihood)
        self.samples_in_reach += 1
        self.last_sample = (t, seq)

    def apply_gaze_prior(self, t: float) -> None:
        post = self.posterior
        if self.gaze is not None and self.gaze_fresh:
            post.set_prior(self.gaze.prior(max(t, self.gaze_clock.last_t or t)))
            self.external_prior = True
        elif self.external_prior:
            # only when one is set: set_prior marks the posterior for recomputation, and without
            # a new state or prior its probabilities are unchanged
            post.set_prior(None)
            self.external_prior = False

    def probabilities(self) -> np.ndarray:
        """The belief (G,): the posterior's, or the intent-switch filter's with the posterior's goal
        prior (distance prior, Gaurav eq. 17, and the gaze prior set on it, Mitra eq. 2) applied at
        readout exactly as the posterior does."""
        post = self.posterior
        if self.switch is None:
            return post.probabilities
        return self.switch.probabilities(post.log_prior, post.prior.floor)
