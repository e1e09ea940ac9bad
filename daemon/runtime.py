"""The daemon's runtime: per-subject tracks and beliefs, the fixed-rate loop, budgets, counters.

The way of one hand sample: bytes from ``zenoh_io`` -> ``protocol.messages.decode_hand`` ->
:class:`Runtime` routes it to the subject's :class:`Subject` -> ``HandTrack`` turns it into states
on the model grid -> ``GoalPosterior.update`` per state -> the forecast, if the budget allows ->
``encode_prediction`` -> out through the :class:`Outbox` (``zenoh_io`` in the daemon).

Per subject, exactly what ``intentd predict`` does for an episode: at reach onset
``track.reset(); posterior.reset()``; for each hand sample ``for (t_k, x) in track.push(t, p):
posterior.update(x)``; the prediction answering that sample carries ``posterior.probabilities``.

Rules for input (each outcome is counted; refusals also reported on the errors key):

- a payload that does not decode is refused with the decoder's reason (``malformed``);
- sample times (the sender's clock) must increase per subject and modality: a sample not after
  the previous one is dropped (``out-of-order``) -- unless it is earlier by more than
  ``clock_jump_s``, or later by more than ``clock_jump_s``: the sender's clock jumped, so the
  subject's track and belief restart from that sample (``clock-jump``, the sample is kept);
- a sequence number above the previous one plus one counts the missing numbers as ``gaps``; a
  sequence number that goes back while the time goes forward is a sender restart (no gap);
- staleness uses the daemon's monotonic clock: no hand sample for ``stale_hand_s`` ends the reach
  (the belief resets: the hand is at rest or lost); gaze older than ``stale_gaze_s`` stops counting
  (the gaze prior returns to uniform).

Budget (per sample, from its arrival in the inbox): after the posterior update, the forecast is
computed only if at least ``forecast_reserve_ms`` of ``budget_ms`` remains; the posterior itself is
never skipped. A sample answered after its budget is an overrun (counted, and flagged in the
prediction).

Intent-switch hazard ``h`` (off by default): a person may change their mind. With per-step
switching probability ``h`` to a uniformly chosen goal the goal is a hidden Markov chain, and the
forward filter over goals is

    b_t(g) ∝ l_t(g) [(1 - h) b_{t-1}(g) + h / G],     l_t(g) = P(s_t | s_{1:t-1}, g)

(an HMM forward step on top of Gaurav eq. 12's per-step policy likelihood; ``l_t`` is taken as the
increment of the posterior's horizon-marginal log likelihood, exact for the stationary horizon and
an approximation under horizon hypotheses, whose horizon belief is not reset at a switch). The
goal prior (Gaurav eq. 17 / Mitra eq. 1) is applied at readout as in the posterior:
``p(g) ∝ prior(g) b_t(g)`` (Mitra eq. 2). With ``h = 0`` the posterior's own probabilities are used
unchanged. Without the hazard a likelihood ratio accumulated early can make a goal practically
impossible for the rest of the reach; with it no goal falls below ``h/G`` before the evidence of
the current step, so a wrong early belief can recover.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from intentd.daemon.adaptation import Adaptation
from intentd.daemon.config import Config, GoalSetConfig, load_calibration
from intentd.daemon.model.adaptation import TimeScale, teach_reach
from intentd.daemon.reach import REACH, ReachDetector
from intentd.daemon.zenoh_io import BELIEF_QUERY, GAZE, GOAL_SET, GOALS, HAND, STATUS_QUERY, Inbox, InboxItem

QUERY_KINDS = (BELIEF_QUERY, STATUS_QUERY)  # dropped queries are not input samples: not in drops
from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.protocol.calibration import FrameError, hand_point

__all__ = ["Outbox", "Runtime", "Subject", "LatencyRing", "IntentSwitchFilter", "Loop", "REFUSALS"]

log = logging.getLogger("intentd.runtime")

# runtime refusal reasons (besides the decoder's REASONS); all are reason codes [a-z0-9-]
REFUSALS = {
    "invalid-key": "the key is not {prefix}/{subject}/{kind} with a valid subject",
    "out-of-order": "sample time not after the subject's previous one (dropped)",
    "too-many-subjects": "daemon.max_subjects subjects are tracked already",
    "no-goal-set": "the subject has no goal set yet (no default, none received)",
    "goal-set-name": "the goal set's name differs from the one in its key",
    "gaze-invalid": "the gaze sample cannot be used (see detail)",
}
# not refusals, reported in the errors map too: the input was used, but something was off
NOTICES = ("clock-jump", "forecast-invalid")

MAX_ERROR_REPORTS_PER_S = 100  # a flood of bad input is counted in full but reported sparsely
MAX_TEXT = 1000
MAX_KNOWN_KEYS = 4096  # memoised key -> subject entries per input kind
MAX_FILLED = 64  # late samples per gap that can retract it (swapped, not lost)
FORGET_SWEEP = 256  # subjects the tick checks for forgetting, round robin
GOAL_SET_REPLAY_PERIOD_S = 1.0  # a subject's goal-set change replays its reach at most this often


class Outbox(Protocol):
    """Where the runtime's output goes (``ZenohIO`` in the daemon)."""

    def publish_prediction(self, subject: str, payload: bytes) -> None: ...
    def publish_status(self, payload: bytes) -> None: ...
    def publish_error(self, payload: bytes) -> None: ...
    def reply(self, query, key: str, payload: bytes | None, error: bytes | None = None) -> None: ...
    def forget_subject(self, subject: str) -> None: ...


class LatencyRing:
    """The last ``size`` latencies (us) in a fixed-size ring; percentiles over what it holds.

    A plain list: ``add`` runs once per sample and is one list store, the conversion to an array
    is paid by ``percentiles``, once per status."""

    def __init__(self, size: int):
        self.size = int(size)
        self._values = [0.0] * self.size
        self._n = 0

    def add(self, value_us: float) -> None:
        self._values[self._n % self.size] = value_us
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self.size)

    def percentiles(self) -> dict[str, float]:
        held = np.array(self._values[: len(self)])
        if not len(held):
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        p50, p99 = np.percentile(held, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(held.max())}


class IntentSwitchFilter:
    """Forward filter over goals with a per-step switching hazard (module docstring):
    ``b_t(g) ∝ l_t(g) [(1 - h) b_{t-1}(g) + h / G]`` in log space."""

    def __init__(self, hazard: float, n_goals: int):
        if not 0.0 <= hazard < 1.0:
            raise ValueError("hazard must be in [0, 1)")
        self.hazard = float(hazard)
        self.reset(n_goals)

    def reset(self, n_goals: int) -> None:
        self.log_b = np.full(n_goals, -math.log(n_goals))
        self._prev_loglik: np.ndarray | None = None

    def step(self, loglik: np.ndarray) -> None:
        """One grid state absorbed; ``loglik`` is the posterior's log likelihood per goal so far."""
        if self._prev_loglik is None:
            increment = loglik
        else:
            with np.errstate(invalid="ignore"):
                increment = loglik - self._prev_loglik
            increment = np.where(np.isfinite(increment), increment, np.where(np.isneginf(loglik), -np.inf, 0.0))
        self._prev_loglik = loglik.copy()
        b = np.exp(self.log_b)
        mixed = (1.0 - self.hazard) * b + self.hazard / len(b)  # the switching step
        with np.errstate(divide="ignore"):
            log_b = np.log(mixed) + increment
        top = np.max(log_b)
        if not np.isfinite(top):  # no goal explains the step: keep the mixed belief
            log_b = np.log(mixed)
            top = np.max(log_b)
        log_b -= top + math.log(np.sum(np.exp(log_b - top)))
        self.log_b = log_b

    def probabilities(self, log_prior: np.ndarray | float, floor: float = 0.0) -> np.ndarray:
        """``p(g) ∝ prior(g) b_t(g)`` (Mitra eq. 2), then the posterior's uniform floor."""
        logp = self.log_b + log_prior
        top = np.max(logp)
        if not np.isfinite(top):
            logp = self.log_b
            top = np.max(logp)
        p = np.exp(logp - top)
        p /= p.sum()
        if floor > 0:
            p = (1.0 - floor) * p + floor / len(p)
        return p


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
class ModalityClock:
    """Ordering state of one input stream of one subject."""

    last_t: float | None = None
    last_seq: int | None = None
    last_arrival: float = -math.inf
    held: tuple | None = None  # (t, seq, message) of a sample that jumped, until the next decides
    gap: tuple | None = None  # (first, last, filled numbers) of the last gap counted

    def reset(self) -> None:
        self.last_t = None
        self.last_seq = None


@dataclass
class Subject:
    """Everything the daemon knows about one person."""

    name: str
    goal_set: GoalSetState | None
    own_goal_set: bool  # from {prefix}/{subject}/goals (else a named or configured set)
    track: object  # HandTrack
    posterior: object  # GoalPosterior | None (None until a goal set is known)
    detector: ReachDetector
    gaze: object | None = None  # GazePrior
    switch: IntentSwitchFilter | None = None
    reaching: bool = False
    hand: ModalityClock = field(default_factory=ModalityClock)
    gaze_clock: ModalityClock = field(default_factory=ModalityClock)
    gaze_fresh: bool = False
    states: list = field(default_factory=list)  # grid states of the current reach (for replays)
    rest: deque = field(default_factory=lambda: deque(maxlen=256))  # (t, p, seq) before onset
    samples_in_reach: int = 0
    last_sample: tuple[float, int] | None = None  # (t, seq) of the last hand sample absorbed
    last_prob: np.ndarray | None = None
    last_forecast: m.Forecast | None = None
    # (posterior steps, means, cov, validated Forecast or None) of the last forecast: the paths
    # change only with a new grid state
    forecast_cache: tuple | None = None
    # the goal set whose names and ids passed the validating Prediction constructor for this
    # subject: from then on its predictions are built with Prediction.trusted
    checked_goal_set: GoalSetState | None = None
    forecast_weights: list | None = None  # the posterior last_forecast's mixture was weighted with
    # the encoded prediction of the current belief, and the (goal set, state, forecast, prob)
    # it encodes: answers re-use it while those stay the same
    template: m.PredictionTemplate | None = None
    template_for: tuple | None = None
    external_prior: bool = False  # whether a gaze prior is set on the posterior (set_prior)
    last_proc_us: float = 0.0
    last_overrun: bool = False
    last_input: float = -math.inf
    # online adaptation (daemon.adaptation): the subject's time scale, and the first and last
    # (t, point) absorbed in the current reach, what a completed reach teaches
    time_scale: TimeScale | None = None  # None: adaptation off, or the model cannot adapt
    reach_first: tuple | None = None
    reach_last: tuple | None = None
    reach_t0: float = -math.inf  # sender's time of the current reach's first sample
    last_goal_set_replay: float = -math.inf  # daemon clock of the last replay on a goal-set change


class Runtime:
    """All per-subject state and the handling of every input; no I/O of its own (see ``Outbox``)."""

    def __init__(self, cfg: Config, model, outbox: Outbox, *, model_path: str = "",
                 clock=time.perf_counter, wall=time.time):
        self.outbox = outbox
        self.clock = clock
        self.wall = wall
        self.started = clock()
        self.subjects: dict[str, Subject] = {}
        self.named_goal_sets: dict[str, GoalSetState] = {}
        self.latency: LatencyRing
        self._configure(cfg, model, model_path)
        # counters (Status fields, then runtime extras)
        self.samples = 0
        self.predictions = 0
        self.malformed = 0
        self.overruns = 0
        self.gaps = 0
        self.out_of_order = 0
        self.errors: dict[str, int] = {}
        self.extra = {"accepted": 0, "refused": 0, "forecasts": 0, "forecasts_reused": 0, "forecasts_skipped": 0, "answers_reused": 0, "reaches": 0,
                      "rest_resets": 0, "stale_gaze": 0, "goal_set_changes": 0, "queries": 0,
                      "ticks": 0, "late_ticks": 0, "reloads": 0, "forgotten_subjects": 0, "held": 0, "reach_splits": 0,
                      "goal_set_restarts": 0}
        self.inbox_drops = lambda: 0  # set by the loop owner (Inbox.dropped, samples only)
        self.query_drops = lambda: 0  # likewise: queries the full inbox finalised unanswered
        self._status_seq = 0
        self._error_seq = 0
        self._error_counts: dict[tuple[str, str], int] = {}
        self._report_window = (0.0, 0)
        self._last_status = -math.inf
        self.refused_reloads = 0
        self._active: dict[str, Subject] = {}  # subjects the tick checks for staleness
        self._sweep: list[str] = []  # the forgetting sweep's round of subject names
        self._sweep_at = 0

    # -- configuration ---------------------------------------------------------------------------
    def _configure(self, cfg: Config, model, model_path: str) -> None:
        self.cfg = cfg
        self.model = model
        self.model_path = model_path
        self.prefix = cfg.daemon.prefix
        # key -> subject (or None) per input kind: parsing is a pure function of prefix and key
        self._subject_of_key: dict[str, dict[str, str | None]] = {HAND: {}, GAZE: {}, GOALS: {}}
        # a model without dynamics (grid, MEDIRL) serves posteriors only
        self.forecasts = cfg.posterior.forecast and getattr(model, "forecasts", True)
        self.budget_s = cfg.daemon.budget_ms / 1e3
        self.forecast_deadline_s = (cfg.daemon.budget_ms - cfg.daemon.forecast_reserve_ms) / 1e3
        if not hasattr(self, "forecast_cost_s"):
            self.forecast_cost_s = 0.0  # running mean of the forecast's measured cost
        self.config_goal_sets = {n: GoalSetState.of(g) for n, g in cfg.goal_sets.items()}
        self.calibration = load_calibration(cfg)  # validated when the configuration was loaded
        if not hasattr(self, "latency") or self.latency.size != cfg.daemon.latency_window:
            self.latency = LatencyRing(cfg.daemon.latency_window)
        # a reload keeps the counts; the subjects' states restart with their beliefs (from
        # state_dir when configured)
        counts = self.adaptation.counts if hasattr(self, "adaptation") else None
        self.adaptation = Adaptation(cfg.adaptation, model)
        if counts is not None:
            self.adaptation.counts.update(counts)

    def reconfigure(self, cfg: Config, model, model_path: str = "") -> None:
        """Adopt a reloaded configuration and model; every subject restarts its belief."""
        self._configure(cfg, model, model_path)
        for name, subject in list(self.subjects.items()):
            goal_set = subject.goal_set if subject.own_goal_set else self._shared_goal_set(subject.goal_set)
            self.subjects[name] = self._new_subject(name, goal_set, subject.own_goal_set)
        self.extra["reloads"] += 1

    def _shared_goal_set(self, current: GoalSetState | None) -> GoalSetState | None:
        if current is not None:
            found = self.named_goal_sets.get(current.name) or self.config_goal_sets.get(current.name)
            if found is not None:
                return found
        default = self.cfg.daemon.default_goal_set
        # a named goal set received over Zenoh replaces the configured one of the same name
        return self.named_goal_sets.get(default) or self.config_goal_sets.get(default)

    # -- subjects --------------------------------------------------------------------------------
    def _new_subject(self, name: str, goal_set: GoalSetState | None, own: bool) -> Subject:
        post = self.model.new_posterior(goal_set.positions) if goal_set is not None else None
        subject = Subject(name=name, goal_set=goal_set, own_goal_set=own, track=self.model.new_track(),
                          posterior=post, detector=ReachDetector.from_settings(self.cfg.reach))
        subject.last_input = self.clock()
        subject.time_scale = self.adaptation.scale_for(name)
        self._attach_goal_models(subject)
        return subject

    def _attach_goal_models(self, subject: Subject) -> None:
        G = len(subject.goal_set.ids) if subject.goal_set is not None else 0
        hazard = self.cfg.posterior.intent_switch_hazard
        subject.switch = IntentSwitchFilter(hazard, G) if hazard > 0 and G else None
        subject.gaze = None
        subject.gaze_fresh = False
        if G and self.cfg.posterior.use_gaze:
            try:
                from intentd.daemon.gaze import GazePrior
            except ImportError:  # gaze model not installed: gaze is validated and counted only
                return
            subject.gaze = GazePrior(subject.goal_set.positions, stale_after_s=self.cfg.input.stale_gaze_s,
                                     average_frames=self.cfg.posterior.gaze_average_frames,
                                     viewpoint=self.cfg.posterior.gaze_viewpoint or None)

    def _subject(self, name: str, key: str) -> Subject | None:
        subject = self.subjects.get(name)
        if subject is None:
            if len(self.subjects) >= self.cfg.daemon.max_subjects:
                self._refuse("too-many-subjects", key, None, f"{len(self.subjects)} subjects tracked")
                return None
            subject = self._new_subject(name, self._shared_goal_set(None), own=False)
            self.subjects[name] = subject
        return subject

    # -- errors ----------------------------------------------------------------------------------
    def _count(self, reason: str) -> None:
        self.errors[reason] = self.errors.get(reason, 0) + 1

    def _refuse(self, reason: str, key: str, field_name: str | None, detail: str, *, malformed: bool = False) -> None:
        """An input not used: counted by reason and reported (rate-limited) on the errors key."""
        self._count(reason)
        self.extra["refused"] += 1
        if malformed:
            self.malformed += 1
        elif reason == "out-of-order":
            self.out_of_order += 1
        self._report(reason, key, field_name, detail)

    def _report(self, reason: str, key: str, field_name: str | None, detail: str) -> None:
        counted = (reason, key[:200])
        if counted not in self._error_counts and len(self._error_counts) > 4096:
            self._error_counts.clear()  # bounded memory under a flood of distinct keys
        self._error_counts[counted] = self._error_counts.get(counted, 0) + 1
        now = self.clock()
        window_start, sent = self._report_window
        if now - window_start >= 1.0:
            window_start, sent = now, 0
        if sent >= MAX_ERROR_REPORTS_PER_S:
            self._report_window = (window_start, sent)
            return
        self._report_window = (window_start, sent + 1)
        self._error_seq += 1
        try:
            report = m.ErrorReport(t=self._wall(), seq=self._error_seq, reason=reason,
                                   field=_short_ident(field_name), key=_safe_text(key),
                                   detail=_safe_text(detail), count=self._error_counts[counted])
            self.outbox.publish_error(m.encode_error(report))
        except m.MessageError as exc:  # never lose the count over a report that cannot be built
            log.debug("error report not sent: %s", exc)

    def _wall(self) -> float:
        return min(max(self.wall(), 0.0), m.MAX_TIME_S)

    # -- input -----------------------------------------------------------------------------------
    def handle(self, item: InboxItem) -> None:
        """One inbox item, whatever it holds; never raises for bad input."""
        if item.kind == HAND:
            self.on_hand(item.key, item.payload, item.arrived)
        elif item.kind == GAZE:
            self.on_gaze(item.key, item.payload, item.arrived)
        elif item.kind == GOALS:
            self.on_subject_goals(item.key, item.payload)
        elif item.kind == GOAL_SET:
            self.on_named_goal_set(item.key, item.payload)
        elif item.kind == BELIEF_QUERY:
            self.on_belief_query(item.payload)
        elif item.kind == STATUS_QUERY:
            self.on_status_query(item.payload)

    def _ordered(self, clock: ModalityClock, t: float, seq: int, key: str, msg=None):
        """Apply the ordering rules (PROTOCOL.md section 7): returns None (refused, or held),
        ``"ok"``, or ``("restart", held_msg)`` when the clock jumped at the held sample.

        A sample more than ``clock_jump_s`` away from the stream's clock is held, not acted on:
        the next sample decides. If it follows the held one, the sender's clock jumped and the
        track restarts from the held sample; if it follows the old clock, the held one was a
        stray (a late or early packet) and is dropped as out-of-order -- one stray sample
        cannot end a reach. Gaps count across a jump as anywhere else."""
        jump = self.cfg.input.clock_jump_s
        held = clock.held
        restart = None
        if held is not None:
            clock.held = None
            self.extra["held"] -= 1
            held_t, held_seq, held_msg = held
            if 0.0 < t - held_t <= jump:  # the stream goes on from the held sample: a real jump
                self.extra["accepted"] += 1
                self._count("clock-jump")
                self._report("clock-jump", key, "t", f"t jumped by {held_t - clock.last_t:.6g} s: track restarted")
                self._count_gap(clock, held_seq)
                clock.last_t, clock.last_seq = held_t, held_seq
                restart = ("restart", held_msg)
            else:
                self._refuse("out-of-order", key, "t", f"t={held_t!r} jumped from {clock.last_t!r} and the "
                             "stream did not follow it: a stray sample (dropped)")
        if clock.last_t is not None:
            step = t - clock.last_t
            if step > jump or step < -jump:
                clock.held = (t, seq, msg)
                self.extra["held"] += 1
                return restart  # a held sample after a confirmed jump cannot happen (it follows)
            if step <= 0:
                self._refuse("out-of-order", key, "t", f"t={t!r} is not after {clock.last_t!r}")
                self._fill_gap(clock, seq)
                return None
            self._count_gap(clock, seq)
        clock.last_t, clock.last_seq = t, seq
        return restart or "ok"

    def _count_gap(self, clock: ModalityClock, seq: int) -> None:
        """``seq > last + 1``: the missing numbers are gaps (the last gap is remembered, so a late
        sample filling it is not also a loss)."""
        last = clock.last_seq
        if last is not None and seq > last + 1:
            self.gaps += seq - last - 1
            clock.gap = (last + 1, seq - 1, set())

    def _fill_gap(self, clock: ModalityClock, seq: int) -> None:
        """A late sample whose number was counted missing arrived after all: not a gap (it is
        counted out-of-order instead); each number once, at most ``MAX_FILLED`` per gap."""
        gap = clock.gap
        if gap is not None and gap[0] <= seq <= gap[1] and seq not in gap[2] and len(gap[2]) < MAX_FILLED:
            gap[2].add(seq)
            self.gaps -= 1

    def _subject_name(self, key: str, kind: str, chunk: str) -> str | None:
        """``keys.parse_subject`` memoised per key (bounded: a flood of distinct keys clears it)."""
        known = self._subject_of_key[kind]
        try:
            return known[key]
        except KeyError:
            pass
        if len(known) >= MAX_KNOWN_KEYS:
            known.clear()
        name = known[key] = keys.parse_subject(self.prefix, key, chunk)
        return name

    def _admit(self, key: str, data: bytes, kind: str, chunk: str, decode):
        """Count an input, parse its key, decode it and find its subject: ``(subject, msg)``, or
        None once the refusal is counted and reported."""
        self.samples += 1
        name = self._subject_name(key, kind, chunk)
        if name is None:
            self._refuse("invalid-key", key, None, f"not a {{prefix}}/{{subject}}/{chunk} key")
            return None
        msg = decode(data)
        if isinstance(msg, m.DecodeError):
            self._refuse(msg.reason, key, msg.field, msg.message, malformed=True)
            return None
        subject = self._subject(name, key)
        return None if subject is None else (subject, msg)

    def on_hand(self, key: str, data: bytes, arrived: float) -> None:
        admitted = self._admit(key, data, HAND, "hand", m.decode_hand)
        if admitted is None:
            return
        subject, msg = admitted
        if subject.posterior is None:
            self._refuse("no-goal-set", key, None, "no goal set for this subject")
            return
        order = self._ordered(subject.hand, msg.t, msg.seq, key, (msg, arrived))
        if order is None:
            return
        point = self._workspace_point(key, msg)
        if point is None:
            return
        self.extra["accepted"] += 1
        subject.last_input = subject.hand.last_arrival = arrived
        if order != "ok":  # the clock jumped at the held sample: restart from it (section 7.2)
            markers = subject.detector.markers
            self._end_reach(subject, publish=subject.reaching)
            subject.detector.reset()
            subject.rest.clear()
            held, held_arrived = order[1]
            held_point = self._workspace_point(key, held)
            if held_point is not None:
                if markers and held.reach is None:  # a marked stream restarts at the held sample as at a "start"
                    subject.detector.state = REACH
                    self._start_reach(subject, held.t)
                self._hand_sample(subject, held, held_point, held_arrived, answer=True)  # answered late, but answered
        self._hand_sample(subject, msg, point, arrived, answer=True)

    def _workspace_point(self, key: str, msg: m.HandSample) -> tuple | None:
        """The sample's position in workspace metres, or None when it is refused (counted):
        low confidence and frames the daemon cannot map (PROTOCOL.md 4.1), never guessed at."""
        if msg.conf is not None and msg.conf < self.cfg.input.min_confidence:
            self._refuse("low-confidence", key, "conf",
                         f"conf {msg.conf:.3g} < input.min_confidence {self.cfg.input.min_confidence:g}")
            return None
        try:
            return hand_point(msg, self.calibration)
        except FrameError as exc:
            self._refuse(exc.reason, key, "frame", exc.detail)
            return None

    def _hand_sample(self, subject: Subject, msg: m.HandSample, point, arrived: float, answer: bool) -> None:
        try:
            event = subject.detector.update(msg.t, point, msg.reach)
        except ValueError as exc:  # the detector refuses nothing the decoder admits; belt and braces
            log.warning("reach detector: %s", exc)
            event = None
        if subject.reaching and msg.t - subject.reach_t0 > self.cfg.reach.max_reach_s:
            # longer than any reach: split it, the belief restarts here (bounds replays and work)
            self.extra["reach_splits"] += 1
            self._start_reach(subject, msg.t)
        if event is not None and event.kind == "start":
            self._start_reach(subject, event.t)
            if not event.forced:  # replay the samples since the onset the detector dated
                for t_r, p_r, seq_r in subject.rest:
                    if t_r >= event.t:
                        self._absorb(subject, t_r, p_r, seq_r)
            subject.rest.clear()
        if subject.reaching:
            self._absorb(subject, msg.t, point, msg.seq)
            if answer:
                self._answer(subject, arrived)
            if event is not None and event.kind == "end":
                # a marked end: the answer to its sample carries the posterior it completes (state
                # "reaching") and no "idle" answer follows; an end found from the speed is
                # announced by an "idle" answer to the sample that confirmed it. Either teaches
                # the subject's time scale.
                self._end_reach(subject, publish=not event.forced, completed=True)
        else:
            subject.rest.append((msg.t, point, msg.seq))

    def _start_reach(self, subject: Subject, t0: float = -math.inf) -> None:
        subject.reach_t0 = t0
        subject.forecast_cache = None
        subject.track.reset()
        subject.posterior.reset()
        subject.states.clear()
        subject.samples_in_reach = 0
        subject.reach_first = subject.reach_last = None
        if subject.switch is not None:
            subject.switch.reset(len(subject.goal_set.ids))
        subject.reaching = True
        self._active[subject.name] = subject
        self.extra["reaches"] += 1

    def _end_reach(self, subject: Subject, publish: bool, completed: bool = False) -> None:
        """End the reach; a ``completed`` one (its end detected or marked) teaches the subject's
        time scale (``daemon.model.adaptation.teach_reach``, the prequential replay's rule)."""
        was = subject.reaching
        if (completed and was and subject.time_scale is not None and subject.reach_first is not None
                and subject.goal_set is not None):
            (t0, p0), (t1, p1) = subject.reach_first, subject.reach_last
            if teach_reach(subject.time_scale, self.model, t0, t1, p0, p1, subject.goal_set.positions):
                self.adaptation.taught(subject.name, subject.time_scale)
        subject.reaching = False
        subject.track.reset()
        subject.states.clear()
        subject.samples_in_reach = 0
        subject.last_forecast = None
        subject.forecast_cache = None
        if subject.posterior is not None:
            subject.posterior.reset()
            if subject.switch is not None:
                subject.switch.reset(len(subject.goal_set.ids))
            subject.last_prob = None
            if was and publish and subject.last_sample is not None:
                self._publish(subject, state="idle")

    def _absorb(self, subject: Subject, t: float, point: np.ndarray, seq: int) -> None:
        """Resample, smooth, differentiate (HandTrack) and update the posterior per grid state."""
        post = subject.posterior
        if subject.gaze_fresh or subject.external_prior:
            self._apply_gaze_prior(subject, t)
        if subject.reach_first is None:
            subject.reach_first = (t, point)
        subject.reach_last = (t, point)
        scale = subject.time_scale
        # the person's own clock (identity until a reach has taught a time scale)
        t_model = t if scale is None else scale.warp(t, subject.reach_first[0])
        for _, x in subject.track.push(t_model, point):
            post.update(x)
            subject.states.append(x)
            if subject.switch is not None:
                subject.switch.step(post.log_likelihood)
        subject.samples_in_reach += 1
        subject.last_sample = (t, seq)

    def _apply_gaze_prior(self, subject: Subject, t: float) -> None:
        post = subject.posterior
        if subject.gaze is not None and subject.gaze_fresh:
            post.set_prior(subject.gaze.prior(max(t, subject.gaze_clock.last_t or t)))
            subject.external_prior = True
        elif subject.external_prior:
            # only when one is set: set_prior marks the posterior for recomputation, and without
            # a new grid state or prior its probabilities are unchanged
            post.set_prior(None)
            subject.external_prior = False

    def _probabilities(self, subject: Subject) -> np.ndarray:
        post = subject.posterior
        if subject.switch is None:
            return post.probabilities
        return subject.switch.probabilities(self._log_prior(subject), post.prior.floor)

    def _log_prior(self, subject: Subject) -> np.ndarray:
        """The posterior's goal prior (distance prior, Gaurav eq. 17, plus the gaze prior set on it,
        Mitra eq. 2): the switch filter applies it at readout exactly as the posterior does."""
        return subject.posterior.log_prior

    def _answer(self, subject: Subject, arrived: float) -> None:
        """Forecast if the budget allows, then publish the prediction answering the last sample."""
        prob = subject.posterior.probabilities if subject.switch is None else self._probabilities(subject)
        subject.last_prob = prob
        weights = prob.tolist()
        if not (self.forecasts and subject.posterior.steps > 0):
            subject.last_forecast = None
        else:
            cache = subject.forecast_cache
            if cache is not None and cache[0] == subject.posterior.steps:
                # no new grid state since the last forecast: the same per-goal paths (they depend on
                # the state and the horizon evidence only), re-weighted by the current posterior --
                # or, when the posterior has not moved either, the very same forecast
                if subject.last_forecast is None or subject.forecast_weights != weights:
                    subject.last_forecast = self._reweighted_forecast(prob, cache)
                    subject.forecast_weights = weights
                self.extra["forecasts_reused"] += 1
            else:
                subject.last_forecast = None
                # measured before the forecast: what is left of the budget must hold the forecast's
                # expected cost (a running mean of its measured cost) and the reserve for publishing
                start = self.clock()
                if start - arrived + self.forecast_cost_s <= self.forecast_deadline_s:
                    subject.last_forecast = self._forecast(subject, prob)
                    subject.forecast_weights = weights
                    cost = min(self.clock() - start, self.budget_s)
                    self.forecast_cost_s += 0.1 * (cost - self.forecast_cost_s)
                    self.extra["forecasts"] += 1
                else:
                    self.extra["forecasts_skipped"] += 1
                    # forget a slow spell (a first call, a noisy neighbour) so forecasts resume
                    self.forecast_cost_s *= 0.98
        self._publish(subject, state="reaching", arrived=arrived, weights=weights)

    def _forecast(self, subject: Subject, prob: np.ndarray) -> m.Forecast | None:
        steps = self.cfg.posterior.forecast_steps
        fc = subject.posterior.forecast(steps=steps, with_cov=self.cfg.posterior.forecast_covariance, weights=prob)
        cov = None if fc.cov is None else 0.5 * (fc.cov + np.swapaxes(fc.cov, -1, -2))
        message = self._forecast_message(fc.means, fc.mixture, cov)
        subject.forecast_cache = (subject.posterior.steps, fc.means, cov, message)
        return message

    def _reweighted_forecast(self, prob: np.ndarray, cache: tuple) -> m.Forecast | None:
        """The cached forecast's paths with the mixture of the current posterior: only the mixture
        is new, so only it is checked (``Forecast.reweighted``); a refused forecast is rebuilt and
        refused (and counted) again, as a fresh one would be."""
        _, means, cov, validated = cache
        if validated is None:
            return self._forecast_message(means, _mixture(prob, means), cov)
        try:
            return validated.reweighted(_mixture(prob, validated.mean))
        except m.MessageError as exc:
            self._count("forecast-invalid")
            log.debug("forecast dropped: %s", exc)
            return None

    def _forecast_message(self, means: np.ndarray, mixture: np.ndarray, cov: np.ndarray | None) -> m.Forecast | None:
        """The forecast message of per-goal paths and their mixture ``sum_g P(g) mean_g``."""
        try:
            return m.Forecast(dt=self.model.dt, mean=means, mixture=mixture, cov=cov)
        except m.MessageError as exc:  # e.g. a diverging path beyond the position bound
            self._count("forecast-invalid")
            log.debug("forecast dropped: %s", exc)
            return None

    def _publish(self, subject: Subject, state: str, arrived: float | None = None,
                 weights: list | None = None) -> None:
        """Publish the subject's current belief answering its last sample (``weights``: the
        belief's probabilities as a list, when the caller has them)."""
        t, seq = subject.last_sample
        if state == "idle" or subject.last_prob is None:
            G = len(subject.goal_set.ids)
            prob = np.full(G, 1.0 / G)
        else:
            prob = subject.last_prob
        if arrived is not None:
            proc_s = self.clock() - arrived
            overrun = proc_s > self.budget_s
            subject.last_proc_us, subject.last_overrun = proc_s * 1e6, overrun
        forecast = subject.last_forecast if state == "reaching" else None
        goal_set = subject.goal_set
        if weights is None or prob is not subject.last_prob:
            weights = prob.tolist()
        try:
            template = subject.template
            if (template is None or subject.template_for[0] is not goal_set or subject.template_for[1] != state
                    or subject.template_for[2] is not forecast or subject.template_for[3] != weights):
                # the belief moved: encode its fields once (PredictionTemplate); until it moves
                # again, an answer costs the five per-sample fields only
                if subject.checked_goal_set is goal_set:
                    # names and ids were checked with this goal set; t and seq come from a decoded
                    # sample; prob is checked, map and entropy derived from it (Prediction.trusted)
                    msg = m.Prediction.trusted(
                        t=t, seq=seq, subject=subject.name, goal_set=goal_set.name, ids=goal_set.ids, prob=prob,
                        state=state, forecast=forecast, proc_us=_proc_us(subject.last_proc_us),
                        overrun=subject.last_overrun, stamp=self._wall())
                else:
                    msg = self._prediction(m.Prediction, subject, prob, state)
                    subject.checked_goal_set = goal_set
                template = subject.template = m.PredictionTemplate(msg)
                subject.template_for = (goal_set, state, forecast, weights)
            else:
                self.extra["answers_reused"] += 1
            payload = template.encode(t=t, seq=seq, proc_us=_proc_us(subject.last_proc_us),
                                      overrun=subject.last_overrun, stamp=self._wall())
        except m.MessageError as exc:
            self._count("internal-error")
            log.error("prediction for %s not encodable: %s", subject.name, exc)
            return
        self.outbox.publish_prediction(subject.name, payload)
        self.predictions += 1
        if arrived is not None:
            # latency and overrun are measured at publication, the end of the sample's way
            proc_s = self.clock() - arrived
            self.latency.add(proc_s * 1e6)
            if proc_s > self.budget_s:
                self.overruns += 1

    def _prediction(self, cls, subject: Subject, prob: np.ndarray, state: str, **extra):
        t, seq = subject.last_sample
        ids = subject.goal_set.ids
        best = int(np.argmax(prob))
        return cls(t=t, seq=seq, subject=subject.name, goal_set=subject.goal_set.name, ids=ids,
                   prob=prob, map=ids[best], entropy=m.entropy_nats(prob), state=state,
                   forecast=subject.last_forecast if state == "reaching" else None,
                   proc_us=_proc_us(subject.last_proc_us), overrun=subject.last_overrun,
                   stamp=self._wall(), **extra)

    # -- gaze --------------------------------------------------------------------------------------
    def on_gaze(self, key: str, data: bytes, arrived: float) -> None:
        admitted = self._admit(key, data, GAZE, "gaze", m.decode_gaze)
        if admitted is None:
            return
        subject, msg = admitted
        order = self._ordered(subject.gaze_clock, msg.t, msg.seq, key)
        if order is None:
            return
        if order != "ok" and subject.gaze is not None:  # the clock jumped (the held sample is not replayed)
            subject.gaze.reset()
        subject.last_input = arrived
        if subject.gaze is None:  # no goal set or no gaze model: validated and counted only
            self.extra["accepted"] += 1
            return
        point = self._gaze_point(msg, subject.goal_set.positions)
        try:
            subject.gaze.push(msg.t, point)
        except ValueError as exc:
            self._refuse("gaze-invalid", key, None, str(exc))
            return
        self.extra["accepted"] += 1
        if msg.valid:
            subject.gaze_clock.last_arrival = arrived
            subject.gaze_fresh = True
            self._active[subject.name] = subject

    def _gaze_point(self, msg: m.GazeSample, goals: np.ndarray) -> np.ndarray:
        """The 3D gaze point in the workspace: ``p`` when sent; for a bare ray, the point of the ray
        closest to the goal set's centroid (``o + max(0, d.(c - o)) d``); NaN for an invalid sample
        (a blink). With a calibration, points map by ``A x + b`` and directions by ``A d``."""
        if not msg.valid:
            return np.full(3, np.nan)
        cal = self.calibration
        if msg.p is not None:
            p = np.asarray(msg.p, dtype=float)
            return p if cal is None else cal.apply(p)
        o, d = np.asarray(msg.origin, dtype=float), np.asarray(msg.dir, dtype=float)
        if cal is not None:
            o = cal.apply(o)
            d = cal.A @ d
            d = d / np.linalg.norm(d)
        return o + max(0.0, float(d @ (goals.mean(axis=0) - o))) * d

    # -- goal sets -----------------------------------------------------------------------------------
    def on_subject_goals(self, key: str, data: bytes) -> None:
        admitted = self._admit(key, data, GOALS, "goals", m.decode_goal_set)
        if admitted is None:
            return
        subject, msg = admitted
        self.extra["accepted"] += 1
        self._change_goal_set(subject, GoalSetState.of(msg), own=True)

    def on_named_goal_set(self, key: str, data: bytes) -> None:
        self.samples += 1
        name = keys.parse_goal_set(self.prefix, key)
        if name is None:
            self._refuse("invalid-key", key, None, "not a {prefix}/goals/{name} key")
            return
        msg = m.decode_goal_set(data)
        if isinstance(msg, m.DecodeError):
            self._refuse(msg.reason, key, msg.field, msg.message, malformed=True)
            return
        if msg.name != name:
            self._refuse("goal-set-name", key, "name", f"message names {msg.name!r}, key names {name!r}")
            return
        self.extra["accepted"] += 1
        state = GoalSetState.of(msg)
        self.named_goal_sets[name] = state
        for subject in self.subjects.values():
            current = subject.goal_set
            if not subject.own_goal_set and (current is None or current.name == name):
                self._change_goal_set(subject, state, own=False)

    def _change_goal_set(self, subject: Subject, goal_set: GoalSetState, own: bool) -> None:
        """Take a new goal set at once. Mid-reach, the reach's grid states are replayed into the
        posterior over the new goals (the Riccati cache is shared, so this is G x K small work)."""
        self.extra["goal_set_changes"] += 1
        subject.goal_set, subject.own_goal_set = goal_set, own
        if subject.posterior is None:
            subject.posterior = self.model.new_posterior(goal_set.positions)
        else:
            subject.posterior.reset(goal_positions=goal_set.positions)
        self._attach_goal_models(subject)
        subject.last_forecast = None
        subject.forecast_cache = None
        if subject.reaching and subject.states:
            post = subject.posterior
            post.set_prior(None)
            subject.external_prior = False
            now = self.clock()
            if now - subject.last_goal_set_replay < GOAL_SET_REPLAY_PERIOD_S:
                # changes faster than the replay period: the belief restarts from the next sample
                # instead of replaying the reach again (one bounded replay per period per subject)
                self.extra["goal_set_restarts"] += 1
                subject.states.clear()
                subject.track.reset()
                subject.samples_in_reach = 0
                subject.last_prob = None
                return
            subject.last_goal_set_replay = now
            for x in subject.states:
                post.update(x)
                if subject.switch is not None:
                    subject.switch.step(post.log_likelihood)
            subject.last_prob = self._probabilities(subject)
            self._publish(subject, state="reaching")
        else:
            subject.last_prob = None

    # -- queries -------------------------------------------------------------------------------------
    def belief(self, name: str) -> m.Belief | None:
        subject = self.subjects.get(name)
        if subject is None or subject.goal_set is None or subject.last_sample is None:
            return None
        if subject.reaching and subject.last_prob is not None:
            prob, state = subject.last_prob, "reaching"
        else:
            G = len(subject.goal_set.ids)
            prob, state = np.full(G, 1.0 / G), "idle"
        log_prob = np.log(np.maximum(prob, 1e-300))
        return self._prediction(m.Belief, subject, prob, state, steps=subject.samples_in_reach if state == "reaching" else 0,
                                log_prob=log_prob)

    def on_belief_query(self, query) -> None:
        self.extra["queries"] += 1
        key = str(query.key_expr)
        name = keys.parse_subject(self.prefix, key, "belief")
        belief = self.belief(name) if name is not None else None
        if belief is None:
            self.outbox.reply(query, key, None, error=b"unknown subject or no hand sample yet: " + key.encode()[:200])
            return
        self.outbox.reply(query, keys.belief_key(self.prefix, name), m.encode_belief(belief))

    def on_status_query(self, query) -> None:
        self.extra["queries"] += 1
        self.outbox.reply(query, keys.status_key(self.prefix, self.cfg.daemon.id), self.encoded_status())

    def status(self) -> m.Status:
        """The status message; every counter saturates at the encoding's bound (``MAX_SEQ``), so
        no count, however it grew, can make the status unencodable."""
        self._status_seq += 1
        model_info: dict = {"kind": getattr(self.model, "kind", "?"), "dt": float(self.model.dt),
                            "path": _safe_text(self.model_path),
                            "horizon": getattr(getattr(self.model, "horizon", None), "mode", "?"),
                            "budget_ms": self.cfg.daemon.budget_ms,
                            "intent_switch_hazard": self.cfg.posterior.intent_switch_hazard}
        model_info.update({f"runtime.{k}": _saturated(v) for k, v in self.extra.items()})
        model_info["runtime.queries_dropped"] = _saturated(self.query_drops())
        model_info["runtime.refused_reloads"] = _saturated(self.refused_reloads)
        model_info.update({f"runtime.{k}": _saturated(v) for k, v in self.adaptation.counts.items()})
        model_info["adaptation.enabled"] = self.adaptation.enabled
        model_info["adaptation.subjects_adapted"] = sum(
            1 for s in self.subjects.values() if s.time_scale is not None and s.time_scale.reaches)
        errors = {k: _saturated(v) for k, v in sorted(self.errors.items(), key=lambda kv: -kv[1])[: m.MAX_MAP_ENTRIES]}
        return m.Status(t=self._wall(), seq=_saturated(self._status_seq), daemon=self.cfg.daemon.id,
                        uptime_s=min(max(0.0, self.clock() - self.started), m.MAX_TIME_S),
                        samples=_saturated(self.samples), predictions=_saturated(self.predictions),
                        malformed=_saturated(self.malformed), overruns=_saturated(self.overruns),
                        drops=_saturated(self.inbox_drops()), gaps=_saturated(self.gaps),
                        out_of_order=_saturated(self.out_of_order), errors=errors,
                        subjects=tuple(sorted(self.subjects))[: m.MAX_SUBJECTS],
                        latency_us=self.latency.percentiles(), model=model_info)

    def encoded_status(self) -> bytes:
        """The status, encoded; should the full message ever fail to encode (a bug), a reduced one
        that names the failure: a status request is always answered."""
        try:
            return m.encode_status(self.status())
        except Exception as exc:  # noqa: BLE001 -- status must never stop; the cause is logged
            self._count("internal-error")
            log.error("status not encodable (%s); sending a reduced status", exc)
            return m.encode_status(m.Status(
                t=self._wall(), seq=_saturated(self._status_seq), daemon=self.cfg.daemon.id, uptime_s=0.0,
                samples=0, predictions=0, malformed=0, overruns=0, drops=0, gaps=0, out_of_order=0,
                errors={"status-unencodable": 1}, subjects=(), latency_us={"p50": 0.0, "p99": 0.0, "max": 0.0},
                model={"error": _safe_text(str(exc))}))

    def status_line(self) -> str:
        """One line for systemd's STATUS=."""
        reaching = sum(s.reaching for s in self.subjects.values())
        return (f"{len(self.subjects)} subjects ({reaching} reaching), {self.samples} samples, "
                f"{self.predictions} predictions, {self.malformed} malformed, {self.overruns} overruns, "
                f"{self.inbox_drops()} drops")

    def publish_status(self) -> None:
        self.outbox.publish_status(self.encoded_status())

    # -- the tick ------------------------------------------------------------------------------------
    def drop_subject(self, name: str) -> bool:
        """Forget ``name`` at once and publish nothing for it (its group moved it to another
        daemon, which answers it from now on); False when it was not tracked."""
        subject = self.subjects.pop(name, None)
        self._active.pop(name, None)
        self.outbox.forget_subject(name)
        return subject is not None

    def tick(self, now: float) -> None:
        """Fixed-rate work: staleness, forgetting, optional per-tick predictions, the status.

        The tick's cost does not grow with idle subjects: staleness is checked for the *active*
        ones (reaching, or with fresh gaze), and forgetting sweeps at most ``FORGET_SWEEP`` subjects
        per tick, round robin (a full sweep of 10,000 subjects takes under a second at 60 Hz,
        against ``forget_subject_s`` of 30 s)."""
        self.extra["ticks"] += 1
        stale_hand, stale_gaze = self.cfg.input.stale_hand_s, self.cfg.input.stale_gaze_s
        forget = self.cfg.input.forget_subject_s
        if self._sweep_at >= len(self._sweep):
            self._sweep, self._sweep_at = list(self.subjects), 0
        end = self._sweep_at + FORGET_SWEEP
        for name in self._sweep[self._sweep_at:end]:
            subject = self.subjects.get(name)
            if subject is not None and now - subject.last_input > forget:
                del self.subjects[name]
                self._active.pop(name, None)
                self.outbox.forget_subject(name)
                self.extra["forgotten_subjects"] += 1
        self._sweep_at = end
        for name, subject in list(self._active.items()):
            if self.subjects.get(name) is not subject or not (subject.reaching or subject.gaze_fresh):
                del self._active[name]
                continue
            if subject.reaching and now - subject.hand.last_arrival > stale_hand:
                self._end_reach(subject, publish=True)
                subject.detector.reset()
                self.extra["rest_resets"] += 1
            if subject.gaze_fresh and now - subject.gaze_clock.last_arrival > stale_gaze:
                subject.gaze_fresh = False  # the gaze prior is uniform again from the next sample
                self.extra["stale_gaze"] += 1
            if self.cfg.daemon.publish_every_tick and subject.reaching and subject.last_prob is not None:
                self._publish(subject, state="reaching")
        if now - self._last_status >= self.cfg.daemon.status_period_s:
            self._last_status = now
            self.publish_status()


class Loop:
    """The fixed-rate control loop: sleeps on the inbox until input or the next tick (``dt``), drains
    the inbox, runs ``Runtime.tick`` and pings the watchdog -- all in the calling thread."""

    MAX_BATCH = 512  # inputs handled at most between two turns of the loop

    def __init__(self, runtime: Runtime, inbox: Inbox, watchdog=None, notifier=None, clock=time.perf_counter):
        self.runtime = runtime
        self.notifier = notifier
        self._status_line_at = -math.inf
        self.inbox = inbox
        self.watchdog = watchdog
        self.clock = clock
        self.stop_requested = False
        self.reload_requested = False
        self.on_reload = None  # callable run in the loop thread when reload_requested
        self._soon: deque = deque()  # callables other threads hand to the loop thread
        runtime.inbox_drops = lambda: sum(n for kind, n in inbox.dropped.items() if kind not in QUERY_KINDS)
        runtime.query_drops = lambda: sum(inbox.dropped[kind] for kind in QUERY_KINDS)

    def request_stop(self) -> None:
        self.stop_requested = True
        self.inbox.wake()

    def call_soon(self, fn) -> None:
        """Run ``fn`` in the loop thread at its next turn (from any thread)."""
        self._soon.append(fn)
        self.inbox.wake()

    def request_reload(self) -> None:
        self.reload_requested = True
        self.inbox.wake()

    def run(self) -> None:
        runtime, inbox = self.runtime, self.inbox
        next_tick = self.clock()
        while not self.stop_requested:
            now = self.clock()
            if now >= next_tick:
                try:
                    runtime.tick(now)
                except Exception:  # as for inputs: a bug is counted and logged, the loop goes on
                    runtime._count("internal-error")
                    log.exception("tick")
                if self.watchdog is not None:
                    self.watchdog.tick()
                if self.notifier is not None and now - self._status_line_at >= max(1.0, runtime.cfg.daemon.status_period_s):
                    self._status_line_at = now
                    self.notifier.status(runtime.status_line())
                dt = runtime.model.dt
                next_tick += dt
                if next_tick < now:  # fell behind by more than a tick: do not burst to catch up
                    runtime.extra["late_ticks"] += 1
                    next_tick = now + dt
            if self.reload_requested:
                self.reload_requested = False
                if self.on_reload is not None:
                    self.on_reload()
            while self._soon:
                try:
                    self._soon.popleft()()
                except Exception:  # as for inputs: counted and logged, the loop goes on
                    runtime._count("internal-error")
                    log.exception("deferred call")
            inbox.wait(next_tick - self.clock())
            clock = self.clock
            for _ in range(self.MAX_BATCH):
                # time-sliced: once the next tick is due, the tick (staleness, status, watchdog)
                # runs before any further input, whatever the burst costs per item
                if clock() >= next_tick:
                    break
                item = inbox.pop()
                if item is None:
                    break
                try:
                    runtime.handle(item)
                except Exception:  # a bug must not kill the daemon: count it, log it, go on
                    runtime._count("internal-error")
                    log.exception("handling %s on %s", item.kind, item.key)
                    if item.kind in (BELIEF_QUERY, STATUS_QUERY):
                        try:
                            item.payload.drop()
                        except Exception:
                            pass


def _mixture(prob: np.ndarray, means: np.ndarray) -> np.ndarray:
    """The mixture path ``sum_g P(g) mean_g`` (S, 3) of per-goal paths (G, S, 3): one (G) x (G, 3S)
    product."""
    return (prob @ means.reshape(len(prob), -1)).reshape(means.shape[1], 3)


def _saturated(count) -> int:
    """A counter as the status encodes it: saturating at ``MAX_SEQ`` (2^64 - 1) instead of
    overflowing the encoding."""
    return count if type(count) is not int else min(max(count, 0), m.MAX_SEQ)


def _proc_us(value: float) -> float:
    """A processing time as the contract bounds it: [0, MAX_PROC_US] us."""
    return min(max(value, 0.0), m.MAX_PROC_US)


def _safe_text(text: str) -> str:
    text = str(text)
    if len(text.encode("utf-8", "replace")) > MAX_TEXT:
        text = text.encode("utf-8", "replace")[:MAX_TEXT].decode("utf-8", "ignore")
    return text.encode("utf-8", "replace").decode("utf-8")


def _short_ident(name: str | None) -> str | None:
    if not name:
        return None
    name = "".join(c for c in name if c.isprintable())[:60]
    return name or None
