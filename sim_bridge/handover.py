"""Handover behaviour: meet the predicted hand, take the block, put it at the predicted target.

Mitra et al. (section 2 and the experiment design): "the robot moves to the predicted hand
trajectory for takeover and delivers the block to the predicted target by the user". Here:

* **Takeover point** (:func:`choose_takeover`, pure). The MAP goal's forecast is a path
  ``f_0..f_{S-1}`` (``f_0`` the current position) with the hand due at ``t_k = t_pred + k dt``. With the robot's estimated time to get
  to each point ``r_k`` (:meth:`Robot.time_to_reach`, inf outside the workspace), the takeover point
  is the earliest ``k`` with ``now + r_k + margin <= t_k``: the first place the robot can be
  waiting before the hand arrives. If there is none, the reachable point the hand reaches last
  (where the reach ends) is taken and the plan is marked late.
* **Takeover rule** (``HandoverConfig.rule``). ``"mean"`` (the default): the path is the MAP goal's
  mean and the robot plans once the MAP probability reaches ``threshold``. ``"spread"``: the
  prediction's calibrated covariances are used instead of the threshold: a point ``f_k`` of the MAP
  goal's mean path qualifies when the robot's capture ball covers the predicted hand there,
  ``P(||X_k - f_k|| <= capture_radius) >= confidence`` with ``X_k`` the forecast mixture
  ``sum_g P(g) Normal(m_gk, C_gk)`` (:func:`capture_probability`, Monte Carlo with fixed draws);
  the takeover point is the earliest qualifying point the robot reaches ``margin`` before the
  hand (else the qualifying reachable point the hand reaches last, marked late; no plan while no
  point qualifies). Goal uncertainty is inside the mixture, so no separate threshold is needed:
  a point far from every other goal's path is covered with at most about P(MAP). Every new
  prediction re-plans by the same rules.
* **Re-planning** (:func:`needs_replan`, pure), on a new confident prediction: when the MAP goal
  switches, or the current takeover point is more than ``replan_tolerance`` from the newly
  predicted path (it has moved off the path), or the plan has become late while the new choice is
  on time.
* **Phases** (:class:`HandoverBehaviour`): ``idle`` until the MAP probability reaches
  ``threshold`` (default 0.8); ``approach`` the takeover point; ``wait`` there; the hand inside
  ``capture_radius`` of the gripper (in approach or wait) means the block is taken: ``carry`` it to
  above the target, ``deliver`` (lower, release, let it settle), ``done``. When the hand comes to rest
  (speed below ``still_speed`` for ``still_time``) uncaught, the robot falls back to the
  baseline's move and goes to the resting hand (a ``recover`` event; ``recover=False`` turns this
  off); ``missed`` when that is off, the hand rests out of reach, or ``recover_timeout`` passes.
  The delivery target is the MAP goal at the moment of capture (after the hand lets go its
  motion says nothing more about the goal), or, after a fallback, the goal nearest the resting
  hand (the reach is over and its end point is the better evidence).
* **Waiting baseline** (``mode="wait"``): no prediction; wait for the hand to come to rest, go to
  it, take the block, deliver it to the goal nearest the resting hand.

Per episode (:func:`run_episode`, :func:`compare_with_baseline`): handover success, time from reach
onset to handover, the goal the block physically landed at (nearest goal within
``delivery_radius`` of its final position), correct delivery, and the time saved against the
waiting baseline on the same hand trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from intentd.sim_bridge.robot import Robot

PHASES = ("idle", "approach", "wait", "carry", "deliver", "done", "missed")


@dataclass(frozen=True)
class HandoverPrediction:
    """The part of a prediction the behaviour uses.

    ``means[g, k]`` is goal g's forecast hand position at ``t + k dt`` (the model's grid; row 0 is
    the current position, as the daemon's forecast writes it).
    """

    t: float
    goal_ids: tuple[str, ...]
    probabilities: np.ndarray  # (G,), sums to one
    means: np.ndarray  # (G, S, 3)
    dt: float
    mixture: np.ndarray | None = None  # (S, 3)
    cov: np.ndarray | None = None  # (G, S, 3, 3) calibrated position covariances, for rule "spread"

    def __post_init__(self) -> None:
        p = np.asarray(self.probabilities, dtype=float)
        means = np.asarray(self.means, dtype=float)
        G = len(self.goal_ids)
        if p.shape != (G,) or means.ndim != 3 or means.shape[0] != G or means.shape[2] != 3:
            raise ValueError(
                f"prediction shapes disagree: {G} goals, probabilities {p.shape}, means {means.shape}"
            )
        if not np.isclose(p.sum(), 1.0, atol=1e-6) or np.any(p < 0):
            raise ValueError(f"probabilities must be non-negative and sum to one (sum {p.sum():.6g})")
        if not self.dt > 0:
            raise ValueError(f"forecast dt must be positive, got {self.dt}")
        if self.cov is not None:
            cov = np.asarray(self.cov, dtype=float)
            if cov.shape != means.shape + (3,) or not np.all(np.isfinite(cov)):
                raise ValueError(f"covariances must be finite with shape {means.shape + (3,)}, got {cov.shape}")
            object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "probabilities", p)
        object.__setattr__(self, "means", means)

    @property
    def map_index(self) -> int:
        return int(np.argmax(self.probabilities))

    @property
    def map_goal(self) -> str:
        return self.goal_ids[self.map_index]

    @property
    def confidence(self) -> float:
        return float(self.probabilities[self.map_index])

    def forecast_times(self) -> np.ndarray:
        """(S,) absolute times of the forecast points (row 0 at ``t``)."""
        return self.t + self.dt * np.arange(self.means.shape[1])


@dataclass(frozen=True)
class TakeoverChoice:
    index: int  # forecast step
    point: np.ndarray  # (3,)
    hand_time: float  # absolute time the hand is due there
    robot_time: float  # absolute time the robot is estimated to be there
    on_time: bool  # robot_time + margin <= hand_time


def choose_takeover(
    path: np.ndarray, hand_times: np.ndarray, robot_times: np.ndarray, margin: float,
    admissible: np.ndarray | None = None,
) -> TakeoverChoice | None:
    """The earliest path point the robot reaches ``margin`` before the hand (pure, vectorised).

    ``path`` (S, 3), ``hand_times`` (S,) absolute, ``robot_times`` (S,) absolute (inf when
    unreachable). Falls back to the reachable point the hand reaches last (``on_time=False``);
    returns None when no point is reachable. ``admissible`` (S,) bool, when given, restricts the
    choice (fallback included) to those points (the spread rule's covered points).
    """
    path = np.asarray(path, dtype=float)
    hand_times = np.asarray(hand_times, dtype=float)
    robot_times = np.asarray(robot_times, dtype=float)
    if path.ndim != 2 or path.shape[1] != 3 or hand_times.shape != (len(path),) or robot_times.shape != hand_times.shape:
        raise ValueError(f"shapes disagree: path {path.shape}, hand {hand_times.shape}, robot {robot_times.shape}")
    allowed = np.ones(len(path), dtype=bool) if admissible is None else np.asarray(admissible, dtype=bool)
    if allowed.shape != hand_times.shape:
        raise ValueError(f"admissible has shape {allowed.shape}, expected {hand_times.shape}")
    on_time = (robot_times + margin <= hand_times) & allowed
    if np.any(on_time):
        k = int(np.argmax(on_time))
    else:
        reachable = np.flatnonzero(np.isfinite(robot_times) & allowed)
        if reachable.size == 0:
            return None
        k = int(reachable[-1])
    return TakeoverChoice(
        index=k,
        point=path[k].copy(),
        hand_time=float(hand_times[k]),
        robot_time=float(robot_times[k]),
        on_time=bool(on_time[k]),
    )


#: Standard normal draws of :func:`capture_probability` (fixed: the same prediction, the same plan).
CAPTURE_DRAWS = np.random.default_rng(20191103).standard_normal((256, 3))


def capture_probability(weights: np.ndarray, means: np.ndarray, cov: np.ndarray, centres: np.ndarray,
                        radius: float) -> np.ndarray:
    """Per forecast step k, ``P(||X_k - c_k|| <= radius)`` for ``X_k ~ sum_g w_g Normal(m_gk, C_gk)``.

    ``weights`` (G,), ``means`` (G, S, 3), ``cov`` (G, S, 3, 3), ``centres`` (S, 3) -> (S,). Each
    Gaussian's probability of the ball is the share of ``CAPTURE_DRAWS`` mapped through its Cholesky
    factor (a tiny jitter keeps a zero covariance, the current position, factorisable).
    """
    weights = np.asarray(weights, dtype=float)
    means, cov, centres = (np.asarray(a, dtype=float) for a in (means, cov, centres))
    L = np.linalg.cholesky(cov + 1e-12 * np.eye(3))
    offset = means - centres[None]  # (G, S, 3)
    points = offset[:, :, None, :] + np.einsum("gsab,nb->gsna", L, CAPTURE_DRAWS)  # (G, S, N, 3)
    inside = np.mean(np.sum(points * points, axis=-1) <= radius * radius, axis=-1)  # (G, S)
    return weights @ inside


def distance_to_path(point: np.ndarray, path: np.ndarray) -> float:
    """Distance from ``point`` (3,) to the polyline ``path`` (S, 3), vectorised over segments."""
    path = np.asarray(path, dtype=float)
    point = np.asarray(point, dtype=float)
    if len(path) == 1:
        return float(np.linalg.norm(point - path[0]))
    a, b = path[:-1], path[1:]
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.where(denom > 0, denom, 1.0), 0.0, 1.0)
    nearest = a + s[:, None] * ab
    return float(np.min(np.linalg.norm(point - nearest, axis=1)))


def needs_replan(
    current_goal: str | None,
    current: TakeoverChoice | None,
    new_goal: str,
    new: TakeoverChoice | None,
    new_path: np.ndarray,
    tolerance: float,
) -> bool:
    """Whether a new confident prediction should replace the current plan (rules in the module doc)."""
    if new is None:
        return False
    if current is None or current_goal != new_goal:
        return True
    if distance_to_path(current.point, new_path) > tolerance:
        return True
    return (not current.on_time) and new.on_time and float(np.linalg.norm(new.point - current.point)) > tolerance


TAKEOVER_RULES = ("mean", "spread")


@dataclass
class HandoverConfig:
    threshold: float = 0.8  # MAP probability that starts the approach (rule "mean")
    rule: str = "mean"  # takeover rule (module docstring): "mean" or "spread"
    confidence: float = 0.8  # rule "spread": probability the capture ball must cover the hand
    margin: float = 0.15  # s the robot should be waiting before the hand arrives
    replan_tolerance: float = 0.03  # m
    capture_radius: float = 0.05  # m, hand to gripper
    arrive_tolerance: float = 0.01  # m, gripper to takeover point: approach -> wait
    still_speed: float = 0.03  # m/s, the hand counts as at rest below this
    still_time: float = 0.25  # s at rest before the baseline moves / the predictive robot gives up
    carry_height: float = 0.12  # m above the target while carrying
    place_clearance: float = 0.008  # m between block and table when released
    settle_time: float = 0.3  # s after release before done
    recover: bool = True  # predictive mode: go to the hand if it comes to rest uncaught
    recover_timeout: float = 3.0  # s to reach the resting hand before the episode counts as missed
    delivery_radius: float = 0.06  # m, block final position to goal for a delivery to count
    speed_smoothing: float = 0.3  # EMA weight of the newest hand speed estimate


@dataclass
class HandoverEvent:
    t: float
    kind: str  # phase name entered, or "replan", "recover", "grasp", "release", "clamped"
    detail: dict = field(default_factory=dict)


class HandoverBehaviour:
    """The handover state machine around a :class:`Robot` (one tick per control period).

    ``mode="predict"`` follows predictions, ``mode="wait"`` is the waiting baseline. Call
    :meth:`start_reach` at reach onset, then :meth:`tick` every control period with the hand
    position and the newest prediction (or None when nothing new arrived).
    """

    def __init__(
        self,
        robot: Robot,
        goal_ids: Sequence[str],
        goal_positions: np.ndarray,
        config: HandoverConfig | None = None,
        mode: str = "predict",
    ) -> None:
        if mode not in ("predict", "wait"):
            raise ValueError(f"mode must be 'predict' or 'wait', got {mode!r}")
        checked = config or HandoverConfig()
        if checked.rule not in TAKEOVER_RULES:
            raise ValueError(f"takeover rule must be one of {TAKEOVER_RULES}, got {checked.rule!r}")
        if not 0 < checked.confidence < 1:
            raise ValueError(f"confidence must lie in (0, 1), got {checked.confidence}")
        self.robot = robot
        self.config = config or HandoverConfig()
        self.mode = mode
        self.set_goals(goal_ids, goal_positions)
        self.start_reach(0.0)

    def set_goals(self, goal_ids: Sequence[str], goal_positions: np.ndarray) -> None:
        positions = np.asarray(goal_positions, dtype=float)
        if positions.shape != (len(goal_ids), 3) or len(goal_ids) == 0:
            raise ValueError(f"{len(goal_ids)} goal ids but positions of shape {positions.shape}")
        self.goal_ids = tuple(goal_ids)
        self.goal_positions = positions

    def start_reach(self, t: float, hand_xyz: np.ndarray | None = None) -> None:
        """Reset for a new reach starting at time ``t`` from ``hand_xyz`` (the robot keeps its pose)."""
        self._onset_hand = None if hand_xyz is None else np.asarray(hand_xyz, dtype=float).copy()
        self.phase = "idle"
        self.t_onset = float(t)
        self.t_grasp: float | None = None
        self.t_release: float | None = None
        self.plan: TakeoverChoice | None = None
        self.plan_goal: str | None = None
        self.delivery_goal: str | None = None  # where the robot carries the block
        self.delivered_goal: str | None = None  # where the block came to rest (set when done)
        self.events: list[HandoverEvent] = []
        self.replans = 0
        self.recovering = False  # predictive mode gave up on the plan and goes to the resting hand
        self._t_recover = 0.0
        self._last_hand: tuple[float, np.ndarray] | None = None
        self._hand_speed = np.inf
        self._still_since: float | None = None
        self._target = self.robot.setpoint.copy()
        self._last_prediction: HandoverPrediction | None = None

    # ------------------------------------------------------------------ helpers
    def _enter(self, phase: str, t: float, **detail) -> None:
        self.phase = phase
        self.events.append(HandoverEvent(t, phase, detail))

    def _update_hand(self, t: float, hand: np.ndarray) -> None:
        if self._last_hand is not None:
            t0, p0 = self._last_hand
            if t > t0:
                speed = float(np.linalg.norm(hand - p0) / (t - t0))
                w = self.config.speed_smoothing
                self._hand_speed = speed if not np.isfinite(self._hand_speed) else (1 - w) * self._hand_speed + w * speed
        self._last_hand = (t, hand.copy())
        if self._hand_speed < self.config.still_speed:
            if self._still_since is None:
                self._still_since = t
        else:
            self._still_since = None

    def hand_at_rest(self, t: float) -> bool:
        return self._still_since is not None and t - self._still_since >= self.config.still_time

    def _plan_from(self, prediction: HandoverPrediction, now: float) -> tuple[str, TakeoverChoice | None, np.ndarray]:
        g = prediction.map_index
        path = prediction.means[g]
        robot_times = now + np.asarray(self.robot.time_to_reach(path))
        admissible = None
        if self.config.rule == "spread":
            covered = capture_probability(prediction.probabilities, prediction.means, prediction.cov, path,
                                          self.config.capture_radius)
            admissible = covered >= self.config.confidence
        choice = choose_takeover(path, prediction.forecast_times(), robot_times, self.config.margin, admissible)
        return prediction.goal_ids[g], choice, path

    def _consider(self, prediction: HandoverPrediction, now: float) -> None:
        if self.config.rule == "spread":
            if prediction.cov is None:
                return  # no spread to plan on: nothing new to go by
        elif prediction.confidence < self.config.threshold:
            return
        goal, choice, path = self._plan_from(prediction, now)
        if choice is None:
            return
        if needs_replan(self.plan_goal, self.plan, goal, choice, path, self.config.replan_tolerance):
            first = self.plan is None
            self.plan, self.plan_goal = choice, goal
            if not first:
                self.replans += 1
                self.events.append(HandoverEvent(now, "replan", {"goal": goal, "point": choice.point.tolist()}))
            if self.phase in ("idle", "wait") or first:
                self._enter("approach", now, goal=goal, point=choice.point.tolist(), on_time=choice.on_time)
            self._target = choice.point.copy()

    def _goal_position(self, goal: str) -> np.ndarray:
        return self.goal_positions[self.goal_ids.index(goal)]

    def _nearest_goal(self, xyz: np.ndarray) -> tuple[str, float]:
        d = np.linalg.norm(self.goal_positions - xyz, axis=1)
        k = int(np.argmin(d))
        return self.goal_ids[k], float(d[k])

    # ------------------------------------------------------------------ the tick
    def tick(self, now: float, hand_xyz: np.ndarray | None, prediction: HandoverPrediction | None = None):
        """Advance one control period: update the state machine, then step the robot once."""
        cfg = self.config
        robot = self.robot
        if hand_xyz is not None:
            hand = np.asarray(hand_xyz, dtype=float)
            self._update_hand(now, hand)
            if robot.has_scene:
                robot.set_hand(hand)
        else:
            hand = None if self._last_hand is None else self._last_hand[1]
        if prediction is not None:
            self._last_prediction = prediction

        if self.phase in ("idle", "approach", "wait"):
            self._tick_meet(now, hand, prediction)
        elif self.phase == "carry":
            if np.linalg.norm(robot.gripper_position() - self._target) <= cfg.arrive_tolerance:
                # Lower until the block (not the gripper) is place_clearance above the goal,
                # as far as the workspace floor allows.
                place = self._goal_position(self.delivery_goal) + [0.0, 0.0, robot.block_half_size + cfg.place_clearance]
                self._target = robot.workspace.clamp(place - self._block_offset())[0]
                self._enter("deliver", now, goal=self.delivery_goal)
        elif self.phase == "deliver":
            if self.t_release is None and np.linalg.norm(robot.gripper_position() - self._target) <= cfg.arrive_tolerance:
                robot.release()
                self.t_release = now
                self.events.append(HandoverEvent(now, "release", {"block": robot.block_position().tolist()}))
                self._target = self._target + np.array([0.0, 0.0, cfg.carry_height])
            elif self.t_release is not None and now - self.t_release >= cfg.settle_time:
                goal, dist = self._nearest_goal(robot.block_position())
                self.delivered_goal = goal if dist <= cfg.delivery_radius else None
                self._enter("done", now, delivered=self.delivered_goal)

        report = robot.step_to(self._target)
        if report.clamped and (not self.events or self.events[-1].kind != "clamped"):
            self.events.append(HandoverEvent(now, "clamped", {"requested": report.requested.tolist()}))
        return report

    def _tick_meet(self, now: float, hand: np.ndarray | None, prediction: HandoverPrediction | None) -> None:
        """idle / approach / wait: plan from predictions, capture the block, or fall back."""
        cfg, robot = self.config, self.robot
        if self.mode == "predict" and prediction is not None and not self.recovering:
            self._consider(prediction, now)
        if hand is None:
            return
        gripper = robot.gripper_position()
        if self.phase in ("approach", "wait") and np.linalg.norm(hand - gripper) <= cfg.capture_radius:
            robot.grasp()
            self.t_grasp = now
            if self.mode == "predict" and not self.recovering and self._last_prediction is not None:
                self.delivery_goal = self._last_prediction.map_goal
            else:  # the reach is over: where the hand came to rest is the best evidence
                self.delivery_goal = self._nearest_goal(hand)[0]
            self.events.append(HandoverEvent(now, "grasp", {"hand": hand.tolist()}))
            self._enter("carry", now, goal=self.delivery_goal)
            above = self._goal_position(self.delivery_goal) + [0.0, 0.0, cfg.carry_height]
            self._target = robot.workspace.clamp(above - self._block_offset())[0]
            return
        if self.recovering:
            self._target = hand.copy()  # follow the resting hand
            if now - self._t_recover > cfg.recover_timeout:
                self._enter("missed", now, hand=hand.tolist())
            return
        if self.phase == "approach" and np.linalg.norm(gripper - self._target) <= cfg.arrive_tolerance:
            self._enter("wait", now, point=self._target.tolist())
            return
        at_rest = self.hand_at_rest(now) and self._moved_since_onset(hand)
        if not at_rest or (self.mode == "wait" and self.phase != "idle"):
            return
        reachable = bool(robot.workspace.contains(hand[None])[0])
        if self.mode == "predict" and (not cfg.recover or not reachable):
            self._enter("missed", now, hand=hand.tolist())
            return
        # Go to the resting hand: the baseline's whole behaviour, the predictive one's fallback.
        self.plan = TakeoverChoice(-1, hand.copy(), now, now + float(robot.time_to_reach(hand)), True)
        self.plan_goal = self._nearest_goal(hand)[0]
        self._target = hand.copy()
        if self.mode == "predict":
            self.recovering, self._t_recover = True, now
            self.events.append(HandoverEvent(now, "recover", {"goal": self.plan_goal, "point": hand.tolist()}))
        if self.phase == "idle":
            self._enter("approach", now, goal=self.plan_goal, point=hand.tolist(), on_time=self.mode == "wait")
        else:
            self.phase = "approach"

    def _block_offset(self) -> np.ndarray:
        """Block centre relative to the gripper site (fixed while it is welded to the gripper)."""
        return self.robot.block_position() - self.robot.gripper_position()

    def _moved_since_onset(self, hand: np.ndarray) -> bool:
        """The hand has left its onset position (a hand resting before the reach is not a miss)."""
        if self._onset_hand is None:
            return True
        return float(np.linalg.norm(hand - self._onset_hand)) > 0.05

    @property
    def target(self) -> np.ndarray:
        """The gripper target of the current phase."""
        return self._target.copy()

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "missed")


@dataclass
class EpisodeResult:
    mode: str
    success: bool  # the block was taken from the hand
    handover_time: float | None  # s from reach onset to the grasp
    delivered_goal: str | None  # goal the block landed at (within delivery_radius)
    correct_delivery: bool
    final_phase: str
    replans: int
    recovered: bool  # took the block only by going to the resting hand
    events: list[HandoverEvent]
    block_position: np.ndarray


def hand_at(t: float, times: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Hand position at ``t`` by linear interpolation of the samples (held at both ends)."""
    return np.array([np.interp(t, times, positions[:, i]) for i in range(3)])


# Called once per hand sample as it becomes visible: (index, t, position) -> a prediction or None.
PredictionSource = Callable[[int, float, np.ndarray], HandoverPrediction | None]


def predictions_from_model(model, goal_ids: Sequence[str], goal_positions: np.ndarray,
                           forecast_steps: int = 45,
                           spread: Callable[..., np.ndarray] | None = None) -> PredictionSource:
    """Causal predictions from a model (inverse LQR, grid or MEDIRL), made the way the daemon
    makes them, through the interface it serves every model by (``served_model``).

    Per hand sample: ``track.push(t, p)`` gives the model-grid states due, each goes to
    ``posterior.update`` (the per-goal likelihood terms of Gaurav eq. 12, fused by Bayes as in Mitra
    eq. 2), after the sample itself to ``posterior.observe`` (the kinematic cues), then ``posterior.forecast`` gives the per-goal mean paths (row 0 the current position)
    at the time of the newest grid state. A new source starts a new reach. With ``spread`` the
    predictions carry covariances: ``spread(posterior, forecast)`` gives the calibrated (G, S, 3, 3)
    covariances the spread rule plans on from the model's forecast (and the posterior behind it).
    """
    from intentd.daemon.model.served import served_model

    served = served_model(model)
    track = served.new_track()
    posterior = served.new_posterior(np.asarray(goal_positions, dtype=float))
    dt = float(served.forecast_step_s)
    ids = tuple(goal_ids)

    def source(index: int, t: float, position: np.ndarray) -> HandoverPrediction | None:
        posterior.observe(float(t), np.asarray(position, dtype=float))
        states = track.push(float(t), np.asarray(position, dtype=float))
        for _, x in states:
            posterior.update(x)
        if not states or posterior.steps < 2:
            return None
        fc = posterior.forecast(steps=forecast_steps, with_cov=spread is not None)
        return HandoverPrediction(t=float(states[-1][0]), goal_ids=ids, probabilities=posterior.probabilities,
                                  means=fc.means, dt=dt, mixture=fc.mixture,
                                  cov=None if spread is None else spread(posterior, fc))

    return source


def run_episode(
    robot: Robot,
    times: np.ndarray,
    hand: np.ndarray,
    goal_ids: Sequence[str],
    goal_positions: np.ndarray,
    true_goal: str,
    *,
    mode: str = "predict",
    predictions: PredictionSource | None = None,
    config: HandoverConfig | None = None,
    tail: float = 4.0,
) -> EpisodeResult:
    """Simulate one reach: the hand follows ``times``/``hand`` (held at the end), the robot ticks.

    ``predictions(index, t, position)`` is called for each hand sample when it becomes visible and
    returns a new prediction or None (only used in "predict" mode). The robot starts from its home pose with the block in the hand. The run ends when the
    behaviour is done or missed, or ``tail`` seconds after the last hand sample.
    """
    times = np.asarray(times, dtype=float)
    hand = np.asarray(hand, dtype=float)
    robot.reset(hand_xyz=hand[0])
    behaviour = HandoverBehaviour(robot, goal_ids, goal_positions, config, mode=mode)
    behaviour.start_reach(float(times[0]), hand[0])
    dt = robot.control_dt
    t = float(times[0])
    end = float(times[-1]) + tail
    visible = 0  # hand samples seen so far
    while t <= end and not behaviour.finished:
        pred = None
        while visible < len(times) and times[visible] <= t + 1e-12:
            if predictions is not None and mode == "predict":
                pred = predictions(visible, float(times[visible]), hand[visible]) or pred
            visible += 1
        behaviour.tick(t, hand_at(t, times, hand), pred)
        t += dt
    delivered = behaviour.delivered_goal
    return EpisodeResult(
        mode=mode,
        success=behaviour.t_grasp is not None,
        handover_time=None if behaviour.t_grasp is None else behaviour.t_grasp - float(times[0]),
        delivered_goal=delivered,
        correct_delivery=delivered == true_goal,
        final_phase=behaviour.phase,
        replans=behaviour.replans,
        recovered=behaviour.recovering and behaviour.t_grasp is not None,
        events=list(behaviour.events),
        block_position=robot.block_position(),
    )


def compare_with_baseline(
    robot: Robot,
    times: np.ndarray,
    hand: np.ndarray,
    goal_ids: Sequence[str],
    goal_positions: np.ndarray,
    true_goal: str,
    predictions: PredictionSource,
    config: HandoverConfig | None = None,
) -> dict:
    """Predictive run and waiting-baseline run on the same reach; ``time_saved`` = baseline - predictive."""
    pred = run_episode(robot, times, hand, goal_ids, goal_positions, true_goal, mode="predict",
                       predictions=predictions, config=config)
    base = run_episode(robot, times, hand, goal_ids, goal_positions, true_goal, mode="wait", config=config)
    saved = None
    if pred.handover_time is not None and base.handover_time is not None:
        saved = base.handover_time - pred.handover_time
    return {"predict": pred, "wait": base, "time_saved": saved}


def evaluate_episodes(robot: Robot, episodes, goals_of, source_for, config: HandoverConfig | None = None) -> dict:
    """Predictive behaviour against the waiting baseline over many reaches.

    ``goals_of(episode) -> GoalSet``; ``source_for(episode, goals) -> PredictionSource`` (a fresh
    one per episode). Returns the per-episode comparisons and a summary: success, correct
    delivery and fallback (``recovered``) rates of both behaviours, median handover times, and the median and mean time saved
    over the episodes where both handed over.
    """
    results = []
    for episode in episodes:
        goals = goals_of(episode)
        results.append(compare_with_baseline(robot, episode.t, episode.hand, goals.ids, goals.positions,
                                             episode.goal, source_for(episode, goals), config))
    summary: dict = {"episodes": len(results)}
    for mode in ("predict", "wait"):
        runs = [r[mode] for r in results]
        times = [r.handover_time for r in runs if r.handover_time is not None]
        summary[mode] = {
            "success_rate": float(np.mean([r.success for r in runs])) if runs else float("nan"),
            "correct_delivery_rate": float(np.mean([r.correct_delivery for r in runs])) if runs else float("nan"),
            "recovered_rate": float(np.mean([r.recovered for r in runs])) if runs else float("nan"),
            "median_handover_s": float(np.median(times)) if times else float("nan"),
        }
    saved = [r["time_saved"] for r in results if r["time_saved"] is not None]
    summary["median_time_saved_s"] = float(np.median(saved)) if saved else float("nan")
    summary["mean_time_saved_s"] = float(np.mean(saved)) if saved else float("nan")
    return {"results": results, "summary": summary}
