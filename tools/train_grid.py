"""Training the grid MaxEnt IRL (kind ``grid``, linear reward) and MEDIRL (kind ``medirl``, MLP
reward) goal models of :mod:`intentd.daemon.model.grid_predictor`.

Pipeline (Mitra et al., sections 2.1-2.2; Gaurav & Ziebart 2019, 3.1 and 4.3):

1. lay the grid over the training reaches and their goals (:meth:`GridSpec.from_data`): the
   principal plane of the hand samples, goals and samples plus a margin, square cells of
   ``--grid-cell`` metres; a grid that clamps more than 1% of them says so;
2. fit the desired-speed profile (Mitra eq. 10, Table 1) and the per-cell kinematic
   expectations, then the feature range for normalisation (:mod:`mitra_features`), and the
   goal-conditioned, pace-free speed profile of the served speed term, on the training reaches
   as recorded (``profile_tempos``: also played at other tempos), with every sample's speed
   measured over a chord of ``speed_chord`` metres and at least ``speed_share`` of the time since
   the reach's first sample, as a least-squares slope (:func:`~intentd.daemon.model.grid.causal_speeds`);
3. turn every reach into a cell walk ending in its goal's absorbing region: the walk is cut at
   its first entry into that region, and a walk that stops short is completed to the goal cell by
   the fill rule of :func:`fill_steps`; a reach that still cannot end in its goal (it overshoots
   a forward-only grid) or needs more than the horizon is left out of training, and counted;
4. maximise, with Adam (deterministic for a seed, full batch),
   ``trajectory``: the trajectory log-likelihood, i.e. SVF matching (Mitra eq. 4, Gaurav eq. 8);
   ``goal``: the goal log-likelihood of the prefixes at ``--fractions`` (Gaurav Theorem 3.2),
   from the initial reward;
   ``both``: trajectory first, then goal likelihood initialised from it (Gaurav 4.3), which never
   ends with a lower training goal log-likelihood than its start (checked, else the start is kept),
   each with a Gaussian prior ``-l2/2 |w|^2`` on the parameters (Mitra eq. 3's ``log P(w)``);
5. early stopping: the parameters of the best validation score of the objective being optimised
   (``valid`` split; the training reaches when there is none);
6. the speed term's weight: the one of ``speed_weights`` with the best mean goal log-likelihood
   of the served model over the validation prefixes;
7. the cell size and the action set, unless given: a sweep over cells of the goal spacing
   divided by ``cell_divisors`` (at most ``max_side`` cells a side) and the action sets of
   ``sweep_actions``, each candidate trained by 1-6 and scored by the served model's goal log
   loss on held-out people (the ``valid`` split when there is one, else one training subject
   held out whole by :func:`intentd.tools.train.held_out_person`); the best is kept (retrained
   once on all the training episodes when its validation person was taken out of them), and
   every score, the choice and what was served go into the model file's
   ``training["grid_sweep"]`` (:func:`sweep_grid_settings`). The candidates train at once, one
   process each, up to one per core (``--grid-jobs``): they are independent, and each is
   deterministic, so the result is the same as one after another;
8. the kinematic cues (``--grid-cues``, default on): the log-linear pool of
   :mod:`intentd.daemon.model.cues` over the model's own evidence, cross-fitted on the training
   and validation reaches: the chosen settings trained on half of the people replay the other
   half (one person: half of their reaches, the other half also scaled in size by 0.9 and 1.1),
   as they are and played twice as fast and twice as slow; kept only when two-fold validation on
   those rows finds it better than the evidence alone (:func:`fit_grid_cues`);
9. the forecast's spread (default on; ``--no-forecast-spread`` off): the calibration of
   :mod:`intentd.daemon.model.spread` per look-ahead step and bin of the walk's progress, so that
   the mixture's 90% region holds 90% of the true future positions of reaches forecast by a
   model that never trained on them (:func:`fit_grid_spread`): the validation person's, by the
   model step 7 chose on them, when there is one; otherwise every reach by its model of step 8's
   cross-fitting (other people when there are several, else the person's other reaches).

BLAS runs on one thread while training (faster on a few shared cores, measured). A score that
needs no gradient (validation, the reports) skips the policy, the visitation and the
back-propagation.

Value functions are computed once per goal set and step; progress goes to stderr.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from sklearn.base import BaseEstimator
from threadpoolctl import threadpool_limits

from intentd.daemon.model.cues import DEFAULT_ARRIVAL, Arrival
from intentd.daemon.model.grid import (
    ACTION_SETS,
    SPEED_CHORD,
    SPEED_CHORD_SAMPLES,
    SPEED_SHARE,
    SPEED_WINDOW,
    CellTracker,
    GridSpec,
    causal_speeds,
    trajectory_to_cells,
)
from intentd.daemon.model.grid_predictor import ANCHORS, GridGoalModel, detour_start
from intentd.daemon.model.predictor import person_rest_kwargs
from intentd.daemon.model.mitra_features import (
    FEATURE_NAMES,
    FeatureScaler,
    cell_moments,
    fit_velocity_profile,
    kinematics,
    fit_speed_emission,
    raw_features,
    speed_bin_moments,
    speed_ratios,
)
from intentd.daemon.model.reward import LinearReward, MLPReward
from intentd.protocol.dataset import Dataset, Episode
from intentd.tools import allocator
from intentd.tools.cue_fit import ONE_PERSON_MODEL_WEIGHT_SHRINK, check_model_weight_shrink, with_arrival_alone
from intentd.tools.optim import Adam

DEFAULT_FRACTIONS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
DEFAULT_LR = {"grid": 0.05, "medirl": 0.003}
#: Square cell (m) when there is nothing to validate a cell size on (one subject and no
#: ``valid`` split): Mitra's 2 cm grid a little coarser, near Mitra's 30 x 30 cells over a tabletop.
CELL_SIZE = 0.025
#: The sweep's candidate cells are the goal spacing (median distance from a goal to its nearest
#: neighbour) divided by these, so that the candidates scale from a tabletop to a room.
CELL_DIVISORS = (4.0, 6.0, 8.0)
#: The sweep's candidate action sets: Mitra's forward moves and any direction.
SWEEP_ACTIONS = ("mitra5", "king8")
#: Cells along a side at most (cells grow beyond the candidate size to stay within it): bounds
#: the cost of a room-sized workspace (JoV's 3.8 x 4.0 m took 21 min at 60 a side).
MAX_SIDE = 40
#: A model that clamps more than this share of its own training samples says so when trained.
CLAMP_WARNING = 0.01
#: ``actions="auto"`` takes king8 when forward-only moves cannot end this share of the training
#: reaches in their goal (they turn back towards the user): on Intent_Traj 16% of the reaches,
#: and the served validation goal log-likelihood -5.0 with mitra5 against -0.17 with king8.
AUTO_ACTIONS_LEFT_OUT = 0.05


@dataclass
class GridOptions:
    """Every option of grid training, with its default (``--grid-*`` on the command line)."""

    objective: str = "both"
    fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    seed: int = 0
    resolution: tuple[int, int] | None = None  # that many cells; None: square cells of cell_size
    extent: tuple[float, float] | None = None  # None: fit goals and data with a margin
    cell_size: float | None = None  # metres, square cells over the fitted extent; None: the sweep chooses
    cell_divisors: tuple[float, ...] = CELL_DIVISORS  # sweep candidates: goal spacing / each
    max_side: int = MAX_SIDE  # cells along a side at most (fitted extent)
    margin: float = 0.05  # metres around goals and data
    plane: str = "auto"
    forward: str = "auto"
    actions: str = "auto"  # auto: the sweep chooses among sweep_actions (without validation reaches:
    # mitra5 unless it cannot express the reaches, AUTO_ACTIONS_LEFT_OUT)
    sweep_actions: tuple[str, ...] = SWEEP_ACTIONS
    speed_bins: int = 1  # 1: the state is the cell (Mitra); B > 1: (cell, speed bin)
    speed_profile: bool = True  # score each step's sample speed by the goal-conditioned eq. 10-11
    # metres of the chord a sample's speed is measured over; None: the fixed SPEED_WINDOW seconds
    # (chosen on the handover's validation person at three tempos: README, "Grid MaxEnt IRL and MEDIRL")
    speed_chord: float | None = SPEED_CHORD
    # and the least-squares slope over at least this share of the time since the reach's first
    # sample (chosen on twelve validation people at three tempos: README); None: the chord's
    # two-point difference, as models trained before it
    speed_share: float | None = SPEED_SHARE
    # uniform share of the speed emission (mitra_features.speed_log_density): bounds what one step
    # of a person unlike the training people costs a goal
    speed_lapse: float = 0.2
    # the training reaches at these tempos (times as slow) fit that profile; over a chord the
    # pace-free speed ratio is the same at every tempo, so the reaches as recorded suffice
    profile_tempos: tuple[float, ...] = (1.0,)
    anchor: str = "person"  # the detour's start (Mitra eq. 9): each person's rest, or one pooled start
    speed_weights: tuple[float, ...] = (0.0, 0.03, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0, 1.5, 2.0)
    horizon: int = 0  # 0: 1.25 x the longest training walk
    goal_radius: float = 1.0
    lapse: float = 0.01
    path_scale: float = 0.1
    cell_smoothing: float = 1.5
    time_smoothing: float = 0.05
    hidden: tuple[int, ...] = (128, 128, 128, 128)
    steps_trajectory: int = 30
    steps_goal: int = 50
    lr: float = 0.0  # 0: the kind's default
    l2: float = 1e-4
    validate_every: int = 5
    cues: bool = True  # step 8
    # one training person: the share of the cross-fitted pool's model weight served, the cues
    # refitted to it (cue_fit.ONE_PERSON_MODEL_WEIGHT_SHRINK); 1 = the weight as fitted
    model_weight_shrink: float = ONE_PERSON_MODEL_WEIGHT_SHRINK
    arrival: Arrival | None = DEFAULT_ARRIVAL  # the reach's end at a goal the cue pool serves; None: never
    forecast_spread: bool = True  # step 9
    # sweep candidates trained at once, each in its own process; 0: one per core. The library
    # default is one, in this process, as scikit-learn's n_jobs: worker processes re-import the
    # caller's main module, which a script must guard with `if __name__ == "__main__"`; the
    # command line (`intentd train`, `intentd eval`) uses every core
    jobs: int = 1
    progress: bool = True
    log_prefix: str = ""  # before every progress line (a sweep candidate's number when in parallel)

    def __post_init__(self):
        check_model_weight_shrink(self.model_weight_shrink)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "GridOptions":
        d = cls()
        get = lambda name, default: getattr(args, name, default)  # noqa: E731
        fractions = get("fractions", d.fractions)
        if isinstance(fractions, str):
            fractions = tuple(float(x) for x in fractions.split(",") if x.strip())
        return cls(
            objective=get("objective", d.objective),
            fractions=tuple(float(f) for f in fractions),
            seed=int(get("seed", d.seed)),
            resolution=_pair(get("grid_resolution", None), int, "--grid-resolution") if get("grid_resolution", None) else None,
            extent=None if get("grid_extent", "auto") == "auto" else _pair(get("grid_extent", "auto"), float, "--grid-extent"),
            cell_size=_cell_option(get("grid_cell", "auto")),
            cell_divisors=tuple(float(x) for x in str(get("grid_cell_divisors", "4,6,8")).split(",") if x.strip()),
            max_side=int(get("grid_max_side", d.max_side)),
            margin=float(get("grid_margin", d.margin)),
            plane=get("grid_plane", d.plane),
            forward=get("grid_forward", d.forward),
            actions=get("grid_actions", d.actions),
            speed_bins=int(get("grid_speed_bins", d.speed_bins)),
            speed_profile=get("grid_speed_profile", "on") == "on",
            speed_chord=_chord_option(get("grid_speed_chord", None), d.speed_chord),
            speed_share=_share_option(get("grid_speed_share", None), d.speed_share),
            speed_lapse=_lapse_option(get("grid_speed_lapse", None), d.speed_lapse),
            profile_tempos=_tempos(get("grid_profile_tempos", None), d.profile_tempos),
            anchor=get("grid_anchor", d.anchor),
            horizon=int(get("grid_horizon", d.horizon)),
            goal_radius=float(get("grid_goal_radius", d.goal_radius)),
            lapse=float(get("grid_lapse", d.lapse)),
            path_scale=float(get("grid_path_scale", d.path_scale)),
            cell_smoothing=float(get("grid_cell_smoothing", d.cell_smoothing)),
            time_smoothing=float(get("grid_time_smoothing", d.time_smoothing)),
            hidden=tuple(int(h) for h in str(get("grid_hidden", "128,128,128,128")).split(",") if h.strip()),
            steps_trajectory=int(get("grid_steps_trajectory", d.steps_trajectory)),
            steps_goal=int(get("grid_steps_goal", d.steps_goal)),
            lr=float(get("grid_lr", d.lr)),
            l2=float(get("grid_l2", d.l2)),
            validate_every=int(get("grid_validate_every", d.validate_every)),
            cues=get("grid_cues", "on") == "on",
            model_weight_shrink=float(get("model_weight_shrink", d.model_weight_shrink)),
            arrival=None if get("no_arrival", False) else d.arrival,
            forecast_spread=not bool(get("no_forecast_spread", False)),
            jobs=int(get("grid_jobs", 0)),
            progress=not bool(get("quiet", False)),
        )


def _tempos(value, default: tuple[float, ...]) -> tuple[float, ...]:
    if value is None:
        return default
    from intentd.tools.train import parse_numbers

    return parse_numbers(str(value), "--grid-profile-tempos", "> 0 (times as slow as recorded)",
                         lambda x: math.isfinite(x) and x > 0)


def _one_number(value, option: str, what: str, valid) -> float:
    """One number of a command-line option, ``valid``; SystemExit naming ``option`` otherwise."""
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not (math.isfinite(number) and valid(number)):
        raise SystemExit(f"{option}: expected {what}, got {value!r}")
    return number


def _chord_option(value, default: float | None) -> float | None:
    if value is None:
        return default
    if str(value) == "window":
        return None
    return _one_number(value, "--grid-speed-chord", "metres > 0 or 'window'", lambda x: x > 0)


def _share_option(value, default: float | None) -> float | None:
    if value is None:
        return default
    if str(value) == "none":
        return None
    return _one_number(value, "--grid-speed-share", "a share in (0, 1] or 'none'", lambda x: 0.0 < x <= 1.0)


def _lapse_option(value, default: float) -> float:
    if value is None:
        return default
    return _one_number(value, "--grid-speed-lapse", "a share in [0, 1)", lambda x: 0.0 <= x < 1.0)


def _cell_option(value) -> float | None:
    if value is None or str(value) == "auto":
        return None
    try:
        cell = float(value)
    except ValueError:
        raise SystemExit(f"--grid-cell: expected 'auto' or metres, got {value!r}") from None
    if not cell > 0:
        raise SystemExit(f"--grid-cell: must be positive, got {value!r}")
    return cell


def _pair(text, kind, option: str):
    if isinstance(text, (tuple, list)):
        return tuple(kind(x) for x in text)
    parts = str(text).lower().split("x")
    try:
        a, b = (kind(p) for p in parts)
    except ValueError:
        raise SystemExit(f"{option}: expected two numbers as AxB, got {text!r}") from None
    if a <= 0 or b <= 0:
        raise SystemExit(f"{option}: both numbers must be positive, got {text!r}")
    return a, b


def add_grid_arguments(parser) -> None:
    """The ``--grid-*`` options (``--data``, ``--objective``, ``--out``, ``--seed`` and
    ``--fractions`` are the shared options of ``intentd train``)."""
    d = GridOptions()
    add = parser.add_argument
    add("--grid-cell", default="auto",
        help="square cell size in metres over the fitted grid, or 'auto' (default): chosen by a "
             "validation sweep over the goal spacing / --grid-cell-divisors on held-out people "
             f"({CELL_SIZE} m without validation reaches); --grid-resolution replaces it")
    add("--grid-cell-divisors", default=",".join(f"{x:g}" for x in CELL_DIVISORS),
        help="the sweep's candidate cells: the goal spacing (median nearest-goal distance) divided by each")
    add("--grid-max-side", type=int, default=d.max_side,
        help=f"cells along a side at most over a fitted extent (default {d.max_side}; cells grow to stay within)")
    add("--grid-resolution", default=None,
        help="cells along lateral x forward (Mitra: 30x30); given, it replaces --grid-cell")
    add("--grid-extent", default="auto",
        help="'auto' (default): goals and hand samples plus --grid-margin; or metres AxB (Mitra: 0.6x0.6)")
    add("--grid-margin", type=float, default=d.margin, help="metres of grid around goals and data (default 0.05)")
    add("--grid-plane", default=d.plane,
        help="'auto' (default): the principal plane of the hand samples; or two world axes such as xy")
    add("--grid-forward", default=d.forward,
        help="'up' (away from the user): auto = mean reach direction, or a signed axis like +y")
    add("--grid-actions", default=d.actions, choices=["auto", *sorted(ACTION_SETS)],
        help="action set (default auto: chosen by the validation sweep between "
             f"{' and '.join(SWEEP_ACTIONS)}; without validation reaches Mitra's five forward moves, or king8 "
             f"when more than {100 * AUTO_ACTIONS_LEFT_OUT:.0f}%% of the training reaches need a backward move)")
    add("--grid-speed-bins", type=int, default=d.speed_bins,
        help="speed bins in the state (1 = cells only, as Mitra; more lets the reward see the hand's speed)")
    add("--grid-speed-profile", choices=("on", "off"), default="on",
        help="score each cell step's sample speed against the goal-conditioned desired-speed profile "
             "(Mitra eq. 10-11), weighted by validation (default on)")
    add("--grid-speed-chord", default=None, metavar="M",
        help=f"metres of the chord each sample's speed is measured over (default {d.speed_chord:g}: the latest "
             f"earlier sample that far, at most {SPEED_CHORD_SAMPLES} samples back); 'window': over the last "
             f"{SPEED_WINDOW:g} s instead, as models trained before the chord")
    add("--grid-speed-share", default=None, metavar="H",
        help=f"the speed is the least-squares slope over at least this share of the time since the reach's first "
             f"sample as well as the chord (default {d.speed_share:g}; at most {SPEED_CHORD_SAMPLES} samples back); "
             "'none': the chord's two-point difference alone, as models trained before it")
    add("--grid-speed-lapse", default=None, metavar="E",
        help=f"uniform share of the speed emission (default {d.speed_lapse:g}): one step of a person whose speed "
             "does not follow the training profile costs a goal at most -log(E / 4); 0 = a normal alone")
    add("--grid-profile-tempos", default=None, metavar="S,S",
        help="fit that desired-speed profile on the training reaches played at these tempos (times as slow as "
             "recorded; default " + ",".join(f"{x:g}" for x in d.profile_tempos) + "; 1 = as recorded only)")
    add("--grid-anchor", choices=ANCHORS, default=d.anchor,
        help="where the detour feature (Mitra eq. 9) is measured from: each person's rest (the mean "
             "first sample of their reaches so far; default) or one pooled start of the training reaches")
    add("--grid-horizon", type=int, default=d.horizon, help="steps of value iteration (0 = 1.25 x longest walk)")
    add("--grid-goal-radius", type=float, default=d.goal_radius, help="absorbing goal region radius in cells")
    add("--grid-lapse", type=float, default=d.lapse, help="uniform share mixed into the served policy")
    add("--grid-path-scale", type=float, default=d.path_scale, help="metres scale of the detour feature (Mitra eq. 9)")
    add("--grid-cell-smoothing", type=float, default=d.cell_smoothing, help="kernel width in cells of per-cell kinematics")
    add("--grid-time-smoothing", type=float, default=d.time_smoothing, help="seconds of position smoothing before differencing")
    add("--grid-hidden", default="128,128,128,128", help="MLP hidden layer widths (medirl; Mitra: 4 x 128)")
    add("--grid-steps-trajectory", type=int, default=d.steps_trajectory, help="Adam steps on trajectory likelihood")
    add("--grid-steps-goal", type=int, default=d.steps_goal, help="Adam steps on goal likelihood")
    add("--grid-lr", type=float, default=d.lr, help="Adam step size (0 = 0.05 for grid, 0.003 for medirl)")
    add("--grid-l2", type=float, default=d.l2, help="Gaussian prior weight on the reward parameters")
    add("--grid-validate-every", type=int, default=d.validate_every, help="steps between validation checks")
    add("--grid-cues", choices=("on", "off"), default="on",
        help="pool the model's evidence with kinematic cues fitted on people it did not train on "
             "(cross-fitted over the training people, or one person's reaches with tempo and size "
             "stand-ins), kept when two-fold validation there prefers it (default on; off: Mitra's "
             "posterior alone)")
    add("--grid-jobs", type=int, default=0,
        help="sweep candidates trained at once, each in its own process (default 0: one per available core; "
             "1: one after another in this process); the result is the same either way")


def _fmt(x, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _log(opts: GridOptions, msg: str) -> None:
    if opts.progress:
        print(opts.log_prefix + msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------- data preparation
@dataclass
class GoalSetBatch:
    """The training walks of one goal set: complete walks for the trajectory objective and
    prefixes (walk, steps) for the goal objective."""

    name: str
    positions: np.ndarray
    start: np.ndarray  # (3,) the walks' detour start (GridGoalModel.detour_start)
    walks: list[np.ndarray]
    goal_index: np.ndarray
    prefix_walks: list[np.ndarray] = field(default_factory=list)
    prefix_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    prefix_goal: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


def training_walk(model: GridGoalModel, episode: Episode, goal_positions: np.ndarray, goal: int):
    """(walk states, steps reached at each hand sample) ending in the goal's region, or None."""
    spec = model.spec
    path = trajectory_to_cells(spec, episode.hand, episode.t)
    mask = model.goal_mask(goal_positions)[goal]
    walk = path.states
    if not mask[walk].any():  # stopped short: complete it to the goal cell at its last speed
        tracker = CellTracker(spec)
        i, j = (int(x) for x in spec.state_ij(walk[-1:])[0])
        tracker.cell, tracker.max_forward, tracker.bin = (i, j), j, int(walk[-1]) // spec.n_cells
        gi, gj = (int(x) for x in spec.cell_indices(goal_positions[goal:goal + 1])[0])
        extra = tracker.advance(gi, gj, tracker.bin)
        walk = np.append(walk, [model.next_state[s, a] for s, a in extra]).astype(int)
    inside = np.flatnonzero(mask[walk])
    if not len(inside):
        return None
    walk = walk[: inside[0] + 1]  # the walk ends on first entering the goal region
    return walk, np.minimum(path.steps_at, len(walk) - 1)


def person_starts(spec: GridSpec, anchor: str, pooled: np.ndarray, episodes: list[Episode]) -> dict[str, np.ndarray]:
    """Each subject's detour start (:func:`detour_start`) at the mean first sample of their
    reaches: their settled rest (every subject the ``pooled`` start with a pooled anchor)."""
    firsts: dict[str, list[np.ndarray]] = {}
    for e in episodes:
        firsts.setdefault(e.subject, []).append(np.asarray(e.hand[0], dtype=float))
    return {s: detour_start(spec, anchor, pooled, np.mean(f, axis=0)) for s, f in firsts.items()}


def build_batches(model: GridGoalModel, dataset: Dataset, episodes: list[Episode], fractions) -> tuple[list[GoalSetBatch], int]:
    """Walks grouped by goal set and detour start (:func:`person_starts`: one group per distinct
    start, so people resting in one cell share their value iterations); returns the batches and
    the number of reaches left out."""
    starts = person_starts(model.spec, model.anchor, model.start, episodes)
    groups: dict[tuple[str, bytes], GoalSetBatch] = {}
    dropped = 0
    for e in episodes:
        goals = dataset.goals_of(e)
        g = goals.index(e.goal)
        tw = training_walk(model, e, goals.positions, g)
        if tw is None or len(tw[0]) - 1 > model.horizon or len(tw[0]) < 2:
            dropped += 1
            continue
        walk, steps_at = tw
        start = starts[e.subject]
        b = groups.setdefault((e.goal_set, start.tobytes()),
                              GoalSetBatch(e.goal_set, goals.positions, start, [], np.zeros(0, int)))
        b.walks.append(walk)
        b.goal_index = np.append(b.goal_index, g)
        rows = np.round(np.asarray(fractions) * (len(e.t) - 1)).astype(int)
        for m in steps_at[rows]:
            if 0 < m < len(walk):
                b.prefix_walks.append(walk)
                b.prefix_steps = np.append(b.prefix_steps, int(m))
                b.prefix_goal = np.append(b.prefix_goal, g)
    return list(groups.values()), dropped


def lay_grid(dataset: Dataset, episodes: list[Episode], opts: GridOptions) -> GridSpec:
    """The grid over the training reaches and their goals (step 1 of the pipeline), speed bins
    aside. ``opts.cell_size`` None lays :data:`CELL_SIZE` cells."""
    goal_sets = {e.goal_set: dataset.goals_of(e) for e in episodes}
    points = np.vstack([e.hand for e in episodes] + [gs.positions for gs in goal_sets.values()])
    displacement = np.mean([e.hand[-1] - e.hand[0] for e in episodes], axis=0)
    cell = CELL_SIZE if opts.cell_size is None else opts.cell_size
    resolution = opts.resolution
    if resolution is None:
        if not cell > 0:
            raise ValueError(f"cell size must be positive, got {cell}")
        if opts.extent is not None:  # a fixed extent in cells of about the cell size
            resolution = tuple(max(2, int(round(x / cell))) for x in opts.extent)
    if opts.max_side < 2:
        raise ValueError(f"at most {opts.max_side} cells a side: need at least 2")
    return GridSpec.from_data(points, displacement, resolution=resolution or (30, 30), extent=opts.extent,
                              plane=opts.plane, forward=opts.forward, action_set=opts.actions, speed_chord=opts.speed_chord,
                              speed_share=opts.speed_share,
                              cell_size=cell if resolution is None else 0.0, margin=opts.margin,
                              plane_points=np.vstack([e.hand for e in episodes]), max_side=opts.max_side)


def unwalkable_share(model: GridGoalModel, dataset: Dataset, episodes: list[Episode]) -> float:
    """Share of ``episodes`` whose reach cannot end in its goal's region with the model's moves
    (a forward-only grid and a reach that turns back towards the user)."""
    return float(np.mean([training_walk(model, e, dataset.goals_of(e).positions,
                                        dataset.goals_of(e).index(e.goal)) is None for e in episodes]))


def initial_model(kind: str, dataset: Dataset, episodes: list[Episode], opts: GridOptions) -> GridGoalModel:
    """Grid, velocity profile, per-cell expectations and feature range from the training reaches,
    with the initial reward (linear: zero weights, unit step cost; MLP: seeded He weights)."""
    if kind not in ("grid", "medirl"):
        raise ValueError(f"kind must be 'grid' or 'medirl', got {kind!r}")
    if not episodes:
        raise ValueError("no training episodes")
    if opts.actions == "auto":
        model = initial_model(kind, dataset, episodes, dataclasses.replace(opts, actions="mitra5"))
        left_out = unwalkable_share(model, dataset, episodes)
        if left_out <= AUTO_ACTIONS_LEFT_OUT:
            model.training["actions"] = {"chosen": "mitra5", "forward_only_left_out": float(left_out)}
            return model
        _log(opts, f"  {100 * left_out:.0f}% of the training reaches need a backward move: king8 actions")
        model = initial_model(kind, dataset, episodes, dataclasses.replace(opts, actions="king8"))
        model.training["actions"] = {"chosen": "king8", "forward_only_left_out": float(left_out)}
        return model
    goal_sets = {e.goal_set: dataset.goals_of(e) for e in episodes}
    points = np.vstack([e.hand for e in episodes] + [gs.positions for gs in goal_sets.values()])
    spec = lay_grid(dataset, episodes, opts)
    if opts.speed_bins < 1:
        raise ValueError(f"speed bins must be at least 1, got {opts.speed_bins}")
    state_speeds = np.concatenate([causal_speeds(spec, e.t, e.hand) for e in episodes])
    if opts.speed_bins > 1:  # equal-count bins of the speeds the states will carry
        edges = np.unique(np.quantile(state_speeds[state_speeds > 0], np.arange(1, opts.speed_bins) / opts.speed_bins))
        spec = dataclasses.replace(spec, speed_edges=tuple(edges.tolist()))
    outside = spec.outside_fraction(points)
    if outside > CLAMP_WARNING:
        # always said, even with --quiet: a clamped model cannot tell apart what the border merges
        print(f"warning: {100 * outside:.1f}% of the training hand samples and goals fall outside the "
              f"{spec.extent[0]:.2f} x {spec.extent[1]:.2f} m grid and are clamped to its border "
              "(--grid-extent auto fits the data)", file=sys.stderr, flush=True)
    dists, speeds, states, sp_all, acc_all, jerk_all = [], [], [], [], [], []
    for e in episodes:
        uv = spec.plane_coords(e.hand)
        speed, acc2, jerk2 = kinematics(e.t, uv, opts.time_smoothing)
        dists.append(np.linalg.norm(uv - uv[-1], axis=1))
        speeds.append(speed)
        states.append(spec.to_states(e.hand))
        sp_all.append(speed), acc_all.append(acc2), jerk_all.append(jerk2)
    velocity = fit_velocity_profile(dists, speeds)
    moments = cell_moments(spec, np.concatenate(states), np.concatenate(sp_all), np.concatenate(acc_all),
                           np.concatenate(jerk_all), smoothing=opts.cell_smoothing)
    start = np.mean([e.hand[0] for e in episodes], axis=0)
    bin_moments = speed_bin_moments(spec, state_speeds) if spec.n_speeds > 1 else None
    # the feature range over every training person's detour start (one with a pooled anchor)
    starts = {b.tobytes(): b for b in person_starts(spec, opts.anchor, start, episodes).values()}.values()
    raw = np.concatenate([raw_features(spec, moments, np.array(velocity["coef"]), s, gs.positions, opts.path_scale,
                                       bin_moments).reshape(-1, len(FEATURE_NAMES))
                          for gs in goal_sets.values() for s in starts])
    scaler = FeatureScaler.fit(raw)
    if kind == "grid":
        reward = LinearReward(len(FEATURE_NAMES), bias=-1.0)
    else:
        reward = MLPReward(len(FEATURE_NAMES), opts.hidden, seed=opts.seed)
    speed = None
    if opts.speed_profile:
        xi, sp = [], []
        # the profile can also be fitted on the reaches played faster and slower (profile_tempos):
        # a fixed time window reads a reach of another tempo differently (a chord does not)
        from intentd.tools.train import time_scaled_episode

        played = [e if s == 1.0 else time_scaled_episode(e, s) for s in opts.profile_tempos for e in episodes]
        for e in played:
            uv = spec.plane_coords(e.hand)
            goal_uv = spec.plane_coords(dataset.goal_position(e)[None, :])[0]
            D = max(float(np.linalg.norm(goal_uv - uv[0])), 1e-3)
            ratio = speed_ratios(causal_speeds(spec, e.t, e.hand), uv[:, 0] - uv[0, 0], uv[:, 1] - uv[0, 1], e.t - e.t[0])
            ok = np.isfinite(ratio)
            xi.append(np.linalg.norm(uv - goal_uv, axis=1)[ok] / D)
            sp.append(ratio[ok])
        fit = fit_speed_emission(xi, sp)
        speed = {"knots": fit["knots"], "mean": fit["mean"], "sd": fit["sd"], "weight": 1.0, "lapse": opts.speed_lapse}
        velocity = {**velocity, "goal_conditioned": {**fit, "tempos": list(opts.profile_tempos)}}
    model = GridGoalModel(kind, spec, reward, start=start, moments=moments, velocity=velocity, scaler=scaler,
                          bin_moments=bin_moments, path_scale=opts.path_scale, horizon=max(opts.horizon, 1), goal_radius=opts.goal_radius,
                          lapse=opts.lapse, speed=speed, anchor=opts.anchor)
    model.training["clamped_fraction"] = outside
    if opts.horizon <= 0:  # from the walks themselves, so every training walk fits
        model.horizon = 10 ** 6
        lengths = []
        for e in episodes:
            goals = dataset.goals_of(e)
            tw = training_walk(model, e, goals.positions, goals.index(e.goal))
            if tw is not None:
                lengths.append(len(tw[0]) - 1)
        model.horizon = max(int(math.ceil(1.25 * max(lengths, default=spec.shape[1]))), 2)
    return model


# ---------------------------------------------------------------------- objectives and Adam
def evaluate(model: GridGoalModel, batches: list[GoalSetBatch], which: str, l2: float = 0.0,
             with_grad: bool = True) -> tuple[float, list[np.ndarray] | None]:
    """Mean log-likelihood over every walk (or prefix) of every goal set, minus the l2 prior,
    and its gradient with respect to the reward parameters (None without ``with_grad``: a
    score needs neither the policy, the visitation nor the back-propagation)."""
    total_n = sum(len(b.walks) if which == "trajectory" else len(b.prefix_steps) for b in batches)
    if total_n == 0:
        raise ValueError(f"no usable training walks for the {which} objective")
    value = 0.0
    grads = [np.zeros_like(p) for p in model.reward.params] if with_grad else None
    for b in batches:
        if which == "trajectory":
            n = len(b.walks)
            if n == 0:
                continue
            v, g = model.objective(b.positions, b.walks, b.goal_index, "trajectory", with_grad=with_grad,
                                   start=b.start)
        else:
            n = len(b.prefix_steps)
            if n == 0:
                continue
            v, g = model.objective(b.positions, b.prefix_walks, b.prefix_goal, "goal", b.prefix_steps,
                                   with_grad=with_grad, start=b.start)
        value += v * n / total_n
        if with_grad:
            for acc, gi in zip(grads, g):
                acc += gi * n / total_n
    penalty = _penalty(model, l2)
    if with_grad:
        grads = [g - l2 * p for g, p in zip(grads, model.reward.params)]
    return value - penalty, grads


def score(model: GridGoalModel, batches: list[GoalSetBatch], which: str) -> float:
    """The mean log-likelihood of :func:`evaluate`, without the prior or a gradient."""
    return evaluate(model, batches, which, with_grad=False)[0]


def _penalty(model: GridGoalModel, l2: float) -> float:
    return 0.5 * l2 * sum(float(np.sum(p * p)) for p in model.reward.params)


def optimise(model: GridGoalModel, train: list[GoalSetBatch], valid: list[GoalSetBatch], which: str, steps: int,
             opts: GridOptions, history: list, floor: float | None = None) -> list[np.ndarray]:
    """Adam on one objective; returns the parameters with the best validation score of that
    objective among the checkpoints whose training score is at least ``floor``."""
    lr = opts.lr if opts.lr > 0 else DEFAULT_LR[model.kind]
    adam = Adam(model.reward.params, lr)
    best_score, best = -np.inf, [p.copy() for p in model.reward.params]
    t0 = time.perf_counter()
    for step in range(steps + 1):
        train_value, grads = evaluate(model, train, which, opts.l2)
        if not np.isfinite(train_value):
            raise FloatingPointError(f"{which} objective became non-finite at step {step}")
        if step % opts.validate_every == 0 or step == steps:
            score_now = score(model, valid, which) if valid else train_value
            unpenalised = train_value + _penalty(model, opts.l2)
            # the start itself must qualify despite the rounding of (value - penalty) + penalty
            if score_now > best_score and (floor is None or unpenalised >= floor - 1e-12 * (1.0 + abs(floor))):
                best_score, best = score_now, [p.copy() for p in model.reward.params]
        history.append({"objective": which, "step": step, "train": train_value})
        if step % 25 == 0 or step == steps:
            _log(opts, f"  {model.kind} {which:>10} step {step:4d}/{steps}  train {train_value: .5f}  "
                       f"best valid {best_score: .5f}  ({time.perf_counter() - t0:.1f} s)")
        if step == steps:
            break
        model.reward.params = adam.step(model.reward.params, grads)
    model.reward.params = best
    return best


def fit_grid_model(dataset: Dataset, kind: str, train_eps: list[Episode], valid_eps: list[Episode],
                   opts: GridOptions) -> GridGoalModel:
    """Train a grid (linear reward) or MEDIRL (MLP reward) goal model; see the module docstring."""
    if opts.objective not in ("trajectory", "goal", "both"):
        raise ValueError(f"objective must be trajectory, goal or both, got {opts.objective!r}")
    if not opts.fractions or any(not 0 < f <= 1 for f in opts.fractions):
        raise ValueError("fractions must be numbers in (0, 1]")
    # one BLAS thread: the network's products are small, and on a laptop's few shared cores a
    # threaded BLAS spends more time synchronising than multiplying (measured 2x slower)
    with threadpool_limits(limits=1, user_api="blas"):
        if opts.resolution is None and opts.cell_size is None or opts.actions == "auto":
            return sweep_grid_settings(dataset, kind, train_eps, valid_eps, opts)
        model = _fit_grid_model(dataset, kind, train_eps, valid_eps, opts)
        return finish_grid_model(model, dataset, train_eps + valid_eps, opts,
                                 held_out_reaches(model, train_eps, valid_eps))


def held_out_reaches(model: GridGoalModel, fit_on: list[Episode], score_on: list[Episode]
                     ) -> tuple[GridGoalModel, list[Episode]] | None:
    """``(model, the reaches of score_on's people who are not in fit_on)``: what the forecast
    spread is fitted on when ``model`` was trained on ``fit_on`` alone; None without such people."""
    new_people = {e.subject for e in score_on} - {e.subject for e in fit_on}
    return (model, [e for e in score_on if e.subject in new_people]) if new_people else None


def finish_grid_model(model: GridGoalModel, dataset: Dataset, episodes: list[Episode],
                      opts: GridOptions, held_out: tuple[GridGoalModel, list[Episode]] | None = None
                      ) -> GridGoalModel:
    """Steps 8 and 9 on a trained ``model``: its cue pool, cross-fitted over ``episodes``
    (:func:`cross_fitted_models`), and its forecast spread, fitted on ``held_out`` (a model and
    reaches of people its reward never trained on, :func:`held_out_reaches`) when given, else on the
    cross-fitted models' own folds (trained once when either step needs them). When ``held_out``'s
    model is the served one, its cue pool is attached first, so the spread is fitted on the forecasts it will serve;
    that pool's cross-fitting included those people's reaches, which only weigh the goals."""
    episodes = list({id(e): e for e in episodes}.values())
    fitted = None
    if (opts.cues or (opts.forecast_spread and held_out is None)) and can_cross_fit(episodes):
        t0 = time.perf_counter()
        fitted = cross_fitted_models(model, dataset, episodes, opts)
        model.training["cross_fitting"] = {"folds": len(fitted), "episodes": len(episodes),
                                           "seconds": round(time.perf_counter() - t0, 2)}
    cues, report = fit_grid_cues(model, dataset, episodes, opts, fitted)
    if opts.cues:  # cues off serves neither cues nor arrival
        cues, report = with_arrival_alone(cues, report, opts.arrival)
    with_cues(model, cues, report)
    if held_out is not None:
        forecasters = [held_out]
        source = f"the validation people's {len(held_out[1])} reaches, by the model chosen on them"
    elif fitted is not None:
        forecasters = [(fold_model, [episodes[i] for i in fold]) for fold, fold_model in fitted]
        by = "people" if len({e.subject for e in episodes}) > 1 else "reaches"
        source = f"{len(episodes)} reaches, each by its cross-fitted model (folds of {by})"
    else:
        forecasters, source = [], ""
    model.spread, model.training["forecast_spread"] = fit_grid_spread(dataset, forecasters, opts, source)
    return model


def with_cues(model: GridGoalModel, cues, report: dict) -> GridGoalModel:
    """``model`` serving ``cues`` (None: its evidence alone), the fit's report in its training record."""
    model.cues = cues
    model.training["cues"] = report
    return model


#: Folds of whole people the cue pool is cross-fitted over (each costs one training, and they
#: train at once with ``jobs``). Four folds, each model trained on more of the people, fitted
#: the handover's six training people to an out-of-fold log loss of 0.479 against 0.484 with
#: two, at twice the trainings.
CUE_FOLDS = 2


def cue_folds(episodes: list[Episode]) -> list[list[int]]:
    """The folds the cue pool is cross-fitted over (:func:`fit_grid_cues`): with several people,
    up to :data:`CUE_FOLDS` folds of whole people (every K-th of them, sorted); with one person,
    their even and their odd reaches."""
    people = sorted({e.subject for e in episodes})
    if len(people) > 1:
        k = min(len(people), CUE_FOLDS)
        return [[i for i, e in enumerate(episodes) if e.subject in set(people[f::k])] for f in range(k)]
    return [list(range(0, len(episodes), 2)), list(range(1, len(episodes), 2))]


def can_cross_fit(episodes: list[Episode]) -> bool:
    """Whether every fold of :func:`cue_folds` has the two reaches a cross-fitting needs."""
    return min(len(f) for f in cue_folds(episodes)) >= 2


def cross_fitted_models(model: GridGoalModel, dataset: Dataset, episodes: list[Episode], opts: GridOptions
                        ) -> list[tuple[list[int], GridGoalModel]]:
    """Per fold of :func:`cue_folds`, the fold's indices into ``episodes`` and ``model``'s
    settings (cell, actions; no cues, no spread) trained on every other fold (up to ``opts.jobs``
    trainings at once, one process each, as the sweep's candidates)."""
    folds = cue_folds(episodes)
    recipe = dataclasses.replace(opts, resolution=None, cell_size=float(model.spec.cell_size[0]),
                                 actions=model.spec.action_set, cues=False, forecast_spread=False, progress=False)
    tasks = [(dataset, model.kind, [e for i, e in enumerate(episodes) if i not in set(fold)], recipe)
             for fold in folds]
    models = run_jobs(_fold_model, tasks, sweep_jobs(opts.jobs, len(tasks)))  # independent: in parallel
    return list(zip(folds, models))


def cross_fitted_rows(model: GridGoalModel, dataset: Dataset, episodes: list[Episode], opts: GridOptions,
                      speeds, sizes=(), fitted=None):
    """The cue pool's rows (``tools.cue_fit.PoolRows``) and the number of groups: each fold's
    model of :func:`cross_fitted_models` (``fitted``, trained here when None) replays that fold,
    its j-th reach as group ``2 j + (f mod 2)`` for fold f (so the pool's two-fold choice, over
    even and odd groups, fits on some folds' rows and scores on the others': other people, or
    reaches, under other models)."""
    from intentd.tools.cue_fit import PoolRows, grid_pool_rows

    fitted = fitted if fitted is not None else cross_fitted_models(model, dataset, episodes, opts)
    rows, offset = PoolRows(), [0, 0]
    for f, (fold, trained) in enumerate(fitted):
        parity = f % 2
        groups = [2 * (offset[parity] + j) + parity for j in range(len(fold))]
        offset[parity] += len(fold)
        grid_pool_rows(trained, dataset, [episodes[i] for i in fold], opts.fractions, speeds, sizes,
                       groups=groups, out=rows)
    return rows, 2 * max(offset)


def fit_grid_cues(model: GridGoalModel, dataset: Dataset, episodes: list[Episode], opts: GridOptions,
                  fitted=None):
    """Step 8: ``(CueWeights or None, report)``, the cue pool over the evidence of ``model``'s
    recipe (``tools.cue_fit.choose_pool`` with the grid's forms), cross-fitted on ``episodes``
    (the training people's reaches, validation reaches included; :func:`cross_fitted_rows`):
    folds of whole people when there are several, so that every row is of a person its model
    never saw; two halves of the reaches for one person, whose reaches then also stand in for
    new people with their displacement scaled by 0.9 and 1.1, as in the inverse-LQR recipe's
    one-person pool. Every reach is also played twice as fast and twice as slow. The served model
    trains on all of them; the pool learns how far the evidence carries to people (or reaches) it
    did not train on. ``fitted``: the cross-fitted models when already trained (trained here
    when None)."""
    if not opts.cues:
        return None, {"how": "off"}
    from intentd.tools.cue_fit import GRID_POOL_FORMS, RIDGE, choose_pool
    from intentd.tools.train import TrainOptions

    episodes = list({id(e): e for e in episodes}.values())
    people = sorted({e.subject for e in episodes})
    r = TrainOptions.speed_range
    speeds = (1.0 / r, 1.0, r)
    tempo = f", as they are and {r:g} times faster and slower"
    if len(people) > 1:
        sizes: tuple[float, ...] = ()
        source = (f"the training people's reaches{tempo}, cross-fitted over {min(len(people), CUE_FOLDS)} folds "
                  f"of whole people ({len(people)} people)")
    else:
        sizes = TrainOptions.stand_in_sizes
        source = (f"the training person's reaches{tempo}, and their displacement scaled by "
                  + ", ".join(f"{k:g}" for k in sizes) + ", cross-fitted by reach")
    report = {"speeds": list(speeds), "sizes": list(sizes), "ridge": RIDGE, "cross_fitted": True,
              "by": "person" if len(people) > 1 else "reach"}
    if not can_cross_fit(episodes):
        return None, {**report, "how": "not fitted: too few reaches to cross-fit"}
    _log(opts, f"fitting the kinematic cues on {len(episodes)} reaches of {source}")
    t0 = time.perf_counter()
    rows, n_groups = cross_fitted_rows(model, dataset, episodes, opts, speeds, sizes, fitted)
    report["rows"] = len(rows)
    # one person's reaches overstate how far the evidence carries to the next person (the
    # inverse-LQR recipe's rule); folds of whole people already measure it
    shrink = opts.model_weight_shrink if len(people) == 1 else 1.0
    cues, report = choose_pool(rows, n_groups, report, source, GRID_POOL_FORMS, model_weight_shrink=shrink,
                               arrival=opts.arrival)
    report["seconds"] = round(time.perf_counter() - t0, 2)
    if "out_of_fold_log_loss" in report:
        oof = report["out_of_fold_log_loss"]
        _log(opts, f"  cues: out-of-fold log loss {oof['pooled']:.4f} pooled against {oof['model']:.4f} alone "
                   f"({report['how']})")
    return cues, report


#: Forecasts the spread is fitted on at most (every k-th of the cross-fitted ones, in order: an
#: even share of the folds, reaches and fractions). The coverage fit's Monte Carlo levels cost
#: about 30 ms a forecast at the evaluation's 30 bisection steps; 480 forecasts put 120 truths in
#: each progress bin and step, and 14 steps resolve each scale to 0.1%, far below those truths'
#: sampling error.
SPREAD_FORECASTS = 480
SPREAD_BISECTIONS = 14


def fit_grid_spread(dataset: Dataset, forecasters: list[tuple[GridGoalModel, list[Episode]]], opts: GridOptions,
                    source: str = ""):
    """Step 9: ``(SpreadCalibration or None, report)``. Each ``(model, reaches)`` of
    ``forecasters`` -- reaches the model never trained on -- forecasts its reaches as the daemon
    serves it (``tools.forecast_eval.grid_prediction``, at ``ServedGridModel.FORECAST_STEP_S``) at
    the forecast evaluation's fractions, and the scales are fitted on all of them
    (``tools.forecast_eval.fit_spread_calibration``, at most :data:`SPREAD_FORECASTS`). None when
    off or with nothing to forecast. ``source`` says where the reaches came from, for the report."""
    if not opts.forecast_spread:
        return None, {"how": "off"}
    if not forecasters:
        return None, {"how": "not fitted: too few reaches to cross-fit"}
    from intentd.daemon.estimation import Smoothing
    from intentd.daemon.model.grid_predictor import ServedGridModel
    from intentd.tools.forecast_eval import (FORECAST_FRACTIONS, fit_spread_calibration, grid_prediction,
                                             horizon_steps, make_queries)

    t0 = time.perf_counter()
    dt = ServedGridModel.FORECAST_STEP_S
    steps = max(horizon_steps(dt))
    cuts = [(model, q) for model, reaches in forecasters
            for q in make_queries(dataset, reaches, FORECAST_FRACTIONS, dt, Smoothing(), steps)]
    if not cuts:
        return None, {"how": "not fitted: no reach long enough to forecast"}
    cuts = cuts[::math.ceil(len(cuts) / SPREAD_FORECASTS)]
    queries = [q for _, q in cuts]
    predictions = [grid_prediction(model, q, steps, dt) for model, q in cuts]
    spread = fit_spread_calibration(queries, predictions, steps, iterations=SPREAD_BISECTIONS,
                                    threads=sweep_jobs(opts.jobs, 4))
    report = {"how": f"fitted on {len(queries)} forecasts of {source}", "fit": spread.fit, "level": spread.level,
              "fractions": list(FORECAST_FRACTIONS), "forecast_step_s": dt, "queries": len(queries),
              "seconds": round(time.perf_counter() - t0, 2)}
    _log(opts, f"forecast spread calibrated on {len(queries)} forecasts of {source} in "
               f"{time.perf_counter() - t0:.1f} s")
    return spread, report


def goal_spacing(dataset: Dataset, episodes: list[Episode]) -> float:
    """Median distance (m) from each goal of the episodes' goal sets to its nearest neighbour in
    its set: the scale the sweep's cells are relative to (8 x :data:`CELL_SIZE` without one)."""
    nearest: list[float] = []
    for name in sorted({e.goal_set for e in episodes}):
        P = np.asarray(dataset.goal_sets[name].positions, dtype=float)
        if len(P) < 2:
            continue
        D = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2)
        np.fill_diagonal(D, np.inf)
        nearest.extend(D.min(axis=1).tolist())
    nearest = [d for d in nearest if d > 0]
    return float(np.median(nearest)) if nearest else 8 * CELL_SIZE


def sweep_grid_settings(dataset: Dataset, kind: str, train_eps: list[Episode], valid_eps: list[Episode],
                        opts: GridOptions) -> GridGoalModel:
    """The cell size and action set chosen by validation on held-out people (step 7).

    Validation reaches: ``valid_eps`` when given (the ``valid`` split; ``intentd eval``'s held-out
    person of each fold), else one training subject held out whole (``held_out_person``; the
    others train). Candidates: the goal spacing over each of ``cell_divisors`` (or the given
    cell / resolution) times ``sweep_actions`` (or the given action set); grids that come out
    the same after the ``max_side`` cap are trained once, and a forward-only candidate that
    cannot express more than :data:`AUTO_ACTIONS_LEFT_OUT` of the training reaches is skipped.
    Each is trained (early stopping and speed weight on the same validation reaches) and scored
    by the served model's mean ``-log P(g* | prefix)`` at ``fractions`` of each validation reach
    (``intentd.tools.train.validation_log_loss``); the lowest is chosen, ties to the earlier (the
    coarser cell, then the smaller action set). When the validation person was taken out of the
    training episodes, the chosen cell and action set are trained once more on all of them (as
    if given explicitly) and that model is served; with a ``valid`` split the chosen candidate
    already trained on all of them and is kept. ``training["grid_sweep"]["served"]`` says which,
    and ``training["seconds"]`` is the whole. With nothing to validate on (one subject, no
    ``valid`` split) the defaults are trained: :data:`CELL_SIZE` and the forward-move rule.
    The candidates train in up to ``opts.jobs`` processes at once (:func:`sweep_jobs`), and their
    scores are compared in plan order, so the choice does not depend on which finishes first.
    """
    from intentd.tools.train import held_out_person

    t0 = time.perf_counter()
    fit_on, score_on = list(train_eps), list(valid_eps)
    source = "the validation split"
    if not score_on:
        fit_on, score_on = held_out_person(train_eps)
        source = "a held-out training subject"
    people = sorted({e.subject for e in score_on} - {e.subject for e in fit_on})
    record: dict = {"cell_divisors": list(opts.cell_divisors), "max_side": opts.max_side,
                    "given": {"cell_m": opts.cell_size, "resolution": None if opts.resolution is None else list(opts.resolution),
                              "actions": None if opts.actions == "auto" else opts.actions}}
    if not score_on:
        model = _fit_grid_model(dataset, kind, train_eps, [], opts)
        record["how"] = "defaults: one subject and no valid split, nothing to validate on"
        record["chosen"] = {"cell_m": round(model.spec.cell_size[0], 6), "shape": list(model.spec.shape),
                            "actions": model.spec.action_set}
        model.training["grid_sweep"] = record
        return finish_grid_model(model, dataset, train_eps, opts)
    spacing = goal_spacing(dataset, fit_on)
    if opts.resolution is None and opts.cell_size is None:
        if not opts.cell_divisors or any(not x > 0 for x in opts.cell_divisors):
            raise ValueError(f"cell divisors must be positive numbers, got {opts.cell_divisors}")
        cells: list[float | None] = [spacing / x for x in sorted(opts.cell_divisors)]
    else:
        cells = [opts.cell_size]
    actions = list(opts.sweep_actions) if opts.actions == "auto" else [opts.actions]
    unknown = [a for a in actions if a not in ACTION_SETS]
    if unknown:
        raise ValueError(f"unknown action sets {unknown}; choose among {sorted(ACTION_SETS)}")
    plan, seen = [], set()
    for a in actions:
        for c in cells:
            spec = lay_grid(dataset, fit_on, dataclasses.replace(opts, cell_size=c, actions=a))
            key = (spec.shape, round(spec.cell_size[0], 9), a)
            if key not in seen:
                seen.add(key)
                plan.append((c, a, spec))
    plan.sort(key=lambda p: (-p[2].cell_size[0], actions.index(p[1])))
    _log(opts, f"{kind} grid sweep: {len(plan)} candidates (goal spacing {100 * spacing:.1f} cm), "
               f"scored on {len(score_on)} reaches of {source}" + (f" ({', '.join(people)})" if people else ""))
    jobs = sweep_jobs(opts.jobs, len(plan))
    tasks = []
    for n, (c, a, spec) in enumerate(plan, 1):
        label = f"{n}/{len(plan)}"
        # in parallel, each progress line says which candidate it is of
        one = dataclasses.replace(opts, cell_size=c, actions=a, log_prefix=f"[{label}] " if jobs > 1 else "")
        max_left_out = AUTO_ACTIONS_LEFT_OUT if len(actions) > 1 and a == "mitra5" else None
        tasks.append((dataset, kind, fit_on, score_on, one, max_left_out, label, spec))
    if jobs > 1:
        _log(opts, f"{kind} grid sweep: {jobs} candidates at a time, each in its own process")
    results = run_jobs(_sweep_candidate, tasks, jobs)
    candidates, best, best_loss = [], None, math.inf
    for (_, _, _, _, one, _, _, spec), (model, loss, seconds, _) in zip(tasks, results):
        row = {"cell_m": round(spec.cell_size[0], 6), "shape": list(spec.shape), "actions": one.actions}
        if model is None:
            row["skipped"] = f"more than {100 * AUTO_ACTIONS_LEFT_OUT:.0f}% of the training reaches need a backward move"
        else:
            row.update(horizon=model.horizon, valid_goal_log_loss=round(loss, 6))
            if loss < best_loss:  # in plan order: ties go to the earlier candidate
                best, best_loss = model, loss
        row["seconds"] = round(seconds, 2)
        candidates.append(row)
    if best is None:
        raise ValueError("no grid candidate could express the training reaches")
    # how the candidates ran: the processes other than this one that trained them (0: all here)
    record["worker_processes"] = len({pid for *_, pid in results} - {os.getpid()})
    record.update(how=f"chosen on {source}" + (" (held-out people)" if people else ""),
                  validation={"episodes": len(score_on), "subjects": people, "fractions": list(opts.fractions)},
                  goal_spacing_m=round(spacing, 6), candidates=candidates,
                  chosen={"cell_m": round(best.spec.cell_size[0], 6), "shape": list(best.spec.shape),
                          "actions": best.spec.action_set, "valid_goal_log_loss": round(best_loss, 6)})
    _log(opts, f"{kind} grid sweep chose {100 * best.spec.cell_size[0]:.2f} cm cells "
               f"({best.spec.shape[0]}x{best.spec.shape[1]}), {best.spec.action_set}: validation goal log loss "
               f"{best_loss:.4f}; {len(plan)} candidates in {time.perf_counter() - t0:.1f} s")
    spread_on = held_out_reaches(best, fit_on, score_on)  # before a retrain: best never saw these people
    if len(fit_on) < len(train_eps):
        # the validation person was taken out of the training episodes: the served model is the
        # chosen settings trained once more on all of them (the explicit-options path), so it
        # keeps that person's reaches
        cell = float(best.spec.cell_size[0])
        served_opts = dataclasses.replace(opts, cell_size=cell, actions=best.spec.action_set)
        _log(opts, f"{kind} grid sweep: retraining {100 * cell:.2f} cm cells, {best.spec.action_set} "
                   f"on all {len(train_eps)} training episodes")
        best = _fit_grid_model(dataset, kind, train_eps, [], served_opts)
        record["served"] = {
            "how": f"retrained on all {len(train_eps)} training episodes with the chosen cell and action set "
                   "(early stopping and speed weight on the training reaches)",
            "episodes": len(train_eps), "cell_m": cell, "shape": list(best.spec.shape),
            "actions": best.spec.action_set, "seconds": best.training["seconds"]}
    else:
        record["served"] = {"how": f"the chosen candidate, trained on all {len(train_eps)} training episodes",
                            "episodes": len(train_eps)}
    seconds = time.perf_counter() - t0
    record["seconds"] = round(seconds, 2)
    best.training["grid_sweep"] = record
    finish_grid_model(best, dataset, list(train_eps) + list(valid_eps), opts, spread_on)
    best.training["actions"] = {"chosen": best.spec.action_set, "how": "grid sweep"}
    best.training["seconds_final_fit"] = best.training["seconds"]
    best.training["seconds"] = round(seconds, 2)
    _log(opts, f"{kind} grid sweep done in {seconds:.1f} s (served: {record['served']['how']})")
    return best


def sweep_jobs(requested: int, candidates: int) -> int:
    """Processes for ``candidates`` sweep trainings: ``requested`` (0: one per core this process
    may run on), never more than there are candidates."""
    if requested < 0:
        raise ValueError(f"jobs must be 0 (one per core) or positive, got {requested}")
    if requested == 0:
        requested = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(requested, candidates))


def run_jobs(fn, tasks: list, jobs: int) -> list:
    """``[fn(t) for t in tasks]``, in up to ``jobs`` worker processes when ``jobs > 1`` (``fn`` a
    module-level function of picklable arguments); the results in the order of ``tasks``."""
    if jobs <= 1 or len(tasks) <= 1:
        return [fn(t) for t in tasks]
    # the workers keep freed memory as this process does (intentd.tools.allocator)
    init = allocator.keep_freed_memory if allocator.is_kept() else None
    with fresh_process_pool(min(jobs, len(tasks)), initializer=init) as pool:
        return list(pool.map(fn, tasks))


def fresh_process_pool(workers: int, initializer=None):
    """A process pool of ``workers`` fresh interpreters (forkserver, else spawn): nothing of this
    process's threads (a Zenoh session, BLAS pools) or of its C heap's settings is inherited."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                               initializer=initializer)


def _fold_model(task) -> GridGoalModel:
    """One cross-fitted model (:func:`cross_fitted_models`), trained in a worker
    process or in this one, BLAS on one thread."""
    dataset, kind, episodes, opts = task
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_grid_model(dataset, kind, episodes, [], opts)


def _sweep_candidate(task) -> tuple[GridGoalModel | None, float | None, float, int]:
    """One sweep candidate, trained and scored: (model or None when skipped, its validation goal
    log loss, seconds, the id of the process that trained it). A module-level function of
    picklable arguments, so that a worker process can run it; BLAS on one thread there too."""
    from intentd.tools.train import validation_log_loss

    dataset, kind, fit_on, score_on, opts, max_left_out, label, spec = task
    kind_label = f"{kind} grid sweep {label}"
    _log(opts, f"{kind_label}: {100 * spec.cell_size[0]:.2f} cm cells, {spec.shape[0]}x{spec.shape[1]}, {opts.actions}")
    t = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        model = _fit_grid_model(dataset, kind, fit_on, score_on, opts, max_left_out=max_left_out)
        loss = None if model is None else validation_log_loss(model, dataset, score_on, opts.fractions)
    seconds = time.perf_counter() - t
    _log(opts, f"{kind_label}: " + ("skipped" if model is None else f"validation goal log loss {loss:.4f}")
         + f" ({seconds:.1f} s)")
    return model, loss, seconds, os.getpid()


def _fit_grid_model(dataset: Dataset, kind: str, train_eps: list[Episode], valid_eps: list[Episode],
                    opts: GridOptions, max_left_out: float | None = None) -> GridGoalModel | None:
    """One training (steps 1-6) at the options' grid; None when ``max_left_out`` is given and more
    than that share of the training reaches cannot end in their goal with its moves (``unwalkable_share``)."""
    t_start = time.perf_counter()
    model = initial_model(kind, dataset, train_eps, opts)
    if max_left_out is not None:
        left_out = unwalkable_share(model, dataset, train_eps)
        if left_out > max_left_out:
            _log(opts, f"  {100 * left_out:.0f}% of the training reaches cannot end in their goal with "
                       f"{model.spec.action_set} moves: skipped")
            return None
    train, dropped = build_batches(model, dataset, train_eps, opts.fractions)
    valid, dropped_valid = build_batches(model, dataset, valid_eps, opts.fractions) if valid_eps else ([], 0)
    n_train = sum(len(b.walks) for b in train)
    _log(opts, f"{kind}: grid {model.spec.shape[0]}x{model.spec.shape[1]} over "
               f"{model.spec.extent[0]:.2f}x{model.spec.extent[1]:.2f} m, horizon {model.horizon}, "
               f"{n_train} training walks ({dropped} left out), "
               f"{sum(len(b.walks) for b in valid)} validation walks ({dropped_valid} left out), objective {opts.objective}")
    _log(opts, "  speed against distance to the end point (Mitra Table 1): per-reach fits averaged | pooled fit")
    for name, row in model.velocity["table"].items():
        _log(opts, f"  {name:>9}: average R^2 {_fmt(row['average_r2'])}, average error "
                   f"{_fmt(row['average_rmse_cm_s'], 2)} cm/s | R^2 {_fmt(row['r2'])}, error {row['rmse_cm_s']:.2f} cm/s")
    history: list = []
    losses: dict[str, float] = {}
    if opts.objective in ("trajectory", "both"):
        optimise(model, train, valid, "trajectory", opts.steps_trajectory, opts, history)
    if opts.objective in ("goal", "both"):
        start_params = [p.copy() for p in model.reward.params]
        start_goal = score(model, train, "goal")
        losses["start_train_goal_loglik"] = start_goal
        optimise(model, train, valid, "goal", opts.steps_goal, opts, history,
                 floor=start_goal if opts.objective == "both" else None)
        if opts.objective == "both" and score(model, train, "goal") < start_goal:
            model.reward.params = start_params  # never end below the trajectory start (Gaurav 3.1)
    if model.speed is not None:
        chosen_on = valid_eps or train_eps
        w, scores = select_speed_weight(model, dataset, chosen_on, opts.fractions, opts.speed_weights)
        model.speed["weight"] = w
        model.clear_cache()
        _log(opts, f"  speed term weight {w:g} (mean log P(goal | prefix) on {'validation' if valid_eps else 'training'} "
                   "reaches: " + ", ".join(f"{k:g}: {v:.3f}" for k, v in scores.items()) + ")")
        losses["speed_weight_score"] = scores[w]
    losses["train_trajectory_loglik"] = score(model, train, "trajectory")
    losses["train_goal_loglik"] = score(model, train, "goal")
    if valid:
        losses["valid_trajectory_loglik"] = score(model, valid, "trajectory")
        losses["valid_goal_loglik"] = score(model, valid, "goal")
    seconds = time.perf_counter() - t_start
    model.training = {
        **model.training,
        "objective": opts.objective,
        "dataset": dataset.name,
        "episodes": {"train": n_train, "train_left_out": dropped, "valid": sum(len(b.walks) for b in valid)},
        "steps": {"trajectory": opts.steps_trajectory if opts.objective != "goal" else 0,
                  "goal": opts.steps_goal if opts.objective != "trajectory" else 0},
        "fractions": list(opts.fractions),
        "lr": opts.lr if opts.lr > 0 else DEFAULT_LR[kind],
        "l2": opts.l2,
        "final_losses": losses,
        "seed": opts.seed,
        "seconds": round(seconds, 2),
    }
    model.clear_cache()
    _log(opts, f"{kind} done in {seconds:.1f} s: " + ", ".join(f"{k} {v:.4f}" for k, v in losses.items()))
    return model


def select_speed_weight(model: GridGoalModel, dataset: Dataset, episodes: list[Episode], fractions,
                        weights) -> tuple[float, dict[float, float]]:
    """The speed term's weight with the best mean ``log P(g* | prefix)`` of the served model
    (lapse included) over ``episodes`` cut at ``fractions`` of their samples; ties go to the
    smaller weight. The walk terms do not depend on the weight, so each episode is scored once."""
    rows = []
    for e, context in zip(episodes, person_rest_kwargs(model, episodes)):
        goals = dataset.goals_of(e)
        _, steps_at, terms, speed = model.episode_terms(e, goals, **context)
        idx = np.round(np.asarray(fractions) * (len(e.t) - 1)).astype(int)
        G = terms.shape[1]
        cum = np.vstack([np.zeros((1, G)), np.cumsum(terms, axis=0)])[steps_at[idx]]
        cum_s = np.vstack([np.zeros((1, G)), np.cumsum(speed, axis=0)])[steps_at[idx]]
        rows.append((cum, cum_s, goals.index(e.goal)))
    scores = {}
    for w in weights:
        total = []
        for cum, cum_s, g in rows:
            joint = cum + w * cum_s
            m = np.max(joint, axis=1, keepdims=True)
            total.extend(joint[:, g] - (m[:, 0] + np.log(np.sum(np.exp(joint - m), axis=1))))
        scores[float(w)] = float(np.mean(total)) if total else -np.inf
    best = max(scores, key=lambda w: (scores[w], -w))
    return best, scores


def split_for_training(dataset: Dataset) -> tuple[list[Episode], list[Episode]]:
    train = dataset.split("train") or list(dataset.episodes)
    return train, dataset.split("valid")


def train_grid(dataset: Dataset, kind: str, args: argparse.Namespace) -> dict:
    """The model-file dict of a grid or MEDIRL model trained on ``dataset`` (``intentd train``)."""
    opts = GridOptions.from_args(args)
    train_eps, valid_eps = split_for_training(dataset)
    return fit_grid_model(dataset, kind, train_eps, valid_eps, opts).to_dict()


def fit_grid(train: list[Episode], dataset: Dataset, kind: str = "grid", objective: str = "both", seed: int = 0,
             valid_episodes: list[Episode] | None = None, **options) -> GridGoalModel:
    """Factory for ``intentd eval``: a trained :class:`GridGoalModel` (a ``GoalPredictor``)."""
    opts = GridOptions(objective=objective, seed=seed, **options)
    return fit_grid_model(dataset, kind, train, valid_episodes or [], opts)


class GridIRLEstimator(BaseEstimator):
    """scikit-learn style wrapper: ``fit(episodes, dataset)`` trains a :class:`GridGoalModel`
    into ``model_`` and returns the estimator; ``predict_proba`` is the model's
    (a ``GoalPredictor``). Options are those of :class:`GridOptions`; ``extent=None`` fits the
    grid to the data (the default)."""

    def __init__(self, kind: str = "grid", objective: str = "both", seed: int = 0,
                 resolution: tuple[int, int] | None = None, extent: tuple[float, float] | None = None,
                 cell_size: float | None = None,
                 speed_bins: int = 1, hidden: tuple[int, ...] = (128, 128, 128, 128),
                 steps_trajectory: int = 30, steps_goal: int = 50, lr: float = 0.0, l2: float = 1e-4,
                 lapse: float = 0.01, anchor: str = "person", cues: bool = True, jobs: int = 1,
                 progress: bool = False):
        self.kind = kind
        self.objective = objective
        self.seed = seed
        self.resolution = resolution
        self.cell_size = cell_size
        self.extent = extent
        self.speed_bins = speed_bins
        self.hidden = hidden
        self.steps_trajectory = steps_trajectory
        self.steps_goal = steps_goal
        self.lr = lr
        self.l2 = l2
        self.lapse = lapse
        self.anchor = anchor
        self.cues = cues
        self.jobs = jobs
        self.progress = progress

    def fit(self, episodes: list[Episode], dataset: Dataset, valid_episodes: list[Episode] | None = None):
        opts = GridOptions(**{k: v for k, v in self.get_params().items() if k != "kind"})
        self.model_ = fit_grid_model(dataset, self.kind, list(episodes), list(valid_episodes or []), opts)
        return self

    def predict_proba(self, episode: Episode, goals, *, prior: np.ndarray | None = None,
                      rest: np.ndarray | None = None) -> np.ndarray:
        return self.model_.predict_proba(episode, goals, prior=prior, rest=rest)
