"""Online adaptation to each person: their time scale, learnt from the reaches they complete.

A model trained on some people carries their timing: the horizon hypotheses and the policy's gains
expect the training people's speed, so a person twice as fast looks, mid-reach, as if bound for a
farther goal on the same bearing. Measured on synthetic people twice as fast as anyone in training,
replaying their reaches on a clock slowed by their true factor restores end-of-reach accuracy from
58% to 100% (README, "A default model that transfers"). This module learns that factor per person:

- After each completed reach, the ratio of its duration to the one the model expects for a reach to
  the goal the hand stopped at, ``r_i = log(D_i / D_hat_i)``, clipped to ``+-log(max_factor)``
  (one odd reach cannot move the scale by more than that share).
- The person's log time scale is the shrunk mean ``log s = sum_i r_i / (n + n_0)``: ``n_0``
  pseudo-reaches at the training scale (a normal prior on ``log s`` with the per-reach noise as
  unit, so the first reach moves it part of the way), bounded to ``+-log(max_factor)``.
- Serving: the person's sample times are read on their own clock,
  ``t' = t_0 + (t - t_0) / s`` from the reach's first sample ``t_0``, before resampling onto the
  model grid, so their reach looks like a training person's to every later step.

The same reaches teach the person's **end-point offset** (``Evidence.goal_spread``: where their
hand stops beside a goal's registered position). Each completed reach's squared offset from the goal
it stopped at, ``q_i = ||p_end - g||^2`` (below ``stop_radius_m^2`` by construction), joins a shrunk
mean per axis, ``m = (n_0 m_train + sum_i q_i / 3) / (n_0 + n)``, with ``m_train`` the training
people's own (the model's ``training.end_offset``); the person's offset beyond theirs widens the
served spread, ``sigma^2 = sigma_model^2 + max(0, m - m_train)``. A person who ends where the
training people did keeps the model's spread exactly.

Where a person stops differs by goal (their grasp of each object: on Intent_Traj actor B's mean
stopping points lie 2.4-5.5 cm from the six goals, each in its own direction), so the same
reaches also learn a **per-goal offset**: ``delta_g = sum_{i at g} (p_end,i - g) / (n_0 + n_g)``,
the mean of the reaches that stopped at goal ``g`` (or were labelled with it) shrunk towards zero,
each reach's vector clipped to ``stop_radius_m``; the person's posterior reads goal ``g`` at
``g + delta_g`` (``GoalPosterior.set_goal_offsets``), keyed by goal set and goal id.

``s = 1`` (no reach yet, or after ``reset``) is the model as trained, exactly. Pure computation:
the daemon keeps one ``TimeScale`` per subject and the offline prequential evaluation runs the
same code.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class AdaptationSettings:
    """Bounds of a person's adaptation (module docstring)."""

    prior_reaches: float = 1.0  # n_0: pseudo-reaches at the training time scale
    max_factor: float = 3.0  # bound on the time scale and on each reach's ratio, both ways
    stop_radius_m: float = 0.15  # a reach teaches only when it stops within this of a goal

    def __post_init__(self):
        if not (math.isfinite(self.prior_reaches) and self.prior_reaches > 0):
            raise ValueError(f"prior_reaches must be > 0, got {self.prior_reaches!r}")
        if not (math.isfinite(self.max_factor) and self.max_factor > 1):
            raise ValueError(f"max_factor must be > 1, got {self.max_factor!r}")
        if not (math.isfinite(self.stop_radius_m) and self.stop_radius_m > 0):
            raise ValueError(f"stop_radius_m must be > 0, got {self.stop_radius_m!r}")


@dataclass
class TimeScale:
    """One person's time scale ``s`` (> 1: slower than the training people)."""

    settings: AdaptationSettings = AdaptationSettings()
    log_ratio_sum: float = 0.0
    reaches: int = 0
    # per goal ("goal set/goal id"): the reaches' offset vectors summed (m, x3), their squared
    # lengths summed (m^2) and their count; the spread's totals are sums over the goals
    goal_offsets: dict = field(default_factory=dict)

    @property
    def factor(self) -> float:
        bound = math.log(self.settings.max_factor)
        log_s = self.log_ratio_sum / (self.reaches + self.settings.prior_reaches)
        return math.exp(min(max(log_s, -bound), bound))

    def lesson(self, duration_s: float, expected_s: float) -> float | None:
        """What one completed reach teaches, ``r = clip(log(D / D_hat), +-log(max_factor))``; None
        when either time is not a positive finite number."""
        if not (math.isfinite(duration_s) and math.isfinite(expected_s) and duration_s > 0 and expected_s > 0):
            return None
        bound = math.log(self.settings.max_factor)
        return min(max(math.log(duration_s / expected_s), -bound), bound)

    def learn(self, duration_s: float, expected_s: float) -> bool:
        """Teach one completed reach (its duration and the model's expected one); False (and
        nothing learnt) when either is not a positive finite number."""
        r = self.lesson(duration_s, expected_s)
        if r is None:
            return False
        self.add(r)
        return True

    def add(self, r: float) -> None:
        """One reach's lesson ``r`` (from :meth:`lesson`) joins the mean."""
        self.log_ratio_sum += r
        self.reaches += 1

    def revise(self, old: float | None, new: float) -> None:
        """A reach's lesson corrected (a label named another goal than the one it stopped at):
        ``old`` (None: the reach had taught nothing) is replaced by ``new``."""
        if old is None:
            self.add(new)
        else:
            self.log_ratio_sum += new - old

    def offset_lesson(self, goal_set: str, goal_ids, goal_positions, end,
                      goal: int | None = None) -> tuple[str, tuple[float, float, float]] | None:
        """What one completed reach teaches of where the person stops: ``(key, p_end - g)`` for
        ``goal`` (a label), else for the goal the hand stopped at, the vector clipped to
        ``stop_radius_m`` (one reach, bounded); None when it stopped near no goal."""
        k = stopped_at(goal_positions, end, self.settings.stop_radius_m) if goal is None else int(goal)
        if k is None:
            return None
        v = np.asarray(end, dtype=float) - np.asarray(goal_positions, dtype=float)[k]
        norm = float(np.linalg.norm(v))
        if not math.isfinite(norm):
            return None
        if norm > self.settings.stop_radius_m:
            v = v * (self.settings.stop_radius_m / norm)
        return f"{goal_set}/{goal_ids[k]}", tuple(float(x) for x in v)

    def add_offset(self, lesson: tuple[str, tuple[float, float, float]], sign: int = 1) -> None:
        """One reach's :meth:`offset_lesson` joins its goal's sums (``sign=-1`` takes it back)."""
        key, v = lesson
        entry = self.goal_offsets.setdefault(key, [0.0, 0.0, 0.0, 0.0, 0])
        for i in range(3):
            entry[i] += sign * v[i]
        entry[3] += sign * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        entry[4] += sign
        if entry[4] == 0:
            del self.goal_offsets[key]

    def revise_offset(self, old, new) -> None:
        """A reach's lesson corrected by a label: ``old`` (None: it taught none) taken back, ``new``
        added."""
        if old is not None:
            self.add_offset(old, sign=-1)
        self.add_offset(new)

    def goal_offsets_for(self, goal_set: str, goal_ids) -> np.ndarray | None:
        """``delta_g`` per goal of the set (G, 3), shrunk means (module docstring); None while
        no reach of the set has taught one (the goals as registered, exactly)."""
        n0 = self.settings.prior_reaches
        rows = [self.goal_offsets.get(f"{goal_set}/{g}") for g in goal_ids]
        if not any(rows):
            return None
        return np.array([[0.0, 0.0, 0.0] if r is None else [x / (n0 + r[4]) for x in r[:3]] for r in rows])

    def goal_spread(self, model_spread: float, training_ms: float) -> float:
        """The person's served goal spread (m): ``sqrt(sigma_model^2 + max(0, m - m_train))`` with
        ``m = (n_0 m_train + sum q / 3) / (n_0 + n)`` (module docstring)."""
        n0 = self.settings.prior_reaches
        sq = sum(e[3] for e in self.goal_offsets.values())
        n = sum(e[4] for e in self.goal_offsets.values())
        m = (n0 * training_ms + sq / 3.0) / (n0 + n)
        return math.sqrt(model_spread ** 2 + max(0.0, m - training_ms))

    def reset(self) -> None:
        """Back to the model as trained (a new person, or an operator's reset)."""
        self.log_ratio_sum = 0.0
        self.reaches = 0
        self.goal_offsets = {}

    def warp(self, t: np.ndarray | float, t0: float) -> np.ndarray | float:
        """Times on the person's own clock: ``t0 + (t - t0) / s``."""
        s = self.factor
        return t if s == 1.0 else t0 + (t - t0) / s

    def to_dict(self) -> dict:
        return {"log_ratio_sum": self.log_ratio_sum, "reaches": self.reaches,
                "goal_offsets": {k: list(v) for k, v in self.goal_offsets.items()}}

    @classmethod
    def from_dict(cls, d: dict, settings: AdaptationSettings = AdaptationSettings()) -> "TimeScale":
        """From a persisted state; ValueError when it is not one (a corrupt file)."""
        if not isinstance(d, dict):
            raise ValueError("adaptation state must be an object")
        total, reaches = d.get("log_ratio_sum"), d.get("reaches")
        if isinstance(total, bool) or not isinstance(total, (int, float)) or not math.isfinite(total):
            raise ValueError(f"log_ratio_sum must be a finite number, got {total!r}")
        if isinstance(reaches, bool) or not isinstance(reaches, int) or reaches < 0:
            raise ValueError(f"reaches must be a non-negative integer, got {reaches!r}")
        if abs(total) > reaches * math.log(settings.max_factor) + 1e-9:
            raise ValueError("log_ratio_sum exceeds what that many bounded reaches can add")
        # a state written before the offsets were learnt has none
        offsets = d.get("goal_offsets", {})
        if not isinstance(offsets, dict):
            raise ValueError("goal_offsets must be an object")
        clean, r = {}, settings.stop_radius_m
        for key, e in offsets.items():
            if (not isinstance(key, str) or not isinstance(e, list) or len(e) != 5
                    or isinstance(e[4], bool) or not isinstance(e[4], int) or e[4] < 1
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                           for x in e[:4])):
                raise ValueError(f"goal_offsets[{key!r}] must be [x, y, z, squared sum >= 0, count >= 1]")
            if not 0.0 <= e[3] <= e[4] * r * r + 1e-12 or math.sqrt(sum(x * x for x in e[:3])) > e[4] * r + 1e-9:
                raise ValueError(f"goal_offsets[{key!r}] exceeds what that many bounded reaches can add")
            clean[key] = [float(x) for x in e[:4]] + [int(e[4])]
        return cls(settings, float(total), reaches, clean)


def teach_reach(scale: TimeScale, model, t0: float, t1: float, start, end, goal_positions,
                goal_set: str | None = None, goal_ids=None) -> bool:
    """What one completed reach teaches, live (the daemon at reach end) and offline (the prequential
    replay) alike: its duration ``t1 - t0`` against ``model.expected_duration(start, goal)`` for the
    goal the hand stopped at (``stopped_at``), and (given ``goal_set`` and ``goal_ids``) its
    end-point offset from that goal; nothing when it stopped near no goal."""
    r = reach_lesson(scale, model, t0, t1, start, end, goal_positions)
    if r is None:
        return False
    scale.add(r)
    if goal_set is not None:  # the runtime's order: the time, then where the hand stopped
        lesson = scale.offset_lesson(goal_set, goal_ids, goal_positions, end)
        if lesson is not None:
            scale.add_offset(lesson)
    return True


def reach_lesson(scale: TimeScale, model, t0: float, t1: float, start, end, goal_positions,
                 goal: int | None = None) -> float | None:
    """The lesson of one completed reach (``TimeScale.lesson``) for ``goal`` (an index of
    ``goal_positions``: a label), else for the goal the hand stopped at; None when it teaches
    nothing (no goal near the stop, or no duration)."""
    k = stopped_at(goal_positions, end, scale.settings.stop_radius_m) if goal is None else int(goal)
    if k is None:
        return None
    return scale.lesson(float(t1) - float(t0), model.expected_duration(np.asarray(start, dtype=float), goal_positions[k]))


def stopped_at(goals: np.ndarray, position: np.ndarray, radius_m: float) -> int | None:
    """Index of the goal nearest ``position`` if within ``radius_m``, else None (no lesson)."""
    d = np.linalg.norm(np.asarray(goals, dtype=float) - np.asarray(position, dtype=float), axis=1)
    k = int(np.argmin(d))
    return k if d[k] <= radius_m else None
