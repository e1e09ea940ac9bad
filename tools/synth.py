"""`intentd synth`: synthetic reaches with hand and gaze that look like people, not like the model.

Nothing here samples the inverse-LQR model that intentd learns; the data come from the motor
control and eye movement literature, with per-subject habits, so a learner has something to
learn and a predictor cannot win by construction.

Hand (30 Hz tracker, positions in metres)

- Path: a minimum-jerk reach (Flash & Hogan 1985), ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``,
  from the rest position (scattered ~1.5 cm per trial) to an aim point (the goal scattered
  ~0.6 cm), plus smooth bumps ``b(tau) = 64 tau^3 (1 - tau)^3`` (zero velocity and acceleration at
  both ends): a lateral one in the horizontal plane (each subject's curvature habit, a signed
  fraction of the distance, with trial noise) and a lift over the table. The bump peaks at a
  per-subject warped time, so paths are not symmetric.
- Duration: Fitts-like, ``T = speed * (a + b log2(2 D / W)) * exp(N(0, 0.07^2))`` with per-subject
  a, b and speed factor (typical 0.6-1.4 s). ``--speed F`` multiplies every subject's factor (a
  population F times slower; 0.5 is twice as fast) and ``--speed-sd`` sets the spread of the
  per-subject factor in log space (default 0.12), for testing transfer to people unlike the training
  ones.
- Motor noise: signal-dependent (Harris & Wolpert 1998): a smooth velocity noise whose standard
  deviation is proportional to the planned speed, integrated into position; it also scatters
  the end point (total ~1-2 cm).
- Tracker: samples every 1/30 s with ~2 ms timing jitter, 2-3 % dropped samples, and 2-4 mm
  position jitter (a MediaPipe-like hand tracker after the affine camera-to-workspace map).
  An episode runs from movement onset (its first sample, at the rest position) to arrival
  (its last sample, the first one at or after the end of the reach).
- Times are on a per-subject recording clock (episodes a few seconds apart), as a recording
  would have them.

Gaze (120 Hz, 3D gaze points in the same frame)

- Fixations: first the task cue (the display), then, in some episodes (a per-subject tendency),
  a distractor goal, then a saccade to the target 100-300 ms before hand onset, held to the end.
  Saccades follow the main sequence (duration 21 ms + 2.2 ms per degree).
- Measurement: the direction from the eye has angular noise (white plus slow drift, about 0.5-1
  degree); depth comes from vergence, ``d = (IPD / 2) / tan(theta / 2)``, with per-sample vergence
  noise and a per-subject vergence bias. Some subjects (about 40 %) over-converge by ~0.55
  degree, which pulls a far target's gaze point onto the near target of the same bearing: the
  depth confusion of Mitra et al., section 4 (black and red looked at while the user meant
  yellow and green). ``--gaze-depth-noise M`` adds white depth noise of sd M metres per sample
  along the ray (binocular trackers' vergence depth jitters by centimetres).
- Blinks (Poisson, 0.2-0.4 per second, 100-150 ms) and rare single-sample losses are invalid
  samples, written as rows of NaN. Gaze starts slightly before hand onset (before the first
  saccade) and ends with the hand episode.

Scenes (workspace frame: x to the user's right, y away from the user, z up; metres)

``handover`` (Mitra et al., Fig. 1b): origin on the table plane straight below the user's
sternum; four bowls on the table, goal set ``handover``, on two bearings of +/-12 degrees, the
near pair at 95 cm and the far pair at 115 cm from the user; goal points 5 cm above the table
(where the hand releases the block):

| goal   | x       | y      | z    |
|--------|---------|--------|------|
| yellow | -0.2391 | 1.1249 | 0.05 |
| black  | -0.1975 | 0.9292 | 0.05 |
| red    |  0.1975 | 0.9292 | 0.05 |
| green  |  0.2391 | 1.1249 | 0.05 |

Rest (right hand on the table edge) (0.12, 0.45, 0.02); eyes (0, 0.10, 0.50); cue display (the
TV at 3.2 m) (0, 3.2, 0.6); bowl width for Fitts W = 0.12 m. Splits about 70/15/15 train/valid/
test by episode.

``pointing`` (Gaurav & Ziebart, section 4.1): origin at the standing person's sternum; ten balls
hanging five each side of the body, ids ``b01``..``b10`` (b01-b05 left, b06-b10 right); neutral
hand position (0.0, 0.30, -0.30); eyes (0, 0.05, 0.22); cue (the robot's display) (0, 1.5, 0.3);
ball W = 0.08 m. Goal set ``pointing`` (training positions) holds the train and valid episodes;
goal set ``pointing-test`` holds the same ids at new positions, used by the test episodes
(about 15 %), as in the seed's shuffled test setup. Both are listed in `POINTING_GOALS` and
`POINTING_TEST_GOALS`.

Subjects ``s01``..``sK`` are assigned round robin; goals come in shuffled blocks (each goal once
per block). Everything is drawn from one ``numpy.random.Generator(seed)``: a seed gives the same
dataset byte for byte.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.ndimage import gaussian_filter1d

from intentd.daemon.model.reach_shape import minimum_jerk_profile as minimum_jerk, reach_frame, smooth_bump
from intentd.protocol.dataset import Dataset, Episode, GoalSet, dataset_hash, write_dataset

SCENES = ("handover", "pointing")
HAND_RATE_HZ = 30.0
GAZE_RATE_HZ = 120.0
FINE_RATE_HZ = 500.0  # the simulated arm's clock, before the tracker samples it
IPD_M = 0.063  # interpupillary distance
# A reach's trial-to-trial spreads (standard deviations) around its person's habits; the
# generator's own posterior (`intentd.tools.generator_oracle`) reads the same values.
START_SD_M = 0.008  # rest position, each axis
AIM_SD_M = (0.006, 0.006, 0.004)  # aim point around the goal, x / y / z
DURATION_LOG_SD = 0.07  # log duration around Fitts' law
CURVATURE_TRIAL_SD = 0.015  # lateral bump, fraction of the distance
LIFT_TRIAL_SD_M = 0.01  # lift over the table
MOTOR_NOISE_SMOOTH_S = 0.03  # Gaussian smoothing of the velocity noise (its sigma, seconds)
SPEED_SD = 0.12  # default spread of a person's speed factor, in log space
# The population a person's hand habits are drawn from (`_subjects`): uniform ranges, and the
# curvature's magnitude a normal (mean, sd) with its share of positive signs.
HABITS = {
    "fitts_a": (0.25, 0.40), "fitts_b": (0.12, 0.18), "bump_warp": (0.8, 1.25),
    "curvature": (0.06, 0.025), "curvature_positive": 0.7,
    "motor_noise": (0.02, 0.035), "track_jitter": (0.002, 0.004),
}


def _on_bearing(distance: float, degrees: float, z: float) -> tuple[float, float, float]:
    angle = math.radians(degrees)
    return (round(distance * math.sin(angle), 4), round(distance * math.cos(angle), 4), z)


HANDOVER_GOALS: dict[str, tuple[float, float, float]] = {
    "yellow": _on_bearing(1.15, -12.0, 0.05),
    "black": _on_bearing(0.95, -12.0, 0.05),
    "red": _on_bearing(0.95, 12.0, 0.05),
    "green": _on_bearing(1.15, 12.0, 0.05),
}

POINTING_GOALS: dict[str, tuple[float, float, float]] = {
    "b01": (-0.55, 0.30, 0.25), "b02": (-0.60, 0.35, 0.00), "b03": (-0.50, 0.45, -0.20),
    "b04": (-0.35, 0.50, 0.15), "b05": (-0.40, 0.55, -0.05),
    "b06": (0.55, 0.30, 0.25), "b07": (0.60, 0.35, 0.00), "b08": (0.50, 0.45, -0.20),
    "b09": (0.35, 0.50, 0.15), "b10": (0.40, 0.55, -0.05),
}
# The test phase: the same balls hung at new positions (still five each side).
POINTING_TEST_GOALS: dict[str, tuple[float, float, float]] = {
    "b01": (-0.45, 0.35, 0.30), "b02": (-0.65, 0.25, 0.10), "b03": (-0.55, 0.50, -0.10),
    "b04": (-0.30, 0.55, 0.05), "b05": (-0.45, 0.40, -0.25),
    "b06": (0.50, 0.40, 0.30), "b07": (0.65, 0.30, 0.05), "b08": (0.40, 0.50, -0.25),
    "b09": (0.30, 0.55, 0.20), "b10": (0.55, 0.50, -0.05),
}


@dataclass(frozen=True)
class Scene:
    name: str
    goal_sets: dict[str, dict[str, tuple[float, float, float]]]  # first: train/valid, last: test
    rest: tuple[float, float, float]
    eye: tuple[float, float, float]
    cue: tuple[float, float, float]
    target_width: float  # Fitts W, metres
    lift: tuple[float, float]  # range of the per-subject lift of the path (metres, along +z)


SCENE_DEFINITIONS: dict[str, Scene] = {
    "handover": Scene("handover", {"handover": HANDOVER_GOALS}, rest=(0.12, 0.45, 0.02),
                      eye=(0.0, 0.10, 0.50), cue=(0.0, 3.2, 0.6), target_width=0.12, lift=(0.03, 0.09)),
    "pointing": Scene("pointing", {"pointing": POINTING_GOALS, "pointing-test": POINTING_TEST_GOALS},
                      rest=(0.0, 0.30, -0.30), eye=(0.0, 0.05, 0.22), cue=(0.0, 1.5, 0.3),
                      target_width=0.08, lift=(0.0, 0.05)),
}


@dataclass(frozen=True)
class Subject:
    """One simulated person's habits (drawn once per subject)."""

    name: str
    fitts_a: float  # s
    fitts_b: float  # s per bit
    speed: float  # duration factor (> 1 is slower)
    curvature: float  # lateral bump amplitude as a signed fraction of the reach distance
    lift: float  # m
    bump_warp: float  # exponent on tau: < 1 peaks late, > 1 peaks early
    motor_noise: float  # velocity noise sd per unit speed (Harris & Wolpert)
    track_jitter: float  # m, tracker position noise sd
    drop_rate: float  # fraction of tracker samples lost
    saccade_lead: float  # s, mean saccade-to-target lead before hand onset
    distractor_rate: float  # fraction of episodes that look at a distractor first
    vergence_bias: float  # rad, > 0 over-converges (gaze points too near)
    gaze_noise: float  # rad, angular noise sd
    blink_rate: float  # per second
    eye: np.ndarray  # (3,) eye position


def _subjects(rng: np.random.Generator, count: int, scene: Scene, speed: float = 1.0,
              speed_sd: float = SPEED_SD) -> list[Subject]:
    subjects = []
    for k in range(count):
        confused = rng.random() < 0.4  # Mitra section 4: far targets read as near ones
        sign = 1.0 if rng.random() < HABITS["curvature_positive"] else -1.0
        subjects.append(Subject(
            name=f"s{k + 1:02d}",
            fitts_a=rng.uniform(*HABITS["fitts_a"]),
            fitts_b=rng.uniform(*HABITS["fitts_b"]),
            speed=speed * float(np.exp(rng.normal(0.0, speed_sd))),
            curvature=sign * abs(rng.normal(*HABITS["curvature"])),
            lift=rng.uniform(*scene.lift),
            bump_warp=rng.uniform(*HABITS["bump_warp"]),
            motor_noise=rng.uniform(*HABITS["motor_noise"]),
            track_jitter=rng.uniform(*HABITS["track_jitter"]),
            drop_rate=rng.uniform(0.02, 0.03),
            saccade_lead=rng.uniform(0.15, 0.25),
            distractor_rate=rng.uniform(0.1, 0.4),
            vergence_bias=math.radians(rng.normal(0.55, 0.08) if confused else rng.normal(0.0, 0.1)),
            gaze_noise=math.radians(rng.uniform(0.4, 0.8)),
            blink_rate=rng.uniform(0.2, 0.4),
            eye=np.asarray(scene.eye) + rng.normal(0.0, [0.02, 0.02, 0.03]),
        ))
    return subjects


def population(scene: str, subjects: int, seed: int, speed: float = 1.0, speed_sd: float = SPEED_SD) -> list[Subject]:
    """The people of ``synthesise(scene, episodes, subjects, seed, speed=speed, speed_sd=speed_sd)``
    for any ``episodes``: its generator's first draws, so a seed names its people too."""
    return _subjects(np.random.default_rng(seed), subjects, SCENE_DEFINITIONS[scene], speed, speed_sd)


# --------------------------------------------------------------------------------------
# Hand


def _smooth_unit_noise(rng: np.random.Generator, n: int, sigma_samples: float, dims: int = 3) -> np.ndarray:
    """Gaussian-smoothed white noise rescaled to unit standard deviation, shape (n, dims)."""
    white = rng.standard_normal((n, dims))
    smooth = gaussian_filter1d(white, sigma_samples, axis=0, mode="nearest")
    return smooth * math.sqrt(2.0 * math.sqrt(math.pi) * sigma_samples)  # 1 / sqrt(sum k^2)


def _duration(rng: np.random.Generator, subject: Subject, distance: float, width: float,
              population_speed: float = 1.0) -> float:
    index_of_difficulty = math.log2(max(2.0 * distance / width, 1.0))  # Fitts, bits
    nominal = subject.speed * (subject.fitts_a + subject.fitts_b * index_of_difficulty)
    # the plausible range moves with the population's speed factor
    return float(np.clip(nominal * math.exp(rng.normal(0.0, DURATION_LOG_SD)), 0.45 * population_speed, 1.9 * population_speed))


def _reach_path(rng: np.random.Generator, subject: Subject, start: np.ndarray, aim: np.ndarray,
                duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Times (n,) from 0 to `duration` on the fine clock and hand positions (n, 3)."""
    n = int(math.ceil(duration * FINE_RATE_HZ)) + 1
    t = np.linspace(0.0, duration, n)
    tau = t / duration
    chord, distance, lateral = reach_frame(start, aim)
    bump = smooth_bump(tau ** subject.bump_warp)
    curvature = subject.curvature + rng.normal(0.0, CURVATURE_TRIAL_SD)
    lift = max(0.0, subject.lift + rng.normal(0.0, LIFT_TRIAL_SD_M))
    path = (start + np.outer(minimum_jerk(tau), chord)
            + np.outer(bump, curvature * distance * lateral + [0.0, 0.0, lift]))
    # Signal-dependent noise: velocity noise sd proportional to the planned speed, integrated.
    speed = np.linalg.norm(np.gradient(path, t, axis=0), axis=1)
    velocity_noise = subject.motor_noise * speed[:, None] * _smooth_unit_noise(rng, n, MOTOR_NOISE_SMOOTH_S * FINE_RATE_HZ)
    path = path + np.cumsum(velocity_noise, axis=0) / FINE_RATE_HZ
    return t, path


def _track_hand(rng: np.random.Generator, subject: Subject, t_fine: np.ndarray, path: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The 30 Hz tracker: jittered capture times from onset to the first at/after arrival."""
    duration = float(t_fine[-1])
    period = 1.0 / HAND_RATE_HZ
    count = int(math.ceil(duration / period)) + 2
    capture = np.arange(count) * period + np.clip(rng.normal(0.0, 0.002, count), -0.008, 0.008)
    capture[0] = 0.0  # the episode starts with the sample at movement onset
    last = int(np.argmax(capture >= duration))  # arrival: the first sample at or after the end
    capture = capture[: last + 1]
    keep = rng.random(len(capture)) >= subject.drop_rate
    keep[0] = keep[-1] = True
    capture = capture[keep]
    clamped = np.minimum(capture, duration)  # after arrival the hand rests at the end point
    hand = np.column_stack([np.interp(clamped, t_fine, path[:, k]) for k in range(3)])
    hand += rng.normal(0.0, subject.track_jitter, hand.shape)
    return capture, hand


# --------------------------------------------------------------------------------------
# Gaze


def _gaze(rng: np.random.Generator, subject: Subject, scene: Scene, target: np.ndarray,
          distractors: np.ndarray, end: float, depth_noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Gaze times (relative to hand onset) and 3D gaze points, NaN rows for invalid samples."""
    eye = subject.eye
    lead = float(np.clip(rng.normal(subject.saccade_lead, 0.04), 0.10, 0.30))
    fixations = [np.asarray(scene.cue, dtype=float)]
    onsets = []
    if len(distractors) and rng.random() < subject.distractor_rate:
        fixations.append(distractors[rng.integers(len(distractors))])
        onsets.append(-lead - rng.uniform(0.15, 0.35))
    fixations.append(target)
    onsets.append(-lead)
    start = onsets[0] - rng.uniform(0.08, 0.20)

    period = 1.0 / GAZE_RATE_HZ
    count = int(math.floor((end - start) / period)) + 1
    t = start + np.arange(count) * period + rng.normal(0.0, 0.0003, count)
    t[0] = start
    t = t[t <= end]

    # Intended fixation point at each sample, with main-sequence saccades between fixations.
    points = np.asarray(fixations)
    segment = np.searchsorted(np.asarray(onsets), t, side="right")  # index into fixations
    intended = points[segment].copy()
    for k, onset in enumerate(onsets):
        before, after = points[k], points[k + 1]
        u, v = before - eye, after - eye
        amplitude = math.degrees(math.acos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1)))
        duration = 0.021 + 0.0022 * amplitude
        moving = (t >= onset) & (t < onset + duration)
        s = minimum_jerk((t[moving] - onset) / duration)
        intended[moving] = before + np.outer(s, after - before)

    # Measurement: direction noise (white + slow drift), depth from noisy, biased vergence.
    ray = intended - eye
    depth = np.linalg.norm(ray, axis=1)
    direction = ray / depth[:, None]
    n = len(t)
    drift = _smooth_unit_noise(rng, n, 0.15 * GAZE_RATE_HZ) * 0.7
    direction = direction + subject.gaze_noise * (rng.standard_normal((n, 3)) * 0.7 + drift)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    vergence = 2.0 * np.arctan(0.5 * IPD_M / depth)
    vergence = vergence + subject.vergence_bias + math.radians(0.12) * _smooth_unit_noise(rng, n, 0.05 * GAZE_RATE_HZ, 1)[:, 0]
    vergence = np.maximum(vergence, math.radians(0.3))  # never parallel or diverging
    measured_depth = 0.5 * IPD_M / np.tan(0.5 * vergence)
    if depth_noise > 0:
        measured_depth = np.maximum(measured_depth + depth_noise * rng.standard_normal(n), 0.05)
    gaze = eye + direction * measured_depth[:, None]

    # Blinks and single-sample losses are invalid samples.
    invalid = rng.random(n) < 0.005
    span = t[-1] - t[0]
    for _ in range(rng.poisson(subject.blink_rate * span)):
        blink_start = t[0] + rng.uniform(0.0, span)
        invalid |= (t >= blink_start) & (t < blink_start + rng.uniform(0.10, 0.15))
    gaze[invalid] = np.nan
    return t, gaze


# --------------------------------------------------------------------------------------
# Dataset


def _splits(rng: np.random.Generator, count: int) -> np.ndarray:
    """About 70/15/15 train/valid/test, by episode, in a random order."""
    n_valid = int(round(0.15 * count))
    n_test = int(round(0.15 * count))
    labels = np.array(["train"] * (count - n_valid - n_test) + ["valid"] * n_valid + ["test"] * n_test)
    return labels[rng.permutation(count)]


def synthesise(scene: str, episodes: int, subjects: int, seed: int,
               progress: Callable[[int, int], None] | None = None, *, speed: float = 1.0,
               speed_sd: float = SPEED_SD, gaze_depth_noise: float = 0.0) -> Dataset:
    """A synthetic v1 dataset of `episodes` reaches by `subjects` people in `scene`.

    ``progress(done, total)`` is called every 100 episodes and at the end when given. ``speed``,
    ``speed_sd`` and ``gaze_depth_noise`` as in the module docstring; at their defaults a seed gives
    the same dataset as before they existed.
    """
    if not (speed > 0 and math.isfinite(speed) and speed_sd >= 0 and gaze_depth_noise >= 0):
        raise ValueError(f"need speed > 0, speed_sd >= 0 and gaze_depth_noise >= 0 "
                         f"(got {speed}, {speed_sd}, {gaze_depth_noise})")
    if scene not in SCENE_DEFINITIONS:
        raise ValueError(f"unknown scene {scene!r} (expected one of {', '.join(SCENES)})")
    if episodes < 1 or subjects < 1:
        raise ValueError(f"need at least one episode and one subject (got {episodes} and {subjects})")
    definition = SCENE_DEFINITIONS[scene]
    rng = np.random.default_rng(seed)
    goal_sets = {
        name: GoalSet(name, tuple(goals), np.array(list(goals.values()), dtype=np.float64))
        for name, goals in definition.goal_sets.items()
    }
    train_set, test_set = list(goal_sets)[0], list(goal_sets)[-1]
    people = _subjects(rng, subjects, definition, speed, speed_sd)
    splits = _splits(rng, episodes)
    n_goals = len(goal_sets[train_set].ids)
    blocks = int(math.ceil(episodes / n_goals))
    goal_order = np.concatenate([rng.permutation(n_goals) for _ in range(blocks)])[:episodes]
    clock = rng.uniform(1.0, 3.0, subjects)  # each subject's recording clock
    rest = np.asarray(definition.rest, dtype=float)
    width = len(str(episodes))

    out: list[Episode] = []
    for i in range(episodes):
        person = people[i % subjects]
        split = str(splits[i])
        goal_set = goal_sets[test_set if split == "test" else train_set]
        g = int(goal_order[i])
        target = goal_set.positions[g]
        start = rest + rng.normal(0.0, START_SD_M, 3)
        aim = target + rng.normal(0.0, AIM_SD_M)
        duration = _duration(rng, person, float(np.linalg.norm(aim - start)), definition.target_width, speed)
        t_fine, path = _reach_path(rng, person, start, aim, duration)
        t_hand, hand = _track_hand(rng, person, t_fine, path)
        others = np.delete(goal_set.positions, g, axis=0)
        t_gaze, gaze = _gaze(rng, person, definition, target, others, float(t_hand[-1]), gaze_depth_noise)
        onset = clock[i % subjects]
        clock[i % subjects] = onset + t_hand[-1] + rng.uniform(2.5, 5.0)
        out.append(Episode(
            episode=f"e{i + 1:0{width}d}", goal_set=goal_set.name, goal=goal_set.ids[g],
            t=onset + t_hand, hand=hand, subject=person.name, split=split,
            gaze_t=onset + t_gaze, gaze=gaze,
        ))
        if progress is not None and ((i + 1) % 100 == 0 or i + 1 == episodes):
            progress(i + 1, episodes)
    return Dataset(
        name=f"synthetic {scene}",
        goal_sets=goal_sets,
        episodes=out,
        description=(f"Synthetic {scene} reaches: minimum-jerk paths with curvature habits and "
                     f"signal-dependent noise, 30 Hz hand tracker, 120 Hz vergence-based 3D gaze."),
        source=f"intentd synth --scene {scene} --episodes {episodes} --subjects {subjects} --seed {seed}"
               + (f" --speed {speed:g}" if speed != 1.0 else "") + (f" --speed-sd {speed_sd:g}" if speed_sd != SPEED_SD else "")
               + (f" --gaze-depth-noise {gaze_depth_noise:g}" if gaze_depth_noise else ""),
        extra={"synth": {"scene": scene, "episodes": episodes, "subjects": subjects, "seed": seed,
                         "speed": speed, "speed_sd": speed_sd, "gaze_depth_noise": gaze_depth_noise,
                         "rest": list(definition.rest), "eye": list(definition.eye),
                         "cue": list(definition.cue)}},
    )


# --------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", choices=SCENES, default="handover",
                        help="handover: Mitra's four bowls; pointing: Gaurav's ten balls with moved test goals")
    parser.add_argument("--episodes", type=int, default=200, help="number of reaches (default 200)")
    parser.add_argument("--subjects", type=int, default=10, help="number of simulated people (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed: the same seed gives the same files")
    parser.add_argument("--out", type=Path, required=True, help="dataset directory to write (created)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="population duration factor: 2 = everyone twice as slow, 0.5 = twice as fast (default 1)")
    parser.add_argument("--speed-sd", type=float, default=0.12,
                        help="spread of the per-subject speed factor, sd of its log (default 0.12)")
    parser.add_argument("--gaze-depth-noise", type=float, default=0.0, metavar="M",
                        help="white depth noise of the 3D gaze point along the eye ray, sd in metres per sample (default 0)")


def run(args: argparse.Namespace) -> int:
    def report(done: int, total: int) -> None:
        print(f"\rsynth: {done}/{total} episodes", end="" if done < total else "\n", file=sys.stderr, flush=True)

    try:
        dataset = synthesise(args.scene, args.episodes, args.subjects, args.seed,
                             progress=report if args.episodes >= 500 else None, speed=args.speed,
                             speed_sd=args.speed_sd, gaze_depth_noise=args.gaze_depth_noise)
    except ValueError as error:
        print(f"intentd synth: {error}", file=sys.stderr)
        return 2
    write_dataset(dataset, args.out)
    hand = sum(len(e.t) for e in dataset.episodes)
    gaze = sum(len(e.gaze_t) for e in dataset.episodes if e.gaze_t is not None)
    print(f"wrote {args.out}: {len(dataset.episodes)} episodes, {hand} hand and {gaze} gaze samples, "
          f"sha256 {dataset_hash(dataset)}")
    return 0
