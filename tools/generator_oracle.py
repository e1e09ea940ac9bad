"""The synthetic generator's own posterior over goals: the ceiling of any predictor on its data.

`intentd synth` draws each reach from a known model (its module docstring): a person's habits,
then a trial's draws around them, then motor and tracker noise. On its data the most accurate
and best calibrated predictor there can be is the Bayes posterior of that model itself. This
module computes it, for the hand alone, at three levels of knowledge (:class:`GeneratorOracle`):

- each person's habits known (the ``synth`` block of the dataset names the seed, and the seed
  names the people): the ceiling of a predictor trained on unlimited reaches of the people it is
  tested on, as an episode split is (Mitra et al.'s scene with their own participants);
- a new person: their habits marginalised over the generator's population, each reach on its
  own; the ceiling on people no training saw;
- a new person of unknown tempo: their speed factor also spread from ``tempo_factor`` times
  faster to as many times slower; the ceiling of a model that must serve all of them.

The model of one reach is ``intentd.daemon.model.reach_shape``'s (its docstring has the equation)
with the generator's values: the start at the scene's rest scattered by ``START_SD_M``, the aim
around the goal by ``AIM_SD_M``, up the scene's z, the motor noise smoothed over
``MOTOR_NOISE_SMOOTH_S``, and per node the person's habits (`tools.synth`, ``_reach_path`` and
``_track_hand``): the bump warp, the curvature around the person's habit with
``CURVATURE_TRIAL_SD``, the lift with ``LIFT_TRIAL_SD_M``, the motor gain, the jitter; the
duration ``T = T_person(D) exp(eps)``, ``eps ~ N(0, DURATION_LOG_SD^2)``, integrated on
``DURATION_NODES`` equally spaced nodes over +-4 standard deviations (trapezoid weights).

Every prefix of a reach is scored at once by the reach model's per-axis Cholesky factors. Then,
for each sample ``i``, ``log p(x_0:i | g) = logsumexp_nodes(log w_j + log N(x_0:i; m_gj,
Sigma_gj))`` and the posterior is the normalised product with the prior (uniform: the generator
deals goals in shuffled blocks), in log space throughout.

What is approximate can only make this posterior a worse predictor than the exact one, so each
figure it scores is a level some predictor reaches, and the true ceiling is at least as high: the
chord's direction and length at their nominal values (the start and aim move them by about 2%),
the lift's floor at zero and the duration's clip ignored, the motor noise's speed read from the
mean path and its smoothing on a 100 Hz grid; for a new person, the lift, the motor gain and the
jitter at their population moments and the curvature's magnitude a normal (its fold at zero, a
1% tail, ignored). A known end (``Episode.ended``) is not used. The test
``tests/test_generator_oracle.py`` checks the model's mean and covariance against reaches drawn by
the generator itself.
"""
from __future__ import annotations

import math

import numpy as np

from intentd.daemon.model import reach_shape
from intentd.daemon.model.reach_shape import HabitNodes, TrialSpreads
from intentd.protocol.dataset import Dataset, Episode, GoalSet
from intentd.tools import synth
from intentd.tools.baselines import fuse_prior

#: Nodes of the duration's log-normal factor, equally spaced over +-4 standard deviations.
DURATION_NODES = 81
#: Spacing of the new person's log-duration nodes (a tenth of the trial's own spread).
POPULATION_LOG_DURATION_STEP = 0.007
POPULATION_WARP_NODES = 5
#: Draws of a new person's pace (Fitts' a and b, the speed factor, the tempo) behind the density
#: of their log duration; the density's mean is within about 0.003 of the generator's.
POPULATION_DRAWS = 40000
# The generator's aim spread is the same along x and y, so it is isotropic across z (the up).
assert synth.AIM_SD_M[0] == synth.AIM_SD_M[1]
_SPREADS = TrialSpreads(synth.START_SD_M, synth.AIM_SD_M[0], synth.AIM_SD_M[2], synth.MOTOR_NOISE_SMOOTH_S)


class GeneratorOracle:
    """The posterior of `intentd synth`'s hand model (module docstring).

    ``knows="person"``: each person's habits are known, the trial's draws marginalised.
    ``knows="population"``: the person is new, so their habits are marginalised too, over the
    generator's population (``_subjects``), each reach on its own; with ``tempo_factor`` f > 1
    the population's pace is not known either: the person's speed factor is also spread
    log-uniformly over f times faster to f times slower (the ceiling of a model that must serve
    people of any such tempo without knowing theirs).

    ``fit(episodes, dataset)`` reads the dataset's ``synth`` block (scene, seed, people, speed)
    and rebuilds the people; it learns nothing from the episodes. ``predict_proba`` takes any
    episode of those people, on any goal set of the scene."""

    kind = "generator_oracle"

    def __init__(self, knows: str = "person", duration_nodes: int = DURATION_NODES, tempo_factor: float = 1.0):
        if knows not in ("person", "population"):
            raise ValueError(f"knows must be 'person' or 'population', got {knows!r}")
        if not (math.isfinite(tempo_factor) and tempo_factor >= 1.0) or (tempo_factor > 1.0 and knows != "population"):
            raise ValueError(f"tempo_factor must be >= 1, and above 1 only for a new person, got {tempo_factor!r}")
        self.knows = knows
        self.duration_nodes = duration_nodes
        self.tempo_factor = tempo_factor

    def fit(self, episodes: list[Episode], dataset: Dataset):
        block = dataset.extra.get("synth")
        if (not isinstance(block, dict) or block.get("scene") not in synth.SCENE_DEFINITIONS
                or not all(isinstance(block.get(k), int) and block[k] >= 0 for k in ("subjects", "seed"))):
            raise ValueError("the generator's posterior needs a dataset written by `intentd synth` "
                             "(its dataset.json's synth block names the scene, seed and people)")
        self.generator_ = _generator_key(block)
        scene, subjects, seed, self.population_speed_, self.speed_sd_ = self.generator_
        self.scene_ = synth.SCENE_DEFINITIONS[scene]
        self.people_ = {p.name: p for p in synth.population(scene, subjects, seed, self.population_speed_, self.speed_sd_)}
        self._prefix_rows = reach_shape.PrefixRows()
        self._population_cache: dict = {}
        return self

    def for_test_set(self, dataset: Dataset) -> "GeneratorOracle":
        """The posterior for the people of ``dataset``: an oracle knows the generator of the set it
        scores (never its labels), which is another one than the training set's when they are two
        `intentd synth` runs. ValueError when ``dataset`` was not written by `intentd synth`."""
        block = dataset.extra.get("synth")
        if isinstance(block, dict) and _generator_key(block) == self.generator_:
            return self
        return GeneratorOracle(self.knows, self.duration_nodes, self.tempo_factor).fit([], dataset)

    def predict_proba(self, episode: Episode, goals: GoalSet, *, prior: np.ndarray | None = None) -> np.ndarray:
        """(T, G): row i is P(g | hand samples 0..i) under the generator's model."""
        return fuse_prior(self.log_likelihood(episode, goals), prior)

    def log_likelihood(self, episode: Episode, goals: GoalSet) -> np.ndarray:
        """(T, G): ``log p(x_0:i | g)`` for every prefix ``0..i`` of the episode.

        Row i depends on samples 0..i alone, so a prefix of an episode scored before is read from
        it (an evaluation scores each reach whole and then cut at each fraction)."""
        person = self.people_.get(episode.subject)
        if person is None:
            raise ValueError(f"episode {episode.episode!r}: subject {episode.subject!r} is not one of the "
                             f"generator's people ({', '.join(sorted(self.people_))})")
        positions = np.asarray(goals.positions, dtype=float)

        def score(t: np.ndarray, x: np.ndarray) -> np.ndarray:
            return np.stack([self._goal_log_likelihood(self._nodes(person, g), t - t[0], x, g) for g in positions],
                            axis=1)

        return self._prefix_rows.rows((episode.episode, episode.subject, goals.name, positions.tobytes()),
                                      np.asarray(episode.t, dtype=float), np.asarray(episode.hand, dtype=float), score)

    # ---------------------------------------------------------------------------------------------

    def _nominal_bits(self, goal: np.ndarray) -> float:
        distance = float(np.linalg.norm(goal - np.asarray(self.scene_.rest, dtype=float)))
        return math.log2(max(2.0 * distance / self.scene_.target_width, 1.0))

    def _nodes(self, person, goal: np.ndarray) -> HabitNodes:
        sd = synth.DURATION_LOG_SD
        bits = self._nominal_bits(goal)
        if self.knows == "person":
            eps = np.linspace(-4.0, 4.0, self.duration_nodes) * sd
            log_w = -0.5 * (eps / sd) ** 2 + np.log(_trapezoid(len(eps)))
            j = len(eps)
            return HabitNodes(
                log_w - np.logaddexp.reduce(log_w),
                person.speed * (person.fitts_a + person.fitts_b * bits) * np.exp(eps),
                np.full(j, person.bump_warp), np.full(j, person.curvature),
                np.full(j, synth.CURVATURE_TRIAL_SD**2), np.full(j, person.lift),
                np.full(j, synth.LIFT_TRIAL_SD_M**2), np.full(j, person.motor_noise**2),
                np.full(j, person.track_jitter**2))
        nodes = self._population_cache.get(bits)
        if nodes is None:
            nodes = self._population_cache[bits] = self._population_nodes(bits)
        return nodes

    def _population_nodes(self, bits: float) -> HabitNodes:
        """The generator's population (``synth._subjects``, ``synth.HABITS``) as nodes: the
        curvature's sign at its share, its magnitude and the trial's draw as one normal; the bump
        warp on Gauss-Legendre nodes of its uniform range; the log duration on equally spaced
        nodes with its density (Fitts' a and b uniform, the person's speed log-normal, the tempo
        log-uniform when it is not known, then the trial's log-normal factor: the trial's normal
        density averaged over ``POPULATION_DRAWS`` fixed draws of the rest); the lift, the motor
        gain and the jitter at their population moments."""
        rng = np.random.default_rng(0)  # fixed draws: the same nodes every call
        draws = POPULATION_DRAWS
        person_log = (np.log(self.population_speed_) + rng.normal(0.0, self.speed_sd_, draws)
                      + np.log(rng.uniform(*synth.HABITS["fitts_a"], draws) + rng.uniform(*synth.HABITS["fitts_b"], draws) * bits))
        if self.tempo_factor > 1.0:  # the population's pace unknown as well
            person_log += rng.uniform(-1.0, 1.0, draws) * math.log(self.tempo_factor)
        sd = synth.DURATION_LOG_SD
        grid = np.arange(person_log.min() - 4.0 * sd, person_log.max() + 4.0 * sd, POPULATION_LOG_DURATION_STEP)
        density = np.exp(-0.5 * ((grid[:, None] - person_log[None, :]) / sd) ** 2).mean(axis=1)
        keep = density > density.max() * 1e-8
        grid, log_dur = grid[keep], np.log(density[keep])
        warp_u, warp_w = np.polynomial.legendre.leggauss(POPULATION_WARP_NODES)
        lo, hi = synth.HABITS["bump_warp"]
        warps, log_warp_w = lo + (hi - lo) * (warp_u + 1.0) / 2.0, np.log(warp_w / 2.0)
        magnitude, magnitude_sd = synth.HABITS["curvature"]
        signs, log_sign_w = np.array([1.0, -1.0]), np.log([synth.HABITS["curvature_positive"], 1.0 - synth.HABITS["curvature_positive"]])
        lift_lo, lift_hi = self.scene_.lift
        a = np.meshgrid(np.arange(len(grid)), np.arange(len(warps)), np.arange(2), indexing="ij")
        d, w, c = (i.ravel() for i in a)
        log_w = log_dur[d] + log_warp_w[w] + log_sign_w[c]
        j = len(d)
        k_lo, k_hi = synth.HABITS["motor_noise"]
        n_lo, n_hi = synth.HABITS["track_jitter"]
        return HabitNodes(
            log_w - np.logaddexp.reduce(log_w), np.exp(grid[d]), warps[w], signs[c] * magnitude,
            np.full(j, magnitude_sd**2 + synth.CURVATURE_TRIAL_SD**2),
            np.full(j, (lift_lo + lift_hi) / 2.0), np.full(j, (lift_hi - lift_lo) ** 2 / 12.0 + synth.LIFT_TRIAL_SD_M**2),
            np.full(j, _uniform_second_moment(k_lo, k_hi)), np.full(j, _uniform_second_moment(n_lo, n_hi)))

    def _goal_log_likelihood(self, nodes: HabitNodes, t: np.ndarray, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(n,): ``log p(x_0:i | goal)`` for every prefix, summed over the nodes."""
        rest = np.asarray(self.scene_.rest, dtype=float)
        return reach_shape.prefix_log_likelihood(nodes, t, x, rest, goal, _SPREADS)

    def moments(self, nodes: HabitNodes, t: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The hand's mean (J, n, 3) and dense covariance (J, 3n, 3n) at times ``t`` from a reach's
        first sample, per node, samples in time order with their x, y, z adjacent."""
        return reach_shape.reach_moments(nodes, t, np.asarray(self.scene_.rest, dtype=float), goal, _SPREADS)


def _trapezoid(n: int) -> np.ndarray:
    return np.r_[0.5, np.ones(n - 2), 0.5]


def _uniform_second_moment(lo: float, hi: float) -> float:
    return (lo * lo + lo * hi + hi * hi) / 3.0


def _generator_key(block: dict) -> tuple:
    """(scene, people, seed, speed, speed_sd) of a ``synth`` block; a block written before the
    speed knobs existed had their defaults."""
    return (block.get("scene"), int(block.get("subjects", 0)), int(block.get("seed", -1)),
            float(block.get("speed", 1.0)), float(block.get("speed_sd", synth.SPEED_SD)))
