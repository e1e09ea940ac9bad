"""The daemon's runtime: the subjects, and what each input does to them.

The way of one hand sample (five files):

1. ``daemon/zenoh_io.py``: the Zenoh callback hands ``(kind, key, payload)`` to the
   :class:`Dispatcher` (here), which runs it at once on that thread when the runtime is free, else
   queues it for the loop (``daemon/loop.py``);
2. :meth:`Runtime.on_hand` (here): ``daemon/admission.py`` counts it, parses its key, decodes it
   (``protocol.messages.decode_hand``), maps it to the workspace and checks its time and sequence
   number against the subject's stream;
3. ``daemon/subject.py``: the reach detector, then ``Subject.absorb``: the model's track turns the
   sample into states, one ``posterior.update`` per state;
4. ``daemon/answering.py``: the forecast if the budget allows, the prediction encoded and put on
   ``{prefix}/{subject}/prediction`` through the :class:`Outbox` (``zenoh_io`` in the daemon).

Per subject, exactly what ``intentd predict`` does for an episode: at reach onset
``track.reset(); posterior.reset()``; for each hand sample ``for (t_k, x) in track.push(t, p):
posterior.update(x)``, after ``posterior.observe(t, p)``; the prediction answering that sample
carries ``posterior.probabilities``.

Every input's outcome is counted (``daemon.counters``); refusals are also reported on the errors key
(``daemon.reporting``, reasons in ``REFUSALS``). Staleness uses the daemon's monotonic clock: no hand
sample for ``stale_hand_s`` ends the reach (the belief resets: the hand is at rest or lost); gaze
older than ``stale_gaze_s`` stops counting (the gaze prior returns to uniform). The runtime does no
I/O of its own and needs no locks of its own: the dispatcher's lock serialises every call into it.

Threads: Zenoh's receive threads run the subscribers' and queryables' callbacks (``zenoh_io``);
the loop thread runs the tick, reloads and deferred calls (``daemon.loop``).

Who owns a subject's state: whoever holds :attr:`Dispatcher.lock`. Every call into the
:class:`Runtime` is made with it held, so the runtime sees one input at a time.

The way of an input (:meth:`Dispatcher.put`, on the Zenoh thread) with ``receive = "direct"``:

- when the inbox is empty, the loop is not waiting for the lock and the lock is free, the input is
  handled right there on the Zenoh thread (no hand-over to another thread: that hop costs a
  thread wake-up and a GIL hand-over per sample);
- otherwise it is appended to the bounded :class:`~intentd.daemon.inbox.Inbox` (a full inbox drops
  and counts it) and the loop handles it, in arrival order, at its next turn.

No input is handled twice or lost uncounted: each is either handled at once under the lock or
appended to the inbox, from which only the loop pops it, once, under the lock. Order within a
subject is kept: an input is handled directly only when nothing is queued before it. The work per
callback is bounded as everywhere (one input; the per-sample budget and overrun counting are the
runtime's), no callback blocks on I/O (predictions are non-blocking puts), and the loop cannot be
starved: while it waits for the lock, new inputs are queued rather than handled, so it gets the
lock after at most the input in hand.

``receive = "queue"`` (the default) sends every input through the inbox to the loop thread.
Why not direct by default: measured, the direct path saves the hand-over at the median, but in a
burst of samples its answers -- puts made on Zenoh's receive thread -- are dropped by Zenoh when
they cannot be sent within the congestion control's ``wait_before_drop`` (1 ms by default), which
the same burst through the queue never showed (README, "The receive path").
"""
from __future__ import annotations

import logging
import math
import threading
import time
from typing import Protocol

from intentd.daemon.adaptation import Adaptation
from intentd.daemon.admission import OK, Admission, StreamOrder
from intentd.daemon.answering import Answerer
from intentd.daemon.config import Config, load_calibration
from intentd.daemon.counters import Counters, LatencyRing
from intentd.daemon.inbox import BELIEF_QUERY, GAZE, GOAL_SET, GOALS, HAND, LABEL, QUERY_KINDS, STATUS_QUERY, Inbox, InboxItem
from intentd.daemon.model.adaptation import reach_lesson
from intentd.daemon.model.served import ServedModel, served_model

from intentd.daemon.reach import REACH, ReachDetector
from intentd.daemon.reporting import NOTICES, REFUSALS, ErrorReporter
from intentd.daemon.status import encoded_status, status_line, status_message
from intentd.daemon.subject import CompletedReach, GoalSetState, Subject
from intentd.protocol import keys
from intentd.protocol import messages as m

__all__ = ["Dispatcher", "Outbox", "Runtime", "REFUSALS", "NOTICES"]

log = logging.getLogger("intentd.runtime")

FORGET_SWEEP = 256  # subjects the tick checks for forgetting, round robin
GOAL_SET_REPLAY_PERIOD_S = 1.0  # a subject's goal-set change replays its reach at most this often


class Outbox(Protocol):
    """Where the runtime's output goes (``ZenohIO`` in the daemon)."""

    def publish_prediction(self, subject: str, payload: bytes) -> None: ...
    def publish_status(self, payload: bytes) -> None: ...
    def publish_error(self, payload: bytes) -> None: ...
    def reply(self, query, key: str, payload: bytes | None, error: bytes | None = None) -> None: ...
    def forget_subject(self, subject: str) -> None: ...


class Runtime:
    """All per-subject state and the handling of every input; no I/O of its own (see ``Outbox``)."""

    def __init__(self, cfg: Config, model, outbox: Outbox, *, model_path: str = "",
                 clock=time.perf_counter, wall=time.time):
        self.outbox = outbox
        self.clock = clock
        self.wall = wall
        self.started = clock()
        self.counters = Counters()
        self.reporter = ErrorReporter(self.counters, outbox, clock, wall)
        self.subjects: dict[str, Subject] = {}
        self.named_goal_sets: dict[str, GoalSetState] = {}
        self.latency: LatencyRing | None = None
        self.adaptation: Adaptation | None = None
        self.answerer: Answerer | None = None
        self._configure(cfg, model, model_path)
        self.inbox_drops = lambda: 0  # set by the loop owner (inputs dropped, samples only)
        self.query_drops = lambda: 0  # likewise: queries finalised unanswered
        self.refused_reloads = 0
        self._status_seq = 0
        self._last_status = -math.inf
        self._active: dict[str, Subject] = {}  # subjects the tick checks for staleness
        self._sweep: list[str] = []  # the forgetting sweep's round of subject names
        self._sweep_at = 0

    # counters as attributes, as the Status message names them
    samples = property(lambda self: self.counters.samples)
    predictions = property(lambda self: self.counters.predictions)
    malformed = property(lambda self: self.counters.malformed)
    overruns = property(lambda self: self.counters.overruns)
    gaps = property(lambda self: self.counters.gaps)
    out_of_order = property(lambda self: self.counters.out_of_order)
    errors = property(lambda self: self.counters.errors)
    extra = property(lambda self: self.counters.extra)

    # -- configuration ---------------------------------------------------------------------------
    def _configure(self, cfg: Config, model, model_path: str) -> None:
        self.cfg = cfg
        self.model: ServedModel = served_model(model)
        self.model_path = model_path
        self.prefix = cfg.daemon.prefix
        self.tick_s = 1.0 / cfg.daemon.tick_hz
        self.config_goal_sets = {n: GoalSetState.of(g) for n, g in cfg.goal_sets.items()}
        self.admission = Admission(self.prefix, self.reporter, load_calibration(cfg), cfg.input.min_confidence)
        self.order = StreamOrder(self.reporter, cfg.input.clock_jump_s)
        if self.latency is None or self.latency.size != cfg.daemon.latency_window:
            self.latency = LatencyRing(cfg.daemon.latency_window)
        cost = self.answerer.forecast_cost_s if self.answerer is not None else 0.0
        self.answerer = Answerer(cfg, self.model, self.reporter, self.outbox, self.latency, self.clock, cost)
        # a reload keeps the counts; the subjects' states restart with their beliefs (from
        # state_dir when configured)
        counts = self.adaptation.counts if self.adaptation is not None else None
        self.adaptation = Adaptation(cfg.adaptation, self.model)
        if counts is not None:
            self.adaptation.counts.update(counts)

    def reconfigure(self, cfg: Config, model, model_path: str = "") -> None:
        """Adopt a reloaded configuration and model; every subject restarts its belief."""
        self._configure(cfg, model, model_path)
        for name, subject in list(self.subjects.items()):
            goal_set = subject.goal_set if subject.own_goal_set else self._shared_goal_set(subject.goal_set)
            self.subjects[name] = self._new_subject(name, goal_set, subject.own_goal_set)
        self.counters.extra["reloads"] += 1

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
        subject = Subject.new(name, self.model, goal_set, own, ReachDetector.from_settings(self.cfg.reach),
                              self.cfg.posterior, self.cfg.input.stale_gaze_s)
        subject.last_input = self.clock()
        subject.time_scale = self.adaptation.scale_for(name)
        return subject

    def _subject(self, name: str, key: str) -> Subject | None:
        subject = self.subjects.get(name)
        if subject is None:
            if len(self.subjects) >= self.cfg.daemon.max_subjects:
                self.reporter.refuse("too-many-subjects", key, None, f"{len(self.subjects)} subjects tracked")
                return None
            subject = self._new_subject(name, self._shared_goal_set(None), own=False)
            self.subjects[name] = subject
        return subject

    def drop_subject(self, name: str) -> bool:
        """Forget a subject at once, its state and its last prediction, and publish nothing for it
        (forgotten after silence, or its group moved it to another daemon, which answers it from
        now on); False when it was not tracked."""
        subject = self.subjects.pop(name, None)
        self._active.pop(name, None)
        self.outbox.forget_subject(name)
        return subject is not None

    def _admit(self, key: str, data: bytes, chunk: str, decode):
        """``(subject, message)`` of an input that passes admission, else None (refusal counted)."""
        admitted = self.admission.admit(key, data, chunk, decode)
        if admitted is None:
            return None
        subject = self._subject(admitted[0], key)
        return None if subject is None else (subject, admitted[1])

    def count_internal_error(self) -> None:
        self.counters.count("internal-error")

    # -- input -----------------------------------------------------------------------------------
    def handle(self, item: InboxItem) -> None:
        """One input, whatever it holds; never raises for bad input."""
        self.handle_input(item.kind, item.key, item.payload, item.arrived)

    def handle_input(self, kind: str, key: str, payload, arrived: float) -> None:
        if kind == HAND:
            self.on_hand(key, payload, arrived)
        elif kind == GAZE:
            self.on_gaze(key, payload, arrived)
        elif kind == GOALS:
            self.on_subject_goals(key, payload)
        elif kind == GOAL_SET:
            self.on_named_goal_set(key, payload)
        elif kind == LABEL:
            self.on_label(key, payload)
        elif kind == BELIEF_QUERY:
            self.on_belief_query(payload)
        elif kind == STATUS_QUERY:
            self.on_status_query(payload)

    def on_hand(self, key: str, data: bytes, arrived: float) -> None:
        admitted = self._admit(key, data, "hand", m.decode_hand)
        if admitted is None:
            return
        subject, msg = admitted
        if subject.posterior is None:
            self.reporter.refuse("no-goal-set", key, None, "no goal set for this subject")
            return
        order = self.order.order(subject.hand, msg.t, msg.seq, key, (msg, arrived))
        if order is None:
            return
        point = self.admission.workspace_point(key, msg)
        if point is None:
            return
        self.counters.extra["accepted"] += 1
        subject.last_input = subject.hand.last_arrival = arrived
        if order is not OK:  # the clock jumped at the held sample: restart from it (section 7.2)
            markers = subject.detector.markers
            self._end_reach(subject, publish=subject.reaching)
            subject.detector.reset()
            subject.rest.clear()
            held, held_arrived = order.held
            held_point = self.admission.workspace_point(key, held)
            if held_point is not None:
                if markers and held.reach is None:  # a marked stream restarts at the held sample as at a "start"
                    subject.detector.state = REACH
                    self._start_reach(subject, held.t)
                self._hand_sample(subject, held, held_point, held_arrived)  # answered late, but answered
        self._hand_sample(subject, msg, point, arrived)

    def _hand_sample(self, subject: Subject, msg: m.HandSample, point, arrived: float) -> None:
        try:
            event = subject.detector.update(msg.t, point, msg.reach)
        except ValueError as exc:  # the detector refuses nothing the decoder admits; belt and braces
            log.warning("reach detector: %s", exc)
            event = None
        if subject.reaching and msg.t - subject.reach_t0 > self.cfg.reach.max_reach_s:
            # longer than any reach: split it, the belief restarts here (bounds replays and work)
            self.counters.extra["reach_splits"] += 1
            self._start_reach(subject, msg.t)
        if event is not None and event.kind == "start":
            self._start_reach(subject, event.t)
            if not event.forced:  # replay the samples since the onset the detector dated
                for t_r, p_r, seq_r in subject.rest:
                    if t_r >= event.t:
                        subject.absorb(t_r, p_r, seq_r)
            subject.rest.clear()
        if subject.reaching:
            subject.absorb(msg.t, point, msg.seq)
            if event is not None and event.kind == "end" and event.forced and subject.posterior is not None:
                subject.posterior.end_reach()  # a marked end: the reach ended where the hand is
            self.answerer.answer(subject, arrived)
            if event is not None and event.kind == "end":
                # a marked end: the answer to its sample carries the posterior it completes (state
                # "reaching") and no "idle" answer follows; an end found from the speed is
                # announced by an "idle" answer to the sample that confirmed it. Either teaches
                # the subject's time scale.
                self._end_reach(subject, publish=not event.forced, completed=True)
        else:
            subject.rest.append((msg.t, point, msg.seq))

    def _start_reach(self, subject: Subject, t0: float = -math.inf) -> None:
        reference = self.model.end_offset_reference
        scale = subject.time_scale
        if reference is not None and scale is not None and subject.posterior is not None:
            # the person's end-point offsets learnt so far: where they stop at each goal, and how
            # widely, for this reach
            subject.posterior.set_goal_spread(scale.goal_spread(*reference))
            if subject.goal_set is not None:
                subject.posterior.set_goal_offsets(scale.goal_offsets_for(subject.goal_set.name, subject.goal_set.ids))
        subject.start_reach(t0)
        self._active[subject.name] = subject
        self.counters.extra["reaches"] += 1

    def _end_reach(self, subject: Subject, publish: bool, completed: bool = False) -> None:
        """End the reach; a ``completed`` one (its end detected or marked) teaches the subject's
        time scale (``daemon.model.adaptation.reach_lesson``, the prequential replay's rule): for
        the goal a label gave it, else for the goal the hand stopped at."""
        if completed and subject.reaching and subject.reach_first is not None and subject.goal_set is not None:
            (t0, p0), (t1, p1) = subject.reach_first, subject.reach_last
            reach = subject.last_reach = CompletedReach(t0, t1, p0, p1, subject.goal_set)
            scale = subject.time_scale
            if scale is not None:
                reach.lesson = reach_lesson(scale, self.model, t0, t1, p0, p1, subject.goal_set.positions,
                                            goal=subject.pending_label)
                if reach.lesson is not None:
                    scale.add(reach.lesson)
                    goal_set = subject.goal_set
                    reach.offset_lesson = scale.offset_lesson(goal_set.name, goal_set.ids, goal_set.positions, p1,
                                                              goal=subject.pending_label)
                    if reach.offset_lesson is not None:
                        scale.add_offset(reach.offset_lesson)
                    self.adaptation.taught(subject.name, scale)
                    if subject.pending_label is not None:
                        self.adaptation.counts["labels_applied"] += 1
        was = subject.finish_reach()
        if subject.posterior is not None and was and publish and subject.last_sample is not None:
            self.answerer.publish(subject, state="idle")

    # -- labels ------------------------------------------------------------------------------------
    def on_label(self, key: str, data: bytes) -> None:
        """A label (PROTOCOL.md 4.10): the goal of the reach in progress (taught at its end), or of
        the last completed one (its lesson replaced), or a reset of the subject's adaptation."""
        admitted = self._admit(key, data, "label", m.decode_label)
        if admitted is None:
            return
        subject, msg = admitted
        scale = subject.time_scale
        if scale is None:
            self.reporter.refuse("label-unused", key, None, "adaptation is off, or the model does not adapt")
            return
        if msg.reset:
            scale.reset()
            subject.pending_label = None
            subject.last_reach = None
            self.adaptation.counts["adaptation_resets"] += 1
            self.adaptation.save(subject.name, scale)
            self.counters.extra["accepted"] += 1
            return
        goal_set = subject.goal_set
        if goal_set is None or msg.goal not in goal_set.ids:
            self.reporter.refuse("label-unused", key, "goal", f"{msg.goal!r} is not a goal of the subject's goal set")
            return
        k = goal_set.ids.index(msg.goal)
        if subject.reaching and (subject.reach_first is None or msg.t >= subject.reach_first[0]):
            subject.pending_label = k  # the reach in progress: taught for this goal at its end
            self.counters.extra["accepted"] += 1
            return
        reach = subject.last_reach
        window = self.cfg.adaptation.label_window_s
        if reach is None or reach.goal_set is not goal_set or not reach.t0 <= msg.t <= reach.t1 + window:
            self.reporter.refuse("label-unused", key, "t", f"t={msg.t!r} is in no reach of the subject and not within "
                                 f"adaptation.label_window_s = {window:g} s after the last one's end")
            return
        lesson = reach_lesson(scale, self.model, reach.t0, reach.t1, reach.p0, reach.p1, goal_set.positions, goal=k)
        if lesson is None:
            self.reporter.refuse("label-unused", key, "t", "the labelled reach has no duration to learn from")
            return
        scale.revise(reach.lesson, lesson)
        offset = scale.offset_lesson(goal_set.name, goal_set.ids, goal_set.positions, reach.p1, goal=k)
        if offset is not None:
            scale.revise_offset(reach.offset_lesson, offset)
            reach.offset_lesson = offset
        if reach.lesson is None:
            self.adaptation.counts["reaches_taught"] += 1
        reach.lesson = lesson
        self.adaptation.counts["labels_applied"] += 1
        self.adaptation.save(subject.name, scale)
        self.counters.extra["accepted"] += 1

    # -- gaze --------------------------------------------------------------------------------------
    def on_gaze(self, key: str, data: bytes, arrived: float) -> None:
        admitted = self._admit(key, data, "gaze", m.decode_gaze)
        if admitted is None:
            return
        subject, msg = admitted
        order = self.order.order(subject.gaze_clock, msg.t, msg.seq, key)
        if order is None:
            return
        if order is not OK and subject.gaze is not None:  # the clock jumped (the held sample is not replayed)
            subject.gaze.reset()
        subject.last_input = arrived
        if subject.gaze is None:  # no goal set or no gaze model: validated and counted only
            self.counters.extra["accepted"] += 1
            return
        point = self.admission.gaze_point(msg, subject.goal_set.positions)
        try:
            subject.gaze.push(msg.t, point)
        except ValueError as exc:
            self.reporter.refuse("gaze-invalid", key, None, str(exc))
            return
        self.counters.extra["accepted"] += 1
        if msg.valid:
            subject.gaze_clock.last_arrival = arrived
            subject.gaze_fresh = True
            self._active[subject.name] = subject

    # -- goal sets -----------------------------------------------------------------------------------
    def on_subject_goals(self, key: str, data: bytes) -> None:
        admitted = self._admit(key, data, "goals", m.decode_goal_set)
        if admitted is None:
            return
        subject, msg = admitted
        self.counters.extra["accepted"] += 1
        self._change_goal_set(subject, GoalSetState.of(msg), own=True)

    def on_named_goal_set(self, key: str, data: bytes) -> None:
        self.counters.samples += 1
        name = keys.parse_goal_set(self.prefix, key)
        if name is None:
            self.reporter.refuse("invalid-key", key, None, "not a {prefix}/goals/{name} key")
            return
        msg = m.decode_goal_set(data)
        if isinstance(msg, m.DecodeError):
            self.reporter.refuse(msg.reason, key, msg.field, msg.message, malformed=True)
            return
        if msg.name != name:
            self.reporter.refuse("goal-set-name", key, "name", f"message names {msg.name!r}, key names {name!r}")
            return
        self.counters.extra["accepted"] += 1
        state = GoalSetState.of(msg)
        self.named_goal_sets[name] = state
        for subject in self.subjects.values():
            current = subject.goal_set
            if not subject.own_goal_set and (current is None or current.name == name):
                self._change_goal_set(subject, state, own=False)

    def _change_goal_set(self, subject: Subject, goal_set: GoalSetState, own: bool) -> None:
        """Take a new goal set at once. Mid-reach, the reach's states are replayed into the
        posterior over the new goals (the Riccati cache is shared, so this is G x K small work),
        at most once per ``GOAL_SET_REPLAY_PERIOD_S``; faster changes restart the belief from the
        next sample instead (one bounded replay per period per subject)."""
        self.counters.extra["goal_set_changes"] += 1
        subject.take_goal_set(goal_set, own, self.model, self.cfg.posterior, self.cfg.input.stale_gaze_s)
        if not (subject.reaching and subject.states):
            return
        now = self.clock()
        if now - subject.last_goal_set_replay < GOAL_SET_REPLAY_PERIOD_S:
            self.counters.extra["goal_set_restarts"] += 1
            subject.drop_reach_states()
            return
        subject.last_goal_set_replay = now
        subject.replay_reach()
        self.answerer.publish(subject, state="reaching")

    # -- queries -------------------------------------------------------------------------------------
    def belief(self, name: str) -> m.Belief | None:
        subject = self.subjects.get(name)
        return None if subject is None else self.answerer.belief(subject)

    def on_belief_query(self, query) -> None:
        self.counters.extra["queries"] += 1
        key = str(query.key_expr)
        name = keys.parse_subject(self.prefix, key, "belief")
        belief = self.belief(name) if name is not None else None
        if belief is None:
            self.outbox.reply(query, key, None, error=b"unknown subject or no hand sample yet: " + key.encode()[:200])
            return
        self.outbox.reply(query, keys.belief_key(self.prefix, name), m.encode_belief(belief, dtype=self.cfg.posterior.forecast_dtype))

    def on_status_query(self, query) -> None:
        self.counters.extra["queries"] += 1
        self.outbox.reply(query, keys.status_key(self.prefix, self.cfg.daemon.id), self.encoded_status())

    # -- status --------------------------------------------------------------------------------------
    def encoded_status(self) -> bytes:
        self._status_seq += 1
        return encoded_status(self, self._status_seq)

    def status(self) -> m.Status:
        """The status message (``daemon.status``)."""
        self._status_seq += 1
        return status_message(self, self._status_seq)

    def status_line(self) -> str:
        return status_line(self)

    def publish_status(self) -> None:
        self.outbox.publish_status(self.encoded_status())

    # -- the tick ------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Fixed-rate work: staleness, forgetting, optional per-tick predictions, the status.

        The tick's cost does not grow with idle subjects: staleness is checked for the *active*
        ones (reaching, or with fresh gaze), and forgetting sweeps at most ``FORGET_SWEEP`` subjects
        per tick, round robin (a full sweep of 10,000 subjects takes under a second at 30 Hz,
        against ``forget_subject_s`` of 30 s)."""
        self.counters.extra["ticks"] += 1
        stale_hand, stale_gaze = self.cfg.input.stale_hand_s, self.cfg.input.stale_gaze_s
        forget = self.cfg.input.forget_subject_s
        if self._sweep_at >= len(self._sweep):
            self._sweep, self._sweep_at = list(self.subjects), 0
        end = self._sweep_at + FORGET_SWEEP
        for name in self._sweep[self._sweep_at:end]:
            subject = self.subjects.get(name)
            if subject is not None and now - subject.last_input > forget:
                self.drop_subject(name)
                self.counters.extra["forgotten_subjects"] += 1
        self._sweep_at = end
        for name, subject in list(self._active.items()):
            if self.subjects.get(name) is not subject or not (subject.reaching or subject.gaze_fresh):
                del self._active[name]
                continue
            if subject.reaching and now - subject.hand.last_arrival > stale_hand:
                self._end_reach(subject, publish=True)
                subject.detector.reset()
                self.counters.extra["rest_resets"] += 1
            if subject.gaze_fresh and now - subject.gaze_clock.last_arrival > stale_gaze:
                subject.gaze_fresh = False  # the gaze prior is uniform again from the next sample
                self.counters.extra["stale_gaze"] += 1
            if self.cfg.daemon.publish_every_tick and subject.reaching and subject.last_prob is not None:
                self.answerer.publish(subject, state="reaching")
        if now - self._last_status >= self.cfg.daemon.status_period_s:
            self._last_status = now
            self.publish_status()


class Dispatcher:
    """Hands each input to the runtime: at once on the calling thread, or through the inbox."""

    def __init__(self, runtime: Runtime, inbox: Inbox, *, direct: bool = True, clock=time.perf_counter):
        self.runtime = runtime
        self.inbox = inbox
        self.direct = bool(direct)
        self.clock = clock
        self.lock = threading.Lock()  # held by whoever calls into the runtime
        self.loop_waiting = False  # the loop wants the lock: inputs queue until it has had it

    def put(self, kind: str, key: str, payload) -> bool:
        """An input from a Zenoh callback; never raises, never blocks on anything but the lock's
        current holder finishing its input (never: ``acquire(blocking=False)``)."""
        arrived = self.clock()
        inbox = self.inbox
        if self.direct and not self.loop_waiting and not len(inbox) and self.lock.acquire(blocking=False):
            try:
                self.runtime.counters.extra["direct"] += 1
                self.handle(kind, key, payload, arrived)
            finally:
                self.lock.release()
            return True
        queued = inbox.put(kind, key, payload, arrived)
        if queued:
            self.runtime.counters.extra["queued"] += 1
        return queued

    def handle(self, kind: str, key: str, payload, arrived: float) -> None:
        """One input, with the lock held; a bug is counted and logged, never raised."""
        runtime = self.runtime
        try:
            runtime.handle_input(kind, key, payload, arrived)
        except Exception:  # a bug must not kill the daemon: count it, log it, go on
            runtime.count_internal_error()
            log.exception("handling %s on %s", kind, key)
            if kind in QUERY_KINDS:
                try:
                    payload.drop()
                except Exception:
                    pass

    def acquire_for_loop(self) -> None:
        self.loop_waiting = True
        self.lock.acquire()
        self.loop_waiting = False
