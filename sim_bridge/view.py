"""``intentd view``: record the daemon's and the robot's topics into a rerun recording.

    intentd view --connect tcp/127.0.0.1:7447 --rrd out/view.rrd --duration 60
    intentd view --connect tcp/127.0.0.1:7447 --connect-viewer rerun+http://127.0.0.1:9876/proxy

A Zenoh session subscribes, for every subject (or one, ``--subject``), to

    {prefix}/*/hand, {prefix}/*/gaze         -> world/hand (+ trail), world/gaze
    {prefix}/*/goals, {prefix}/goals/*       -> world/goals (a subject's own set, else the named set
                                                its predictions name)
    {prefix}/*/prediction                    -> goals with the MAP goal enlarged, world/forecast/<goal>,
                                                world/mixture, plots/probability/<goal>, plots/entropy,
                                                plots/latency_us, plots/overruns
    {prefix}/*/robot/state                   -> world/robot/<body> (a kinematic mirror of the arm set to
                                                the published joints), world/block, world/takeover
    {prefix}/*/robot/event                   -> events
    {prefix}/@daemon/*/errors                -> events (warnings)

and logs everything through :class:`intentd.sim_bridge.recorder.Recorder` (the one place that knows
entity paths and timelines). Every message is logged at its own ``t`` on ``sample_time`` (hand and
gaze sample time on the sender's clock; predictions carry their hand sample's ``t``, the robot
runs on the same clock), and at the running count of logged messages on ``tick``.

Receiving: FIFO channels drained by :meth:`TopicRecorder.poll` in the caller's thread (rerun keeps
timelines per thread, and no callback thread contends for the GIL). Bad input (an undecodable
payload, a key that does not parse, a robot with another joint count) is counted per reason,
reported once on stderr and skipped; it never stops the recording.

All subjects are drawn into the same ``world``: the recorder has one workspace. With several
subjects, ``--subject`` records one of them.

The block is drawn where the messages put it: in the hand (the newest hand sample) until the robot
holds it, at the gripper while ``holding``, and where the ``deliver`` event says after release.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.sim_bridge.session import add_robot_arguments, add_zenoh_arguments, base_from_args, config_from_args, names_error

DEFAULT_RRD = "out/view.rrd"
CHANNEL_CAPACITY = 8192  # per topic; a slow poll loses nothing below this backlog

# Per-subject kind -> decoder. Polled in this order: goal sets first, since hand, gaze and
# predictions are drawn against them.
SUBJECT_TOPICS: dict[str, Callable] = {
    "goals": msgs.decode_goal_set,
    "hand": msgs.decode_hand,
    "gaze": msgs.decode_gaze,
    "prediction": msgs.decode_prediction,
    "robot/state": msgs.decode_robot_state,
    "robot/event": msgs.decode_robot_event,
}

# Listener: (kind, subject, message) for every decoded message; kind is one of SUBJECT_TOPICS,
# "goal_set" or "error" (these two with subject None).
Listener = Callable[[str, "str | None", object], None]


def ray_point(origin, direction, centre: np.ndarray) -> np.ndarray:
    """The point of the ray ``origin + s dir`` (s >= 0, unit ``dir``) nearest ``centre``.

    PROTOCOL.md 4.2: for a bare ray the daemon uses the point nearest the goal set's centroid;
    s* = max(0, (c - o) . d).
    """
    o, d = np.asarray(origin, dtype=float), np.asarray(direction, dtype=float)
    return o + max(0.0, float(np.dot(np.asarray(centre, dtype=float) - o, d))) * d


# Error-key reasons the daemon reports for input it still used (a clock jump restarts the track
# from that sample; it is not dropped).
KEPT_INPUT_REASONS = frozenset({"clock-jump"})


@dataclass
class _Goals:
    ids: tuple[str, ...]
    positions: np.ndarray


class TopicRecorder:
    """Subscriptions on one session that feed one :class:`Recorder`; call :meth:`poll` often.

    ``robot`` is the kinematic mirror for ``robot/state`` (default: :meth:`Robot.load` of arm
    ``robot_name`` at ``robot_base``, loaded on the first state message: it must be the arm the
    robot bridge runs, where it stands); ``listeners`` receive every decoded message after it is logged.
    """

    def __init__(self, session: zenoh.Session, prefix: str, recorder, *, subject: str | None = None,
                 robot=None, robot_name: str = "panda", robot_base=None,
                 listeners: list[Listener] | None = None, log=None) -> None:
        self.prefix = keys.validate_prefix(prefix)
        self.subject = None if subject is None else keys.validate_subject(subject)
        self.recorder = recorder
        self.robot = robot
        self.robot_name, self.robot_base = robot_name, robot_base
        self.listeners: list[Listener] = list(listeners or [])
        self.log = log if log is not None else (lambda text: print(text, file=sys.stderr, flush=True))
        self.counts: Counter = Counter()
        self.problems: Counter = Counter()
        self.tick = 0
        self._goals: dict[str, _Goals] = {}  # subject -> its own goal set
        self._goal_sets: dict[str, _Goals] = {}  # name -> named goal set
        self._hand: dict[str, np.ndarray] = {}  # subject -> newest hand point
        self._delivered: dict[str, np.ndarray] = {}  # subject -> where this reach's block was put down
        self._fixations: dict = {}  # subject -> its FixationDetector
        fifo = lambda: zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)  # noqa: E731
        self._subs = [("goal_set", session.declare_subscriber(keys.goal_set_selector(self.prefix), fifo()))]
        self._subs += [(kind, session.declare_subscriber(keys.subject_selector(self.prefix, kind), fifo()))
                       for kind in SUBJECT_TOPICS]
        self._subs.append(("error", session.declare_subscriber(keys.errors_selector(self.prefix), fifo())))

    # ------------------------------------------------------------------ input
    def problem(self, reason: str) -> None:
        if self.problems[reason] == 0:
            self.log(f"intentd view: ignoring input: {reason} (reported once, counted)")
        self.problems[reason] += 1

    def poll(self, limit: int = 100_000) -> int:
        """Log everything that arrived (at most ``limit`` messages); returns how many were handled."""
        handled = 0
        for kind, sub in self._subs:
            while handled < limit and (sample := sub.try_recv()) is not None:
                handled += 1
                self._handle(kind, str(sample.key_expr), sample.payload.to_bytes())
        return handled

    def _handle(self, kind: str, key: str, payload: bytes) -> None:
        if kind == "goal_set":
            subject, decode = None, msgs.decode_goal_set
            name = keys.parse_goal_set(self.prefix, key)
            if name is None:
                self.problem(f"unexpected key {key}")
                return
        elif kind == "error":
            subject, decode = None, msgs.decode_error
        else:
            subject, decode = keys.parse_subject(self.prefix, key, kind), SUBJECT_TOPICS[kind]
            if subject is None:
                self.problem(f"unexpected key {key}")
                return
            if self.subject is not None and subject != self.subject:
                return
        message = decode(payload)
        if isinstance(message, msgs.DecodeError):
            self.problem(f"{kind}: {message.reason}" + (f" ({message.field})" if message.field else ""))
            return
        self.tick += 1
        getattr(self, "_log_" + kind.replace("/", "_"))(subject, message)
        self.counts[kind] += 1
        for listener in self.listeners:
            listener(kind, subject, message)

    # ------------------------------------------------------------------ logging, one per kind
    def _at(self, t: float) -> None:
        self.recorder.set_time(t, self.tick)

    def _log_hand(self, subject: str, m: msgs.HandSample) -> None:
        self._at(m.t)
        point = np.asarray(m.point, dtype=float)
        if m.reach == "start":
            self.recorder.reset_trail()
            self._delivered.pop(subject, None)  # a fresh block in the hand
        self.recorder.log_hand(point)
        self._hand[subject] = point

    def _log_gaze(self, subject: str, m: msgs.GazeSample) -> None:
        self._at(m.t)
        p = m.p
        if m.valid and p is None and m.origin is not None and m.dir is not None:
            goals = self._goals.get(subject)
            centre = goals.positions.mean(axis=0) if goals is not None else np.zeros(3)
            p = ray_point(m.origin, m.dir, centre)
        self.recorder.log_gaze(p, valid=m.valid)
        # Fixations, as the daemon's gaze prior detects them (I-VT on the gaze point).
        detector = self._fixations.get(subject)
        if detector is None:
            from intentd.daemon.gaze import FixationDetector

            detector = self._fixations[subject] = FixationDetector("ivt")
        point = np.asarray(p, dtype=float) if (m.valid and p is not None) else np.full(3, np.nan)
        try:
            done = detector.push(m.t, point)
        except ValueError:  # out of order or a new clock: start over
            detector.reset()
            done = []
        for fixation in done:
            self.recorder.log_fixation(fixation.centroid)

    def _log_goals(self, subject: str, m: msgs.GoalSetMsg) -> None:
        self._at(m.t)
        goals = _Goals(tuple(m.ids), np.asarray(m.positions, dtype=float))
        self._goals[subject] = goals
        self.recorder.log_goals(goals.ids, goals.positions)

    def _log_goal_set(self, _subject, m: msgs.GoalSetMsg) -> None:
        self._goal_sets[m.name] = _Goals(tuple(m.ids), np.asarray(m.positions, dtype=float))

    def _goal_positions(self, subject: str, m: msgs.Prediction) -> np.ndarray | None:
        for goals in (self._goals.get(subject), self._goal_sets.get(m.goal_set)):
            if goals is not None and goals.ids == tuple(m.ids):
                return goals.positions
        return None

    def _log_prediction(self, subject: str, m: msgs.Prediction) -> None:
        self._at(m.t)  # log_prediction_message keeps the recorder's tick and sets t again
        self.recorder.log_prediction_message(m, goal_positions=self._goal_positions(subject, m))

    def _mirror(self):
        if self.robot is None:
            from intentd.sim_bridge.robot import Robot

            self.robot = Robot.load(robot=self.robot_name, base=self.robot_base)
        return self.robot

    def _log_robot_state(self, subject: str, m: msgs.RobotState) -> None:
        robot = self._mirror()
        joints = np.asarray(m.joints, dtype=float)
        if joints.shape != (robot.pin_model.nq,):
            self.problem(f"robot state with {len(joints)} joints (the mirrored arm has {robot.pin_model.nq})")
            return
        self._at(m.t)
        # Robot.reset puts the block at hand_xyz: the gripper while holding (known after the pose
        # is set), else where it was put down in this reach, else in the newest hand sample.
        robot.reset(q=joints, hand_xyz=self._delivered.get(subject, self._hand.get(subject)))
        if m.holding and robot.has_scene:
            robot.reset(q=joints, hand_xyz=robot.gripper_position())
        self.recorder.log_robot(robot)
        self.recorder.log_takeover(m.takeover)

    def _log_robot_event(self, subject: str, m: msgs.RobotEvent) -> None:
        self._at(m.t)
        if m.event == "deliver":
            self._delivered[subject] = np.asarray(m.p, dtype=float)
        self.recorder.log_event(f"{subject}: {m.event} {m.goal} at p=({m.p[0]:.3f}, {m.p[1]:.3f}, {m.p[2]:.3f}) "
                                f"time={m.time:.3f}", level="INFO" if m.event != "miss" else "WARN")

    def _log_error(self, _subject, m) -> None:
        self._at(self.recorder.t)
        if m.reason in KEPT_INPUT_REASONS:  # the sample was used: a notice, not a refusal
            self.recorder.log_event(f"daemon notice on {m.key}: {m.reason} ({m.detail}), count {m.count}",
                                    level="INFO")
            return
        self.recorder.log_event(f"daemon refused input on {m.key}: {m.reason} ({m.detail}), count {m.count}",
                                level="WARN")


# ---------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    parser.add_argument("--subject", default=None, help="record only this subject (default: every subject)")
    add_zenoh_arguments(parser)
    sink = parser.add_mutually_exclusive_group()
    sink.add_argument("--rrd", default=None, metavar="PATH",
                      help=f"write the recording to this file (the default, {DEFAULT_RRD}, when no sink is given)")
    sink.add_argument("--spawn", action="store_true", help="spawn a local rerun viewer (needs a display)")
    sink.add_argument("--connect-viewer", default=None, metavar="URL",
                      help="stream to a rerun viewer at this gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until stopped)")
    add_robot_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from intentd.sim_bridge.recorder import Recorder

    if args.duration < 0:
        print("intentd view: --duration must be non-negative", file=sys.stderr)
        return 2
    if (code := names_error(args, "view")) is not None:
        return code
    rrd = args.rrd or (None if args.spawn or args.connect_viewer else DEFAULT_RRD)
    try:
        base = base_from_args(args)
    except ValueError as error:
        print(f"intentd view: {error}", file=sys.stderr)
        return 2
    if base == "auto":
        print("intentd view: --robot-base auto is for the robot; give the mirror the base it printed (x,y,z,yaw)",
              file=sys.stderr)
        return 2
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    try:
        session = zenoh.open(config_from_args(args))
    except zenoh.ZError as error:
        print(f"intentd view: cannot open the Zenoh session: {error}", file=sys.stderr)
        return 1
    recorder = None
    try:
        recorder = Recorder("intentd", path=rrd, connect=args.connect_viewer, spawn=args.spawn)
        topics = TopicRecorder(session, args.prefix, recorder, subject=args.subject, robot_name=args.robot,
                               robot_base=base)
        print(f"intentd view: recording {args.prefix}/* " + (f"into {rrd}" if rrd else "to the viewer"),
              file=sys.stderr, flush=True)
        start = time.monotonic()
        while not stop["now"] and not (args.duration and time.monotonic() - start >= args.duration):
            if topics.poll() == 0:
                time.sleep(0.005)
        topics.poll()
        counts = ", ".join(f"{n} {k}" for k, n in sorted(topics.counts.items())) or "nothing"
        print(f"intentd view: logged {counts}", file=sys.stderr)
        if topics.problems:
            print(f"intentd view: ignored input: {dict(topics.problems)}", file=sys.stderr)
        return 0
    finally:
        try:
            if recorder is not None:
                recorder.close()
        finally:
            session.close()
