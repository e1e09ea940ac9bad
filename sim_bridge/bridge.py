"""``intentd sim robot``: the MuJoCo robot that meets the predicted hand, over Zenoh.

One robot serves one subject (``--subject``, or the first subject heard from). The control loop
runs at ``--rate`` Hz (default 100; MuJoCo steps at 500 Hz inside each tick) and, in its own
thread, drains three Zenoh FIFO channels without blocking (no callback threads, no GIL
contention with the loop):

    {prefix}/{subject}/goals        GoalSetMsg  -> the behaviour's goal ids and positions
    {prefix}/{subject}/hand         HandSample  -> the person's hand (``reach="start"`` restarts)
    {prefix}/{subject}/prediction   Prediction  -> the newest one with a forecast drives the plan

and publishes

    {prefix}/{subject}/robot/state  RobotState  at ``--state-rate`` Hz (joints, holding, phase,
                                                takeover point)
    {prefix}/{subject}/robot/event  RobotEvent  plan, replan, takeover, deliver, miss

Times: the behaviour runs on the sender's clock. ``now`` is the newest hand sample's ``t`` plus
the wall time elapsed since it arrived, so predictions (stamped with their hand sample's ``t``)
and the robot share one time axis.

``--summary PATH`` also runs the waiting baseline on a second simulated arm fed the same hand
samples and, at exit, writes per-reach handover times (from reach onset), deliveries and the time
saved by prediction. A reach ends at the next onset: leave enough time between reaches (the
baseline needs about 1 s after the hand stops) or the reach is cut short and counted as such.

The arm (``--robot``: panda, ur5 or the project's light arm) stands at ``--robot-base x,y,z,yaw``
(metres, degrees) or its own default; ``--robot-base auto`` waits for the first goal set and the
first hand sample after it and places the base so every goal and the straight paths from that
hand to each goal (the region forecasts cover) are in reach
(:func:`intentd.sim_bridge.arms.place_base`), or exits with the reason when no placement exists.

Bad input (undecodable payloads, predictions without a forecast, hand samples before any goal set)
is counted and reported once per reason on stderr; nothing stops the loop. ``--record PATH``
writes a rerun recording of the run (:mod:`intentd.sim_bridge.recorder`).
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections import Counter

import numpy as np
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.sim_bridge.arms import BasePose, PlacementError, place_base
from intentd.sim_bridge.handover import HandoverBehaviour, HandoverConfig, HandoverPrediction
from intentd.sim_bridge.robot import Robot
from intentd.sim_bridge.session import add_robot_arguments, add_zenoh_arguments, base_from_args, config_from_args, names_error

# behaviour event -> protocol RobotEvent.event (a fallback to the resting hand is a re-plan)
EVENT_NAMES = {"approach": "plan", "replan": "replan", "recover": "replan", "grasp": "takeover", "done": "deliver",
               "missed": "miss"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    parser.add_argument("--subject", default=None, help="the subject to serve (default: the first one heard)")
    add_zenoh_arguments(parser)
    add_robot_arguments(parser)
    parser.add_argument("--rate", type=float, default=100.0, help="control rate in Hz (default: %(default)s)")
    parser.add_argument("--state-rate", type=float, default=30.0, help="robot/state rate in Hz (default: %(default)s)")
    parser.add_argument("--threshold", type=float, default=0.8,
                        help="MAP probability that starts the approach (default: %(default)s)")
    parser.add_argument("--rule", choices=("mean", "spread"), default="mean",
                        help="takeover rule: the MAP goal's mean path once P(MAP) >= --threshold, or the "
                             "spread of the served forecast (needs the daemon's --forecast-covariance; "
                             "sim_bridge/handover.py) (default: %(default)s)")
    parser.add_argument("--confidence", type=float, default=0.8,
                        help="rule spread: probability the capture ball must cover the hand (default: %(default)s)")
    parser.add_argument("--margin", type=float, default=0.15,
                        help="seconds the robot should wait at the takeover point (default: %(default)s)")
    parser.add_argument("--capture-radius", type=float, default=0.05,
                        help="hand-to-gripper distance that hands the block over, m (default: %(default)s)")
    parser.add_argument("--baseline", action="store_true",
                        help="ignore predictions: wait for the hand to stop, then go to it")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run until stopped)")
    parser.add_argument("--summary", default=None, metavar="PATH.json",
                        help="run a shadow waiting-baseline robot on the same hand stream and write per-reach "
                             "handover times, deliveries and the time saved to this JSON file at exit")
    parser.add_argument("--record", default=None, metavar="PATH.rrd", help="write a rerun recording")
    parser.add_argument("--rerun-connect", default=None, metavar="URL",
                        help="stream to a rerun viewer at this gRPC URL (e.g. rerun+http://127.0.0.1:9876/proxy)")


def auto_base_points(goal_positions: np.ndarray, hand: np.ndarray, per_path: int = 20) -> np.ndarray:
    """Goals and the straight hand-to-goal paths (G * per_path + G, 3): what ``auto`` must reach."""
    goals = np.asarray(goal_positions, float)
    s = np.linspace(0.0, 1.0, per_path)[:, None, None]
    paths = hand[None, None, :] + s * (goals[None, :, :] - hand[None, None, :])
    return np.concatenate([goals, paths.reshape(-1, 3)])


def to_handover_prediction(message: msgs.Prediction) -> HandoverPrediction | None:
    """The behaviour's view of a protocol Prediction (None without a forecast)."""
    fc = message.forecast
    if fc is None:
        return None
    return HandoverPrediction(t=message.t, goal_ids=tuple(message.ids), probabilities=np.asarray(message.prob),
                              means=np.asarray(fc.mean), dt=fc.dt, mixture=np.asarray(fc.mixture),
                              cov=None if fc.cov is None else np.asarray(fc.cov))


class RobotBridge:
    """The loop's state: one robot, one behaviour, the subject it serves and the counters."""

    def __init__(self, session: zenoh.Session, args: argparse.Namespace, robot: Robot | None = None) -> None:
        self.session = session
        self.args = args
        self.prefix = keys.validate_prefix(args.prefix)
        self.subject: str | None = None if args.subject is None else keys.validate_subject(args.subject)
        base = base_from_args(args)
        self.placed_auto = base == "auto"
        self.pending_goals: tuple | None = None  # auto: the goal set waiting for a hand sample
        self.robot = robot
        self.shadow_robot = None
        self.config = HandoverConfig(threshold=args.threshold, margin=args.margin, capture_radius=args.capture_radius,
                                     rule=args.rule, confidence=args.confidence)
        self.behaviour: HandoverBehaviour | None = None
        if robot is None and not self.placed_auto:
            self._load_robots(base)
        elif robot is not None:
            self.home = robot.gripper_position()
        self.shadow: HandoverBehaviour | None = None
        self.reaches: list[dict] = []
        self.problems: Counter = Counter()
        self.seq = 0
        self.events_sent = 0
        self.last_hand: np.ndarray | None = None
        self.last_hand_t: float | None = None
        self.last_hand_wall = 0.0
        self.reported_events = 0
        self.reach_started = False
        self.plan_published = False
        self.recorder = None
        if args.record or args.rerun_connect:
            from intentd.sim_bridge.recorder import Recorder

            self.recorder = Recorder("intentd-robot", path=args.record, connect=args.rerun_connect)
        sub = lambda kind: session.declare_subscriber(keys.subject_selector(self.prefix, kind),
                                                      zenoh.handlers.FifoChannel(1024))
        self.goals_sub, self.hand_sub, self.pred_sub = sub("goals"), sub("hand"), sub("prediction")
        self.publishers: dict[str, tuple] = {}

    def _load_robots(self, base: BasePose | None) -> None:
        """The arm (and, with --summary, the waiting baseline's own simulated arm) at ``base``."""
        self.robot = Robot.load(robot=self.args.robot, base=base, control_dt=1.0 / self.args.rate)
        self.home = self.robot.gripper_position()
        if self.args.summary:
            self.shadow_robot = Robot.load(robot=self.args.robot, base=base, control_dt=1.0 / self.args.rate)

    def _place(self, hand: np.ndarray) -> None:
        """``--robot-base auto``: place over the pending goal set and this hand (PlacementError if none)."""
        ids, positions = self.pending_goals
        base = place_base(auto_base_points(positions, hand), self.args.robot)
        print(f"intentd sim robot: {self.args.robot} base placed at {base.text()} (x,y,z,yaw) over "
              f"{len(ids)} goals and the hand at ({hand[0]:.2f}, {hand[1]:.2f}, {hand[2]:.2f})",
              file=sys.stderr, flush=True)
        self._load_robots(base)
        self.pending_goals = None
        self._set_goals(ids, positions)

    # ------------------------------------------------------------------ input
    def problem(self, reason: str) -> None:
        if self.problems[reason] == 0:
            print(f"intentd sim robot: ignoring input: {reason} (reported once, counted)", file=sys.stderr)
        self.problems[reason] += 1

    def _subject_of(self, sample: zenoh.Sample, kind: str) -> str | None:
        subject = keys.parse_subject(self.prefix, str(sample.key_expr), kind)
        if subject is None:
            self.problem(f"unexpected key {sample.key_expr}")
            return None
        if self.subject is None:
            self.subject = subject
            print(f"intentd sim robot: serving subject {subject!r}", file=sys.stderr)
        return subject if subject == self.subject else None

    def drain(self) -> HandoverPrediction | None:
        """Everything that arrived since the last tick; returns the newest usable prediction."""
        while (sample := self.goals_sub.try_recv()) is not None:
            if self._subject_of(sample, "goals") is None:
                continue
            goals = msgs.decode_goal_set(sample.payload.to_bytes())
            if isinstance(goals, msgs.DecodeError):
                self.problem(f"goal set: {goals.reason}")
                continue
            if self.recorder is not None:
                self.recorder.set_time(goals.t)
            if self.robot is None:  # auto placement waits for the first hand sample
                self.pending_goals = (goals.ids, np.asarray(goals.positions, dtype=float))
                continue
            self._set_goals(goals.ids, np.asarray(goals.positions, dtype=float))
        while (sample := self.hand_sub.try_recv()) is not None:
            if self._subject_of(sample, "hand") is None:
                continue
            hand = msgs.decode_hand(sample.payload.to_bytes())
            if isinstance(hand, msgs.DecodeError):
                self.problem(f"hand sample: {hand.reason}")
                continue
            point = np.asarray(hand.point, dtype=float)
            if self.robot is None and self.pending_goals is not None:
                self._place(point)
            if self.behaviour is None:
                self.problem("hand sample before any goal set")
            elif hand.reach == "start" or not self.reach_started:
                # A new reach: a fresh block in the hand (a tracker without onset marks gets one
                # reach starting at its first sample).
                self._close_reach()
                self.reach_started = True
                self.robot.respawn_block(point)
                self.behaviour.start_reach(hand.t, point)
                self.reported_events = 0
                self.plan_published = False
                if self.shadow is not None:
                    self.shadow_robot.respawn_block(point)
                    self.shadow.start_reach(hand.t, point)
                if self.recorder is not None:
                    self.recorder.set_time(hand.t)
                    self.recorder.reset_trail()
            self.last_hand, self.last_hand_t, self.last_hand_wall = point, hand.t, time.perf_counter()
            if self.recorder is not None:
                self.recorder.set_time(hand.t)
                self.recorder.log_hand(point)
        newest = None
        while (sample := self.pred_sub.try_recv()) is not None:
            if self._subject_of(sample, "prediction") is None:
                continue
            message = msgs.decode_prediction(sample.payload.to_bytes())
            if isinstance(message, msgs.DecodeError):
                self.problem(f"prediction: {message.reason}")
                continue
            if self.recorder is not None:
                self.recorder.log_prediction_message(message)
            view = to_handover_prediction(message)
            if view is None:
                self.problem("prediction without a forecast")
                continue
            if self.behaviour is not None and tuple(view.goal_ids) != self.behaviour.goal_ids:
                self.problem("prediction for goals other than the announced goal set")
                continue
            newest = view
        return newest

    def _set_goals(self, ids, positions: np.ndarray) -> None:
        if self.behaviour is None:
            self.behaviour = HandoverBehaviour(self.robot, ids, positions, self.config,
                                               mode="wait" if self.args.baseline else "predict")
        else:
            self.behaviour.set_goals(ids, positions)
        if self.shadow_robot is not None:
            if self.shadow is None:
                self.shadow = HandoverBehaviour(self.shadow_robot, ids, positions, self.config, mode="wait")
            else:
                self.shadow.set_goals(ids, positions)
        if self.recorder is not None:
            self.recorder.log_goals(ids, positions)

    # ------------------------------------------------------------------ output
    def _publisher(self, kind: str):
        if kind not in self.publishers:
            key = keys.robot_state_key(self.prefix, self.subject) if kind == "state" else keys.robot_event_key(
                self.prefix, self.subject)
            congestion = zenoh.CongestionControl.DROP if kind == "state" else zenoh.CongestionControl.BLOCK
            self.publishers[kind] = self.session.declare_publisher(key, encoding=msgs.ENCODING,
                                                                   congestion_control=congestion)
        return self.publishers[kind]

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def publish_state(self, now: float) -> None:
        b = self.behaviour
        takeover = None if b is None or b.plan is None or b.phase not in ("approach", "wait") else b.plan.point
        state = msgs.RobotState(t=now, seq=self._next_seq(), joints=tuple(self.robot.q().tolist()),
                                gripper=0.0 if self.robot.holding else 1.0, holding=self.robot.holding,
                                phase=b.phase if b is not None else "idle",
                                takeover=None if takeover is None else tuple(takeover.tolist()))
        self._publisher("state").put(msgs.encode_robot_state(state))

    def publish_events(self, now: float) -> None:
        b = self.behaviour
        for event in b.events[self.reported_events:]:
            name = EVENT_NAMES.get(event.kind)
            if name is None:
                continue
            # One "plan" per reach; later approaches (after a re-plan or a fallback) are re-plans,
            # already published by their own "replan" or "recover" event.
            if name == "plan" and self.plan_published:
                continue
            if name == "replan" and not self.plan_published:
                continue  # a fallback before any plan: the approach that follows is the plan
            if name == "plan":
                self.plan_published = True
            d = event.detail
            if name in ("plan", "replan"):
                goal, p, when = d["goal"], d["point"], b.plan.hand_time if b.plan else event.t
            elif name == "takeover":
                goal, p, when = b.delivery_goal or b.plan_goal, d["hand"], event.t
            elif name == "deliver":
                goal, p, when = d.get("delivered") or b.delivery_goal, self.robot.block_position().tolist(), event.t
            else:
                goal, p, when = b.plan_goal or "none", d["hand"], event.t
            message = msgs.RobotEvent(t=max(0.0, now), seq=self._next_seq(), event=name, goal=goal, p=tuple(p),
                                      time=max(0.0, when))
            self._publisher("event").put(msgs.encode_robot_event(message))
            self.events_sent += 1
            if self.recorder is not None:
                self.recorder.log_event(f"{name} {goal} at t={when:.3f}")
        self.reported_events = len(b.events)

    # ------------------------------------------------------------------ the loop
    def now(self) -> float:
        if self.last_hand_t is None:
            return 0.0
        return self.last_hand_t + (time.perf_counter() - self.last_hand_wall)

    def tick(self, tick: int) -> None:
        prediction = self.drain()
        b = self.behaviour
        if self.robot is None:  # auto placement: no arm until a goal set and a hand sample arrived
            return
        if b is None or self.last_hand is None:
            self.robot.hold()
            return
        now = self.now()
        if b.finished or not self.reach_started:
            self.robot.step_to(self.home)  # between reaches: go home and wait for the next one
        else:
            b.tick(now, self.last_hand, prediction)
        if self.shadow is not None:
            if self.shadow.finished or not self.reach_started:
                self.shadow_robot.step_to(self.home)
            else:
                self.shadow.tick(now, self.last_hand, None)
        self.publish_events(now)
        if self.recorder is not None and tick % 3 == 0:
            self.recorder.set_time(now, tick)
            self.recorder.log_robot(self.robot)
            self.recorder.log_takeover(b.plan.point if (b.plan is not None and b.phase in ("approach", "wait")) else None)

    def _close_reach(self) -> None:
        """Record the reach that is ending (at the next onset, or at exit) for --summary."""
        if self.shadow is None or not self.reach_started:
            return

        def outcome(b: HandoverBehaviour) -> dict:
            return {"success": b.t_grasp is not None,
                    "handover_s": None if b.t_grasp is None else b.t_grasp - b.t_onset,
                    "delivered": b.delivered_goal, "final_phase": b.phase,
                    "recovered": bool(b.recovering and b.t_grasp is not None)}

        record = {"onset": self.behaviour.t_onset, "predict": outcome(self.behaviour), "wait": outcome(self.shadow)}
        p, w = record["predict"]["handover_s"], record["wait"]["handover_s"]
        record["time_saved_s"] = None if p is None or w is None else w - p
        self.reaches.append(record)

    def summary(self) -> dict:
        """Per-reach outcomes of the predictive robot and the shadow baseline, and their aggregates."""
        out: dict = {"reaches": self.reaches}
        for mode in ("predict", "wait"):
            runs = [r[mode] for r in self.reaches]
            times = [r["handover_s"] for r in runs if r["handover_s"] is not None]
            out[mode] = {"success_rate": float(np.mean([r["success"] for r in runs])) if runs else None,
                         "median_handover_s": float(np.median(times)) if times else None}
        saved = [r["time_saved_s"] for r in self.reaches if r["time_saved_s"] is not None]
        out["median_time_saved_s"] = float(np.median(saved)) if saved else None
        return out

    def close(self) -> None:
        if self.args.summary:
            self._close_reach()
            self.reach_started = False
            with open(self.args.summary, "w", encoding="utf-8") as f:
                json.dump(self.summary(), f, indent=1)
        if self.recorder is not None:
            self.recorder.close()


def run(args: argparse.Namespace) -> int:
    if args.rate <= 0 or args.state_rate <= 0:
        print("intentd sim robot: --rate and --state-rate must be positive", file=sys.stderr)
        return 2
    if (code := names_error(args, "sim robot")) is not None:
        return code
    stop = {"now": False}

    def on_signal(signum, frame):  # finish the tick, close the session, exit 0
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    period = 1.0 / args.rate
    state_every = max(1, int(round(args.rate / args.state_rate)))
    try:
        base_from_args(args)
    except ValueError as error:
        print(f"intentd sim robot: {error}", file=sys.stderr)
        return 2
    session = zenoh.open(config_from_args(args))
    bridge = None
    try:
        try:
            bridge = RobotBridge(session, args)
        except FileNotFoundError as error:
            print(f"intentd sim robot: {error}", file=sys.stderr)
            return 2
        print("intentd sim robot: ready", file=sys.stderr, flush=True)
        start = time.perf_counter()
        tick = 0
        while not stop["now"]:
            try:
                bridge.tick(tick)
            except PlacementError as error:
                print(f"intentd sim robot: --robot-base auto: {error}", file=sys.stderr)
                return 2
            if bridge.behaviour is not None and bridge.subject is not None and tick % state_every == 0:
                bridge.publish_state(bridge.now())
            tick += 1
            if args.duration and time.perf_counter() - start >= args.duration:
                break
            # Fixed-rate pacing against the start time, so late ticks do not accumulate drift.
            delay = start + tick * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        if bridge.problems:
            print(f"intentd sim robot: ignored input: {dict(bridge.problems)}", file=sys.stderr)
        return 0
    finally:
        if bridge is not None:
            bridge.close()
        session.close()
