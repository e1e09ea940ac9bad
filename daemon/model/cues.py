"""Kinematic cues fused with the inverse-LQR evidence: one log-linear pool, fitted on new people.

The soft-LQR likelihood reads a reach through the training people's timing and kinematics; on a
new person that evidence is strong and, where the person moves differently, wrong, while simple
goal-relative cues (is the hand heading for the goal, how far is it, does the reach's amplitude
fit the goal's distance) transfer across people. The served posterior pools both:

    log P(g | s_1:n) = w(rho) log L(g) + sum_k c_k(rho) f_k(g | s_1:n) + log prior(g) - (normaliser)
    w(rho) = w_0 + w_1 min(rho, RHO_MAX),   c(rho) = c + d min(rho, RHO_MAX),
    rho = (distance travelled) / scale

with ``log L(g) = log sum_h P(h | g) P(s | g, h)^tau`` the tempered evidence of the posterior
(``GoalPosterior.log_likelihood``; Gaurav eq. 4 and 12), ``f_k`` the conditional logit's
goal-relative features (McFadden 1974, Gaurav ref. [8]; :data:`CUE_FEATURES`, the same as the
``logistic_regression`` baseline's, from the hand samples themselves), and the prior the
model's and the external one (gaze, Mitra eq. 1-2) by Bayes as before. The weight on the model's
evidence grows with the share of the reach travelled (``scale`` is the mean start-to-goal
distance), ``w_0, w_1 >= 0``: a new person's first centimetres say little about the training
people's cost, their whole reach says more. The cues' weights move with ``rho`` too (``d``, zero
unless validation keeps it): one sharpness for the whole reach leaves a pool over-confident early
and under-confident late. ``(w_0, w_1, c, d)`` are fitted by the log loss of the
true goal on a held-out person (``intentd.tools.cue_fit``), so how much the model's evidence is
trusted against the cues is learnt on someone the model never saw. It is a product of experts
(Hinton 2002) whose weights are a conditional logit's: our extension of the seeds.
``w_0 = 1, w_1 = 0, c = d = 0`` is the posterior without cues, exactly.

**Arrival** (:class:`Arrival`, ``CueWeights.arrival``; our extension, not in the seeds). The
model is of one reach towards one goal, so what the hand does once it has stopped at a goal (a
recording or a live stream running on past the grasp: the hand leaves towards the next object)
is not evidence about the reach that ended. The reach is taken to have ended at a goal at the
first read-out where the hand has slowed below ``speed_share`` of its peak speed so far, within
``radius_m`` of its nearest goal ``k``, having covered at least ``progress_share`` of its start's
distance to ``k``. From then on the pool's score is held at its value at that read-out, plus the
log-likelihood of the stopping point ``p_a`` under an isotropic normal around each goal,

    log P(g | s_1:n) = score_a(g) - ||p_a - g||^2 / (2 sigma_stop^2) + log prior(g) - (normaliser),

``sigma_stop`` = ``stop_spread_m`` (the constant of the normal is the same for every goal). A
hand that stops at a goal is then read as reaching it, whatever the model expected of its
timing, and a later departure does not move the belief. A reach whose end is *known*
(:meth:`CueTrack.end`: a hand sample marked ``reach: "end"`` in the daemon, the last sample of
a whole episode offline) has ended where the hand is, moving or not: at that read-out the speed
condition is waived and the radius and progress conditions alone decide. Some people grasp
without coming to rest, and the marker is the only sign that their reach is over. Without
``arrival`` the pool is the one above, exactly.

Everything here is pure and O(G) per read-out; :class:`CueTrack` keeps the running quantities of
the reach (start, path length, velocity, peak speed and its time) as the hand samples arrive
(``GoalPosterior.observe``, after the sample's grid states), and the held score once it arrived.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

__all__ = ["CUE_FEATURES", "Arrival", "DEFAULT_ARRIVAL", "CueWeights", "CueTrack", "pool"]

#: The goal-relative features, in order (each a function of the reach so far and one goal).
CUE_FEATURES = (
    "cos_displacement",  # cos angle(p_t - p_0, g - p_0)
    "cos_displacement_x_path",  # ... times the distance travelled / scale
    "cos_displacement_x_elapsed",  # ... times the elapsed time (s)
    "cos_velocity",  # cos angle(v_t, g - p_t)
    "cos_velocity_x_speed",  # ... times the speed relative to the peak so far
    "distance",  # ||g - p_t|| / scale
    "log_remaining",  # log(||g - p_t|| / ||g - p_0||), floored at log 0.02
    "progress",  # (||g - p_0|| - ||g - p_t||) / scale
    "amplitude_mismatch",  # | 2 v_peak t_peak / 1.875 - ||g - p_0|| | / scale (minimum jerk)
)
_TINY = 1e-12
_REMAINING_FLOOR = 0.02
#: The velocity is the displacement over this trailing window (s), as the baseline's.
VELOCITY_WINDOW_S = 0.1
#: Up to this many goals the read-out's cue score is computed over floats, above it with NumPy.
SCALAR_GOALS = 24
RHO_MAX = 2.0  # the travelled share past which the model's weight stops growing (walking reaches)


@dataclass(frozen=True)
class Arrival:
    """When a reach has ended at a goal, and how sharply its stopping point names the goal
    (module docstring, Arrival). ``speed_share`` in (0, 1): the speed below this share of the
    peak so far is a stop; ``radius_m`` > 0: the nearest goal at most this far; ``progress_share``
    in [0, 1]: the share of the start's distance to that goal covered; ``stop_spread_m`` > 0:
    sigma_stop (m). The model file's ``cues.arrival``."""

    speed_share: float = 0.2
    radius_m: float = 0.2
    progress_share: float = 0.5
    stop_spread_m: float = 0.03

    def __post_init__(self):
        checks = (("speed_share", 0.0 < self.speed_share < 1.0, "in (0, 1)"),
                  ("radius_m", 0.0 < self.radius_m, "positive"),
                  ("progress_share", 0.0 <= self.progress_share <= 1.0, "in [0, 1]"),
                  ("stop_spread_m", 0.0 < self.stop_spread_m, "positive"))
        for name, ok, what in checks:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
                raise ValueError(f"arrival {name} must be {what}, got {value!r}")

    def to_dict(self) -> dict:
        return {"speed_share": float(self.speed_share), "radius_m": float(self.radius_m),
                "progress_share": float(self.progress_share), "stop_spread_m": float(self.stop_spread_m)}

    @classmethod
    def from_dict(cls, d: dict, where: str = "cues.arrival") -> "Arrival":
        if not isinstance(d, dict) or set(d) - set(cls.__dataclass_fields__):
            raise ValueError(f"{where} must be a table of {', '.join(cls.__dataclass_fields__)}")
        try:
            return cls(**{k: float(v) for k, v in d.items()})
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None


#: The arrival a newly trained model serves (``intentd train --no-arrival`` serves none): chosen
#: on held-out people of JoV and the synthetic handover (README, "Arrival").
DEFAULT_ARRIVAL = Arrival()


@dataclass(frozen=True)
class CueWeights:
    """``w_0`` (``model_weight``) and ``w_1`` (``model_weight_travelled``), both >= 0, weigh the
    model's log evidence; ``c`` (``coef``, one per :data:`CUE_FEATURES`) and ``d``
    (``coef_travelled``, the same length, or empty for zeros) the cues; the model file's
    ``evidence.cues``."""

    model_weight: float
    coef: tuple[float, ...]
    model_weight_travelled: float = 0.0
    coef_travelled: tuple[float, ...] = ()
    arrival: Arrival | None = None  # the reach's end at a goal (module docstring); None: never

    def __post_init__(self):
        for w in (self.model_weight, self.model_weight_travelled):
            if not (math.isfinite(w) and w >= 0.0):
                raise ValueError(f"cue model weights must be finite and >= 0, got {w!r}")
        if len(self.coef) != len(CUE_FEATURES) or not all(math.isfinite(c) for c in self.coef):
            raise ValueError(f"cues need {len(CUE_FEATURES)} finite coefficients ({', '.join(CUE_FEATURES)})")
        if len(self.coef_travelled) not in (0, len(CUE_FEATURES)) or not all(
                math.isfinite(c) for c in self.coef_travelled):
            raise ValueError(f"coef_travelled needs none or {len(CUE_FEATURES)} finite coefficients")
        # whether any cue is weighed: the evidence-alone pool (evidence_alone) skips the cue score,
        # exactly zero, at every read-out of the per-sample path
        object.__setattr__(self, "reads_cues", any(self.coef) or any(self.coef_travelled))

    def to_dict(self) -> dict:
        return {"model_weight": float(self.model_weight),
                "model_weight_travelled": float(self.model_weight_travelled),
                "features": list(CUE_FEATURES), "coef": [float(c) for c in self.coef],
                "coef_travelled": [float(c) for c in self.coef_travelled],
                **({} if self.arrival is None else {"arrival": self.arrival.to_dict()})}

    @classmethod
    def from_dict(cls, d: dict, where: str = "evidence.cues") -> "CueWeights":
        """From a model file's ``where`` field (the inverse-LQR file's ``evidence.cues``, a grid
        file's ``cues``); ValueError naming what is wrong."""
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a table")
        names = tuple(d.get("features", CUE_FEATURES))
        if names != CUE_FEATURES:
            raise ValueError(f"{where}.features must be {list(CUE_FEATURES)}, got {list(names)}")
        # a file written before the arrival existed serves none, exactly as before
        arrival = None if d.get("arrival") is None else Arrival.from_dict(d["arrival"], where=f"{where}.arrival")
        try:
            return cls(model_weight=float(d["model_weight"]), coef=tuple(float(c) for c in d["coef"]),
                       model_weight_travelled=float(d.get("model_weight_travelled", 0.0)),
                       coef_travelled=tuple(float(c) for c in d.get("coef_travelled", ())), arrival=arrival)
        except (KeyError, TypeError) as e:
            raise ValueError(f"{where} needs model_weight and coef ({e})") from None

    @classmethod
    def evidence_alone(cls, arrival: Arrival) -> "CueWeights":
        """The pool that is the model's evidence alone (``w_0 = 1``, every other weight 0), serving
        ``arrival``: the reach's end where no cue pool is kept."""
        return cls(model_weight=1.0, coef=(0.0,) * len(CUE_FEATURES), arrival=arrival)

    @property
    def is_evidence_alone(self) -> bool:
        """True for :meth:`evidence_alone`'s weights (whatever the arrival)."""
        return self.model_weight == 1.0 and self.model_weight_travelled == 0.0 and not self.reads_cues

    def without_arrival(self) -> "CueWeights | None":
        """These weights serving no arrival; None (no pool) for :meth:`evidence_alone`'s, which
        are there only to serve one."""
        return None if self.is_evidence_alone else replace(self, arrival=None)

    def weight(self, travelled: float) -> float:
        """``w(rho) = w_0 + w_1 min(rho, RHO_MAX)``."""
        return self.model_weight + self.model_weight_travelled * min(travelled, RHO_MAX)

    def coefficients(self, travelled: float) -> tuple[float, ...]:
        """``c(rho) = c + d min(rho, RHO_MAX)``, per :data:`CUE_FEATURES`."""
        if not self.coef_travelled:
            return self.coef
        r = min(travelled, RHO_MAX)
        return tuple(c + r * d for c, d in zip(self.coef, self.coef_travelled))


def pool(weights: CueWeights, track: "CueTrack", goals: np.ndarray, log_evidence: np.ndarray) -> np.ndarray:
    """(G,) the pool's log score before the prior, ``w(rho) log L(g) + c(rho) . f(g)`` (module
    docstring) for a model's log evidence ``log_evidence`` (G,) and the reach ``track`` has seen;
    ``w = 0`` drops the evidence (even an impossible goal's, which the cues alone then score).
    With ``weights.arrival``, from the read-out at which the reach ended at a goal on, the score
    of that read-out plus the stopping point's log-likelihood (module docstring, Arrival)."""
    held = track.held
    if held is not None and held[0] is goals:
        return held[1]
    rho = track.travelled(goals)
    w = weights.weight(rho)
    base = w * log_evidence if w > 0 else np.zeros(len(goals))
    score = base + track.score(goals, weights.coefficients(rho)) if weights.reads_cues else base
    if weights.arrival is not None:
        stop = track.arrival_log_likelihood(goals, weights.arrival)
        if stop is not None:
            score = score + stop
            track.held = (goals, score)
    return score


class CueTrack:
    """The running quantities of one reach that the cues need, from the hand samples themselves
    (``push(t, p)``, every sample as it arrives: the model's grid states lag the newest sample by
    up to a step, which early in a quick reach is a large share of what has been seen), exactly
    as the ``logistic_regression`` baseline computes them from an episode (``tools.baselines.
    Kinematics``): the velocity over a causal :data:`VELOCITY_WINDOW_S` window, the path, the peak
    speed and its (latest) time. :meth:`features` evaluates them against a goal set."""

    def __init__(self, window_s: float = VELOCITY_WINDOW_S):
        self.window_s = float(window_s)
        self.reset()

    def reset(self) -> None:
        self.start: np.ndarray | None = None
        self.t0 = 0.0
        self.position = self.velocity = None
        self.elapsed = 0.0  # s since the reach's first sample
        self.path = 0.0  # metres travelled
        self.peak_speed = 0.0  # m/s
        self.peak_elapsed = 0.0  # s, the latest time the peak was reached
        self._recent: deque = deque()  # earlier samples (t, x, y, z) still inside the window
        self._for = None  # (goals, start-to-goal terms) of the last goal set asked about
        self._for_scalar = None  # the same as floats, per goal (score)
        self.held = None  # (goals, score): the pool's score held once the reach arrived (pool)
        self.ended = False  # the reach's end is known to be the newest sample (end)

    def end(self) -> None:
        """The newest sample is the reach's known end (module docstring, Arrival): the arrival's
        speed condition no longer applies. Until the next :meth:`reset`."""
        self.ended = True

    def push(self, t: float, p) -> None:
        t = float(t)
        px, py, pz = (float(c) for c in p[0:3])
        recent = self._recent
        if self.start is None:
            self.start = np.array((px, py, pz))
            self.t0 = t
            self._for = self._for_scalar = None
            vx = vy = vz = 0.0  # a reach starts from rest (the baseline's v_0 = 0)
        else:
            qx, qy, qz = self.position
            self.path += math.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)
            # the earliest earlier sample within the window, else the previous one
            while len(recent) > 1 and recent[0][0] < t - self.window_s:
                recent.popleft()
            tj, jx, jy, jz = recent[0]
            dt = t - tj
            vx, vy, vz = ((px - jx) / dt, (py - jy) / dt, (pz - jz) / dt) if dt > 0 else (0.0, 0.0, 0.0)
        recent.append((t, px, py, pz))
        self.position, self.velocity = (px, py, pz), (vx, vy, vz)
        self.elapsed = t - self.t0
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed >= self.peak_speed:
            self.peak_speed, self.peak_elapsed = speed, self.elapsed

    def _goal_terms(self, goals: np.ndarray):
        """Start-to-goal vectors, distances and the scale: fixed for a reach and a goal set, so
        computed once per (reach, goal set) and reused by every read-out."""
        cached = self._for
        if cached is not None and cached[0] is goals:
            return cached[1]
        start_to_goal = goals - self.start
        start_distance = np.sqrt(np.einsum("gi,gi->g", start_to_goal, start_to_goal))
        scale = max(float(start_distance.mean()), _TINY)
        terms = (start_to_goal, start_distance, scale, np.maximum(start_distance, _TINY))
        self._for = (goals, terms)
        return terms

    def arrival_log_likelihood(self, goals: np.ndarray, arrival: Arrival) -> np.ndarray | None:
        """``-||p - g||^2 / (2 sigma_stop^2)`` per goal (G,) if the reach has ended at a goal at
        the newest sample (``arrival``'s rule, module docstring; at a known end, :meth:`end`,
        whatever the speed), else None. O(1) while the hand is faster than the rule's share of
        its peak and its end is not known, O(G) otherwise."""
        if self.start is None:
            return None
        vx, vy, vz = self.velocity
        if not (self.ended or math.sqrt(vx * vx + vy * vy + vz * vz) < arrival.speed_share * self.peak_speed):
            return None
        goals = np.asarray(goals, dtype=float)
        to_goal = goals - np.asarray(self.position)
        squared = np.einsum("gi,gi->g", to_goal, to_goal)
        k = int(np.argmin(squared))
        distance = math.sqrt(float(squared[k]))
        start_distance = float(self._goal_terms(goals)[1][k])
        if distance > arrival.radius_m or start_distance - distance < arrival.progress_share * start_distance:
            return None
        return -0.5 * squared / arrival.stop_spread_m ** 2

    def travelled(self, goals: np.ndarray) -> float:
        """``rho``: the distance travelled over the mean start-to-goal distance (0 before a sample)."""
        if self.start is None:
            return 0.0
        return self.path / self._goal_terms(np.asarray(goals, dtype=float))[2]

    def score(self, goals: np.ndarray, coef: np.ndarray) -> np.ndarray:
        """``c . f(g)`` per goal (G,), equal to ``features(goals) @ coef`` (a test): what the
        served posterior adds at every read-out. Up to :data:`SCALAR_GOALS` goals it is a loop over
        floats (each NumPy call costs more than a goal's arithmetic at these sizes), else NumPy."""
        goals = np.asarray(goals, dtype=float)
        if self.start is None:
            return np.zeros(len(goals))
        if len(goals) > SCALAR_GOALS:
            return self.features(goals) @ np.asarray(coef, dtype=float)
        cached = self._for_scalar
        if cached is None or cached[0] is not goals:
            stg, sd, scale, floor = self._goal_terms(goals)
            cached = (goals, [(float(a), float(b), float(c), float(d), float(e)) for (a, b, c), d, e
                              in zip(stg, sd, floor)], scale)
            self._for_scalar = cached
        _, per_goal, scale = cached
        c0, c1, c2, c3, c4, c5, c6, c7, c8 = (float(c) for c in coef)
        px, py, pz = self.position
        vx, vy, vz = self.velocity
        sx, sy, sz = self.start
        dx, dy, dz = px - sx, py - sy, pz - sz
        moved = math.sqrt(dx * dx + dy * dy + dz * dz)
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        relative_speed = speed / max(self.peak_speed, _TINY)
        amplitude = 2.0 * (self.peak_speed / scale) * self.peak_elapsed / 1.875
        heading_weight = c0 + c1 * (self.path / scale) + c2 * self.elapsed  # f0, f1, f2 share cos_d
        velocity_weight = c3 + c4 * relative_speed  # f3, f4 share cos_v
        out = []
        for gx, gy, gz, sd, sd_floor in per_goal:
            norms = moved * sd
            cos_d = (gx * dx + gy * dy + gz * dz) / norms if norms > _TINY else 0.0
            tx, ty, tz = sx + gx - px, sy + gy - py, sz + gz - pz  # g - p
            distance = math.sqrt(tx * tx + ty * ty + tz * tz)
            vnorm = speed * distance
            cos_v = (tx * vx + ty * vy + tz * vz) / vnorm if vnorm > _TINY else 0.0
            out.append(heading_weight * cos_d + velocity_weight * cos_v + c5 * distance / scale
                       + c6 * math.log(max(distance / sd_floor, _REMAINING_FLOOR))
                       + c7 * (sd - distance) / scale + c8 * abs(amplitude - sd / scale))
        return np.array(out)

    def features(self, goals: np.ndarray) -> np.ndarray:
        """(G, F) features in the order of :data:`CUE_FEATURES` (zeros before the first sample).
        Distances are divided by ``scale``, the mean start-to-goal distance, so the cues are free of
        the workspace's size and units (as the ``logistic_regression`` baseline's)."""
        goals = np.asarray(goals, dtype=float)
        G = len(goals)
        out = np.zeros((G, len(CUE_FEATURES)))
        if self.start is None:
            return out
        start_to_goal, start_distance, scale, start_floor = self._goal_terms(goals)
        px, py, pz = self.position
        vx, vy, vz = self.velocity
        sx, sy, sz = self.start
        dx, dy, dz = px - sx, py - sy, pz - sz
        moved = math.sqrt(dx * dx + dy * dy + dz * dz)
        norms = moved * start_distance
        cos_d = out[:, 0]
        np.divide(start_to_goal @ np.array((dx, dy, dz)), norms, out=cos_d, where=norms > _TINY)
        to_goal = goals - np.array((px, py, pz))
        distance = np.sqrt(np.einsum("gi,gi->g", to_goal, to_goal))
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        vnorm = speed * distance
        cos_v = out[:, 3]
        np.divide(to_goal @ np.array((vx, vy, vz)), vnorm, out=cos_v, where=vnorm > _TINY)
        relative_speed = speed / max(self.peak_speed, _TINY)
        amplitude = 2.0 * (self.peak_speed / scale) * self.peak_elapsed / 1.875
        out[:, 1] = cos_d * (self.path / scale)
        out[:, 2] = cos_d * self.elapsed
        out[:, 4] = cos_v * relative_speed
        out[:, 5] = distance / scale
        out[:, 6] = np.log(np.maximum(distance / start_floor, _REMAINING_FLOOR))
        out[:, 7] = (start_distance - distance) / scale
        out[:, 8] = np.abs(amplitude - start_distance / scale)
        return out
