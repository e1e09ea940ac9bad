"""``intentd train``: learn the inverse-LQR goal model from a v1 dataset (Gaurav & Ziebart 2019, 4.3).

Objectives: ``trajectory`` (maximum trajectory likelihood, Gaurav eq. 7-8), ``goal`` (maximum goal
likelihood over observed fractions, Theorem 3.2 / Algorithm 1) and ``both`` (trajectory first, then
goal likelihood initialised from it, which guarantees a start no worse than trajectory likelihood:
Gaurav 3.1 and 4.3). Gradients are exact and full-batch (``daemon.model.likelihood``); steps are
Adam with L1 regularisation (Gaurav 4.3: "adaptive learning rate and L1 regularization").

Parameterisation keeps the model well-posed throughout: with ``s`` the typical magnitude of each
entry of ``w = [u; z]`` (from the training data), ``M = S^-1 L L^T S^-1 + eps I`` and
``Mf = Sz^-1 Lf Lf^T Sz^-1`` with ``S = diag(s)`` and lower-triangular factors, so M is positive
definite (its action block too) and Mf positive semi-definite by construction; Adam moves ``L``,
``Lf``. The L1 penalty acts on the scale-free ``L L^T`` and ``Lf Lf^T``. Early stopping keeps the
parameters of the best validation goal log-likelihood (``valid`` split; training episodes when none).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from intentd.daemon.estimation import Smoothing, track_episode
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.likelihood import (
    ReachBatch, goal_objective, goal_objective_hypotheses, trajectory_objective,
)
from intentd.daemon.model.lqr import N_ACTION, N_STATE, N_W, InverseLQR, dynamics, soft_riccati
from intentd.daemon.model.posterior import Evidence, Horizon, Prior
from intentd.daemon.model.cues import DEFAULT_ARRIVAL, Arrival
from intentd.daemon.model.paths import PATH_KINDS, ForecastPath
from intentd.daemon.model.predictor import person_rest_kwargs
from intentd.protocol.dataset import Dataset, Episode
from intentd.tools.cue_fit import ONE_PERSON_MODEL_WEIGHT_SHRINK, check_model_weight_shrink, with_arrival_alone
from intentd.tools.optim import Adam

DEFAULT_DT = 1.0 / 30.0
#: The evidence temperature when no held-out person is available to fit it (one training subject):
#: the median of the temperatures fitted on held-out people in the person-held-out folds of the
#: shared real and synthetic sets (README, "A default model that transfers").
DEFAULT_TEMPERATURE = 0.5
#: The goal spread (m, ``Evidence.goal_spread``) candidates chosen between by the held-out
#: person's log loss, and the value served when no one is held out (one training subject): the
#: median of the spreads chosen on held-out people in the person-held-out folds of the shared
#: real and synthetic sets (README, "The goal spread").
GOAL_SPREAD_CANDIDATES = (0.0, 0.01, 0.02, 0.04, 0.08)
DEFAULT_GOAL_SPREAD = 0.005
#: The spread hedge (``Evidence.spread_hedge``: the probability that a new person's end points
#: scatter by one of the wide spreads) candidates. The held-out person's log loss chooses the
#: largest within ``SPREAD_HEDGE_TOLERANCE`` nats of the lowest: the hedge insures against the
#: next person stopping off the goals, which one held-out person who stops on them cannot show,
#: so a premium below the noise of that loss is paid. With no one held out:
#: ``DEFAULT_SPREAD_HEDGE``, the median of the hedges so chosen in the person-held-out folds
#: (README, "The spread hedge").
SPREAD_HEDGE_CANDIDATES = (0.0, 0.01, 0.05, 0.2)
SPREAD_HEDGE_TOLERANCE = 1e-3
DEFAULT_SPREAD_HEDGE = 0.2
DEFAULT_FRACTIONS = (0.2, 0.35, 0.5, 0.65, 0.8, 1.0)
EPS_M = 1e-6


@dataclass
class TrainOptions:
    objective: str = "both"
    dt: float = DEFAULT_DT
    fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    steps_trajectory: int = 300
    steps_goal: int = 300
    lr: float = 0.03
    l1: float = 1e-4
    validate_every: int = 10
    batch_size: int = 256  # episodes per goal-likelihood step
    seed: int = 0
    smoothing: Smoothing = field(default_factory=Smoothing)
    horizon_mode: str = "hypotheses"
    prior: str = "uniform"  # "uniform" | "distance" (beta fitted on the training set)
    floor: float = 0.0
    duration_model: bool = True  # per-goal horizon prior from a Fitts-like fit of duration on distance
    hypotheses: int = 16  # horizon hypotheses (lengths) of the served model, over the widened range
    speed_range: float = 2.0  # hypotheses cover people this many times faster or slower (Horizon.from_durations)
    tail: str = "stationary"  # Evidence.tail of the served model
    # Within-reach time-scale hypotheses of the served model over [1/speed_range, speed_range]
    # (Horizon.with_time_scales): kept only when they lower the log loss on the held-out person
    # (against the training scale alone); with no held-out person they are kept
    time_scales: int = 3
    # Evidence temperature: None = fitted on the validation episodes when they are other people
    # than the training ones (the only honest place to learn how far one person's evidence carries
    # to the next), else DEFAULT_TEMPERATURE
    temperature: float | None = None
    # Goal spread (Evidence.goal_spread, m): None = chosen among GOAL_SPREAD_CANDIDATES on the
    # held-out person at the served speeds (then the temperature refitted with it), else
    # DEFAULT_GOAL_SPREAD when no one is held out
    goal_spread: float | None = None
    # Spread hedge (Evidence.spread_hedge): None = chosen among SPREAD_HEDGE_CANDIDATES on the
    # held-out person at the served speeds, else DEFAULT_SPREAD_HEDGE when no one is held out
    spread_hedge: float | None = None
    # Kinematic cues pooled with the evidence (daemon/model/cues.py), fitted on the held-out person
    # and kept when they beat the model alone there out of fold; one training person: on their
    # own reaches at the served speeds, cross-fitted; several people and no one held out: none
    cues: bool = True
    # One training person: besides the tempos, their reaches with the displacement from the start
    # scaled by these factors stand in for a new person (stopping short of the goal, running past
    # it) in the cross-fitted cue pool; () = the tempos alone
    stand_in_sizes: tuple[float, ...] = (0.9, 1.1)
    # One training person: the share of the cross-fitted pool's model weight served, the cues
    # refitted to it (cue_fit.ONE_PERSON_MODEL_WEIGHT_SHRINK); 1 = the weight as fitted
    model_weight_shrink: float = ONE_PERSON_MODEL_WEIGHT_SHRINK
    # The reach's end at a goal that the cue pool serves (cues.Arrival); None = never
    arrival: Arrival | None = DEFAULT_ARRIVAL
    # The forecast's mean path (daemon.model.paths.PATH_KINDS): None = the one of lower mixture ADE
    # at 0.5 s on the validation episodes (a held-out person when there is one)
    forecast_path: str | None = None
    progress: bool = True

    def __post_init__(self):
        check_model_weight_shrink(self.model_weight_shrink)


def episode_states(episodes: list[Episode], dt: float, smoothing: Smoothing) -> list[np.ndarray]:
    return [track_episode(e.t, e.hand, dt, smoothing)[1] for e in episodes]


def make_batch(dataset: Dataset, episodes: list[Episode], dt: float, smoothing: Smoothing) -> ReachBatch:
    states = episode_states(episodes, dt, smoothing)
    goals = [dataset.goal_sets[e.goal_set].positions for e in episodes]
    true = [dataset.goal_sets[e.goal_set].index(e.goal) for e in episodes]
    return ReachBatch.build(states, goals, true)


def data_scales(batch: ReachBatch) -> np.ndarray:
    """Typical magnitude of each entry of w = [u; z] over the training set (RMS, floored)."""
    z = []
    for e in range(batch.n_episodes):
        o, T = batch.offset[e], batch.length[e]
        x = batch.states[o:o + T].copy()
        x[:, :3] -= batch.goals[e, batch.true_goal[e]]
        z.append(x)
    z = np.concatenate(z)
    s_z = np.sqrt(np.mean(z ** 2, axis=0))
    s_z = np.maximum(s_z, 1e-3)
    s_z[N_STATE - 1] = 1.0
    return np.concatenate([s_z[3:6], s_z])


class Parameters:
    """``M = S^-1 L L^T S^-1 + eps I``, ``Mf = Sz^-1 Lf Lf^T Sz^-1`` (lower-triangular L, Lf)."""

    def __init__(self, scales: np.ndarray, L: np.ndarray, Lf: np.ndarray):
        self.s = scales
        self.L = np.tril(L)
        self.Lf = np.tril(Lf)

    @classmethod
    def initial(cls, scales: np.ndarray) -> "Parameters":
        # Unit cost on every normalised entry of w, and a final cost on position error: a
        # smooth, goal-directed start from which trajectory likelihood (concave in M) climbs.
        L = np.eye(N_W)
        Lf = np.zeros((N_STATE, N_STATE))
        Lf[:3, :3] = np.sqrt(10.0) * np.eye(3)
        Lf[3:9, 3:9] = np.eye(6)
        return cls(scales, L, Lf)

    @property
    def M_tilde(self):
        return self.L @ self.L.T

    @property
    def Mf_tilde(self):
        return self.Lf @ self.Lf.T

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        si = 1.0 / self.s
        M = si[:, None] * self.M_tilde * si[None, :] + EPS_M * np.eye(N_W)
        szi = si[N_ACTION:]
        Mf = szi[:, None] * self.Mf_tilde * szi[None, :]
        return (M + M.T) / 2, (Mf + Mf.T) / 2

    def chain(self, dM: np.ndarray, dMf: np.ndarray, l1: float) -> tuple[np.ndarray, np.ndarray]:
        """Gradient of ``J - l1 (|L L^T|_1 + |Lf Lf^T|_1)`` with respect to (L, Lf)."""
        si = 1.0 / self.s
        szi = si[N_ACTION:]
        G = si[:, None] * dM * si[None, :] - l1 * np.sign(self.M_tilde)
        Gf = szi[:, None] * dMf * szi[None, :] - l1 * np.sign(self.Mf_tilde)
        G = (G + G.T) / 2
        Gf = (Gf + Gf.T) / 2
        return np.tril(2.0 * G @ self.L), np.tril(2.0 * Gf @ self.Lf)


def horizon_log_prior(horizon: Horizon, batch: ReachBatch) -> np.ndarray:
    """log P(T_h | g) for every training episode and goal, (E, Gmax, H)."""
    first = batch.states[batch.offset, :3]
    if horizon.duration_model is None:
        return np.broadcast_to(np.asarray(horizon.log_prior), batch.goals.shape[:2] + (len(horizon.lengths),))
    d = np.linalg.norm(batch.goals - first[:, None, :], axis=2)  # (E, Gmax)
    lp = horizon.goal_log_prior(d.ravel())  # (H, E*Gmax)
    return lp.T.reshape(d.shape + (len(horizon.lengths),))


def _evaluate(params: Parameters, batch: ReachBatch, objective: str, fractions, k_max: int, dt: float,
              with_grad: bool, horizon: Horizon | None = None):
    """One objective (and gradient) at ``params``. ``goal`` with a hypotheses ``horizon`` is the goal
    likelihood marginalised over reach lengths, as the served posterior computes it."""
    M, Mf = params.matrices()
    A, B = dynamics(dt)
    if objective == "trajectory":
        cache = soft_riccati(A, B, M, Mf, k_max)
        val, dM, dMf = trajectory_objective(cache, M, batch, with_grad)
    elif horizon is not None and horizon.mode == "hypotheses":
        cache = soft_riccati(A, B, M, Mf, max(k_max, max(horizon.lengths)))
        if "log_h" not in batch.terms:
            batch.terms["log_h"] = horizon_log_prior(horizon, batch)
        val, dM, dMf, _ = goal_objective_hypotheses(cache, M, batch, fractions, np.asarray(horizon.lengths),
                                                    batch.terms["log_h"], with_grad)
    else:
        cache = soft_riccati(A, B, M, Mf, k_max)
        val, dM, dMf, _ = goal_objective(cache, M, batch, fractions, with_grad)
    return val, dM, dMf


def _log(progress: bool, msg: str) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


def optimise(params: Parameters, train: ReachBatch, valid: ReachBatch, objective: str, steps: int,
             opts: TrainOptions, history: list, horizon: Horizon | None = None) -> Parameters:
    """Adam on one objective; returns the parameters with the best validation goal log-likelihood."""
    k_max = int(max(train.length.max(), valid.length.max()))
    adam = Adam([params.L, params.Lf], opts.lr)
    best = (-np.inf, params)
    t0 = time.perf_counter()
    # Fixed mini-batch shards (a seeded partition), visited in turn: the stochastic steps of
    # Gaurav 4.3 at a fraction of the full-batch cost, with their SampleTerms built once each.
    n_shards = max(1, int(np.ceil(train.n_episodes / opts.batch_size))) if objective == "goal" else 1
    if n_shards > 1:
        order = np.random.default_rng(opts.seed).permutation(train.n_episodes)
        shards = [train.subset(np.sort(part)) for part in np.array_split(order, n_shards)]
    else:
        shards = [train]
    for step in range(steps + 1):
        if step % opts.validate_every == 0 or step == steps:
            v, _, _ = _evaluate(params, valid, "goal", opts.fractions, k_max, opts.dt, False, horizon)
            if v > best[0]:
                best = (v, params)
        if step == steps:
            break
        val, dM, dMf = _evaluate(params, shards[step % n_shards], objective, opts.fractions, k_max, opts.dt,
                                 True, horizon)
        gL, gLf = params.chain(dM, dMf, opts.l1)
        L, Lf = adam.step([params.L, params.Lf], [gL, gLf])
        history.append({"objective": objective, "step": step, "train": val})
        params = Parameters(params.s, L, Lf)
        if step % 25 == 0:
            _log(opts.progress, f"  {objective:>10} step {step:4d}/{steps}  train {val: .5f}  "
                                f"best valid goal log-lik {best[0]: .5f}  ({time.perf_counter() - t0:.1f} s)")
    return best[1]


def fit_beta(params: Parameters, batch: ReachBatch, opts: TrainOptions) -> float:
    """The distance-prior coefficient (Gaurav eq. 17) maximising the training goal log-likelihood."""
    from scipy.optimize import minimize_scalar

    M, Mf = params.matrices()
    A, B = dynamics(opts.dt)
    cache = soft_riccati(A, B, M, Mf, int(batch.length.max()))
    n_obs = batch.observed_counts(opts.fractions)
    last = batch.states[batch.offset[:, None] + n_obs - 1][..., :3]  # (E, F, 3)
    dist = np.linalg.norm(last[:, :, None, :] - batch.goals[:, None, :, :], axis=-1)

    def neg(beta):
        return -goal_objective(cache, M, batch, opts.fractions, False, log_prior=-beta * dist)[0]

    res = minimize_scalar(neg, bounds=(0.0, 50.0), method="bounded", options={"xatol": 1e-3})
    return float(res.x)


def time_scaled_episode(episode: Episode, s: float) -> Episode:
    """The same reach played ``s`` times as slowly (``t' = t_0 + s (t - t_0)``, gaze too): the
    validation person as a faster or slower person (time-scale augmentation)."""
    t0 = float(episode.t[0])
    gaze_t = None if episode.gaze_t is None else t0 + s * (episode.gaze_t - t0)
    return replace(episode, t=t0 + s * (episode.t - t0), gaze_t=gaze_t)


def size_scaled_episode(episode: Episode, k: float) -> Episode:
    """The same reach with its displacement from the first sample scaled by ``k``
    (``p' = p_0 + k (p - p_0)``; the timing, the goals and the gaze unchanged): the person as one
    whose reach stops short of the goal (``k < 1``) or runs past it (``k > 1``)."""
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"a size scale must be finite and > 0, got {k!r}")
    start = episode.hand[0]
    return replace(episode, hand=start + k * (episode.hand - start))


def validation_log_loss(model: InverseLQRPredictor, dataset: Dataset, episodes: list[Episode],
                        fractions=DEFAULT_FRACTIONS, speeds=(1.0,)) -> float:
    """Mean log loss of the true goal over ``episodes`` at ``fractions``, replayed through the
    served posterior (what the temperature and the time scales are chosen on), averaged over the
    episodes played at each time scale of ``speeds``."""
    from intentd.tools.metrics import fraction_rows

    fr = np.asarray(fractions, dtype=float)
    person = person_rest_kwargs(model, episodes)  # a person-anchored grid model's rests
    total = 0.0
    for s in speeds:
        for e, context in zip(episodes, person):
            e = e if s == 1.0 else time_scaled_episode(e, s)
            g = dataset.goals_of(e)
            p = model.predict_proba(e, g, **context)[fraction_rows(e.t, fr), g.index(e.goal)]
            total -= float(np.sum(np.log(np.maximum(p, 1e-15))))
    return total / max(1, len(episodes) * len(fr) * len(speeds))


def fit_temperature(model: InverseLQRPredictor, dataset: Dataset, episodes: list[Episode],
                    fractions=DEFAULT_FRACTIONS, with_loss: bool = False, speeds=(1.0,)):
    """The evidence temperature tau in [0.05, 1] minimising the mean log loss of the true goal over
    ``episodes`` at ``fractions`` (temperature scaling, Guo et al. 2017, applied to the per-step
    likelihood: ``Evidence``). Bounded scalar search on log tau; each candidate replays the
    episodes through the served posterior (at each time scale of ``speeds``: ``validation_log_loss``).
    ``with_loss``: ``(tau, that mean log loss)``."""
    from scipy.optimize import minimize_scalar

    def loss(log_tau: float) -> float:
        candidate = model.with_settings(evidence=replace(model.evidence, temperature=float(np.exp(log_tau))))
        return validation_log_loss(candidate, dataset, episodes, fractions, speeds)

    res = minimize_scalar(loss, bounds=(np.log(0.05), 0.0), method="bounded", options={"xatol": 0.02})
    tau = float(np.exp(res.x))
    return (tau, float(res.fun)) if with_loss else tau


def choose_goal_spread(model: InverseLQRPredictor, dataset: Dataset, held_out: list[Episode], opts: TrainOptions,
                       speeds, temperature: float, how: str):
    """The served goal spread (``Evidence.goal_spread``): ``opts.goal_spread`` when given; else, with
    a held-out person (``held_out``), the candidate of :data:`GOAL_SPREAD_CANDIDATES` of lowest
    log loss on their reaches at ``speeds``, at the temperature fitted without it, and then the
    temperature refitted with it (the two soften the same evidence, so the second fit keeps their
    sum right); else :data:`DEFAULT_GOAL_SPREAD`. Returns ``(model, temperature, how, report)``."""
    if opts.goal_spread is not None or not held_out:
        sigma = DEFAULT_GOAL_SPREAD if opts.goal_spread is None else float(opts.goal_spread)
        report = {"value": sigma, "how": "given" if opts.goal_spread is not None else
                  "default (no held-out person to choose on)"}
        return model.with_settings(evidence=replace(model.evidence, goal_spread=sigma)), temperature, how, report
    losses = {}
    for sigma in GOAL_SPREAD_CANDIDATES:
        candidate = model.with_settings(evidence=replace(model.evidence, goal_spread=sigma))
        losses[sigma] = validation_log_loss(candidate, dataset, held_out, opts.fractions, speeds)
    sigma = min(losses, key=losses.get)
    model = model.with_settings(evidence=replace(model.evidence, goal_spread=sigma))
    if sigma > 0 and opts.temperature is None:
        temperature, loss = fit_temperature(model, dataset, held_out, opts.fractions, with_loss=True, speeds=speeds)
        if loss <= losses[sigma]:
            model = model.with_settings(evidence=replace(model.evidence, temperature=temperature))
            how += ", refitted with the goal spread"
        else:  # the bounded search can miss the old optimum; never serve a worse pair
            temperature = model.evidence.temperature
    _log(opts.progress, "goal spread on the held-out person: " + ", ".join(
        f"{s:g} m {v:.4f}" for s, v in losses.items()) + f"; chosen {sigma:g} m")
    return model, temperature, how, {"value": sigma, "how": "chosen on held-out people",
                                     "validation_log_loss": {str(s): v for s, v in losses.items()}}


def choose_spread_hedge(model: InverseLQRPredictor, dataset: Dataset, held_out: list[Episode], opts: TrainOptions,
                        speeds) -> tuple[InverseLQRPredictor, dict]:
    """The served spread hedge (``Evidence.spread_hedge``): ``opts.spread_hedge`` when given; else,
    with a held-out person, the largest candidate of :data:`SPREAD_HEDGE_CANDIDATES` whose log loss
    on their reaches at ``speeds`` is within :data:`SPREAD_HEDGE_TOLERANCE` of the lowest (the
    spread and temperature as chosen before it); else :data:`DEFAULT_SPREAD_HEDGE`. Returns
    ``(model, report)``."""
    def served(eps: float) -> InverseLQRPredictor:
        return model.with_settings(evidence=replace(model.evidence, spread_hedge=eps))

    if opts.spread_hedge is not None or not held_out:
        eps = DEFAULT_SPREAD_HEDGE if opts.spread_hedge is None else float(opts.spread_hedge)
        return served(eps), {"value": eps, "spreads_m": list(model.evidence.hedge_spreads),
                             "how": "given" if opts.spread_hedge is not None else
                             "default (no held-out person to choose on)"}
    losses = {eps: validation_log_loss(served(eps), dataset, held_out, opts.fractions, speeds)
              for eps in SPREAD_HEDGE_CANDIDATES}
    lowest = min(losses.values())
    eps = max(e for e, v in losses.items() if v <= lowest + SPREAD_HEDGE_TOLERANCE)
    _log(opts.progress, "spread hedge on the held-out person: " + ", ".join(
        f"{e:g} {v:.4f}" for e, v in losses.items()) + f"; chosen {eps:g}")
    return served(eps), {"value": eps, "spreads_m": list(model.evidence.hedge_spreads),
                         "how": f"chosen on held-out people (the largest within {SPREAD_HEDGE_TOLERANCE:g} nats "
                                "of the lowest log loss)",
                         "validation_log_loss": {str(e): v for e, v in losses.items()}}


def end_offset_statistic(dataset: Dataset, episodes: list[Episode]) -> dict:
    """The training people's mean squared end-point offset per axis: ``||p_end - g||^2 / 3`` over
    the reaches whose last sample stopped within the adaptation's default radius of a goal, that
    goal being the one it stopped at (the rule a served person's reaches are read by:
    ``TimeScale.offset_lesson``), so the two are comparable."""
    from intentd.daemon.model.adaptation import AdaptationSettings, TimeScale

    reader = TimeScale(AdaptationSettings())
    lessons = [reader.offset_lesson("", g.ids, g.positions, e.hand[-1])
               for e, g in ((e, dataset.goals_of(e)) for e in episodes)]
    squares = [float(np.sum(np.square(v))) for _, v in filter(None, lessons)]
    ms = float(np.mean(squares) / 3.0) if squares else 0.0
    return {"mean_square_per_axis_m2": ms, "reaches": len(squares),
            "rule": "the last sample against the goal it stopped at (within the adaptation's default stop radius)"}


def held_out_person(episodes: list[Episode], index: int | None = None) -> tuple[list[Episode], list[Episode]]:
    """(train, valid) with one subject's episodes held out whole for validation when there are two
    or more subjects, else (episodes, []). The subject: ``index`` into the sorted subjects (modulo
    their number: the evaluation's folds rotate it), or by default the one with the median episode
    count, so neither the largest nor a stray one."""
    counts: dict[str, int] = {}
    for e in episodes:
        counts[e.subject] = counts.get(e.subject, 0) + 1
    if len(counts) < 2:
        return list(episodes), []
    if index is None:
        held = sorted(counts, key=lambda s: (counts[s], s))[len(counts) // 2]
    else:
        held = sorted(counts)[index % len(counts)]
    return [e for e in episodes if e.subject != held], [e for e in episodes if e.subject == held]


def held_out_split(episodes: list[Episode], index: int | None = None) -> tuple[list[Episode], list[Episode]]:
    """(train, valid): one subject held out whole when there are two or more (``held_out_person``,
    ``index`` as there), else every eighth of the episodes (a fixed stride, so the split is
    reproducible and spans the session)."""
    train, valid = held_out_person(episodes, index=index)
    if valid:
        return train, valid
    valid = episodes[3::8] or episodes[:1]
    ids = {e.episode for e in valid}
    return [e for e in episodes if e.episode not in ids], valid


def fit_inverse_lqr(train_episodes: list[Episode], dataset: Dataset, objective: str = "both", seed: int = 0,
                    valid_episodes: list[Episode] | None = None, **options) -> InverseLQRPredictor:
    """Train an inverse-LQR predictor (scikit-learn style factory used by ``intentd eval``). Without
    validation episodes, one training subject is held out for them when there are several
    (``held_out_person``), so early stopping and the temperature are chosen on a new person."""
    opts = TrainOptions(objective=objective, seed=seed, **options)
    if not valid_episodes:
        train_episodes, valid_episodes = held_out_person(train_episodes)
    return train_inverse_lqr(dataset, train_episodes, valid_episodes or train_episodes, opts)


def train_inverse_lqr(dataset: Dataset, train_eps: list[Episode], valid_eps: list[Episode],
                      opts: TrainOptions) -> InverseLQRPredictor:
    if opts.objective not in ("trajectory", "goal", "both"):
        raise ValueError(f"objective must be trajectory, goal or both, got {opts.objective!r}")
    t_start = time.perf_counter()
    train = make_batch(dataset, train_eps, opts.dt, opts.smoothing)
    valid = make_batch(dataset, valid_eps, opts.dt, opts.smoothing)
    _log(opts.progress, f"training on {train.n_episodes} episodes, validating on {valid.n_episodes} "
                        f"(dt {opts.dt:.4f} s, objective {opts.objective})")
    if opts.horizon_mode == "hypotheses":
        first = train.states[train.offset, :3]
        distances = np.linalg.norm(first - train.goals[np.arange(train.n_episodes), train.true_goal], axis=1)
        horizon = Horizon.from_durations(train.length, n_hypotheses=opts.hypotheses,
                                         distances=distances if opts.duration_model else None,
                                         speed_range=opts.speed_range)
    else:
        horizon = Horizon(mode=opts.horizon_mode)
    # The goal objective is the one the served model answers: marginalised over horizon hypotheses
    # when it has them; the seed's known length otherwise (a stationary model is scored as known).
    goal_horizon = horizon if horizon.mode == "hypotheses" else None
    k = int(max(train.length.max(), valid.length.max()))

    def goal_loglik(p: Parameters, batch: ReachBatch) -> float:
        return _evaluate(p, batch, "goal", opts.fractions, k, opts.dt, False, goal_horizon)[0]

    params = Parameters.initial(data_scales(train))
    history: list = []
    losses = {}
    if opts.objective in ("trajectory", "both"):
        params = optimise(params, train, valid, "trajectory", opts.steps_trajectory, opts, history, goal_horizon)
        losses["trajectory_start_goal_loglik"] = goal_loglik(params, train)
    if opts.objective in ("goal", "both"):
        start = params
        params = optimise(params, train, valid, "goal", opts.steps_goal, opts, history, goal_horizon)
        if goal_loglik(params, train) < goal_loglik(start, train):
            params = start  # never end worse than the trajectory-likelihood start (Gaurav 3.1)
    losses["train_trajectory_loglik"] = _evaluate(params, train, "trajectory", opts.fractions, k, opts.dt, False)[0]
    losses["train_goal_loglik"] = goal_loglik(params, train)
    losses["valid_goal_loglik"] = goal_loglik(params, valid)
    beta = fit_beta(params, train, opts) if opts.prior == "distance" else 0.0
    M, Mf = params.matrices()
    k_max = max(horizon.lengths) if horizon.lengths else k
    seconds = time.perf_counter() - t_start
    from intentd.protocol.dataset import dataset_hash

    training = {
        "objective": opts.objective,
        "dataset": dataset.name,
        "dataset_hash": dataset_hash(dataset),
        "episodes": {"train": train.n_episodes, "valid": valid.n_episodes},
        "steps": {"trajectory": opts.steps_trajectory if opts.objective != "goal" else 0,
                  "goal": opts.steps_goal if opts.objective != "trajectory" else 0},
        "fractions": list(opts.fractions),
        "lr": opts.lr,
        "l1": opts.l1,
        "final_losses": losses,
        "seed": opts.seed,
        "seconds": round(seconds, 2),
    }
    model = InverseLQRPredictor(lqr=InverseLQR(M, Mf, opts.dt, k_max=k_max), horizon=horizon,
                                prior=Prior(kind=opts.prior, beta=beta, floor=opts.floor),
                                smoothing=opts.smoothing, training=training, evidence=Evidence(tail=opts.tail))
    new_people = {e.subject for e in valid_eps} - {e.subject for e in train_eps}
    held_out = bool(new_people) and new_people == {e.subject for e in valid_eps}
    scales = ([opts.time_scales, 1] if horizon.mode != "known" and opts.time_scales > 1 and opts.speed_range > 1
              else [1])
    # candidates: the time-scale hypotheses and the training scale alone. The held-out person's
    # reaches as they are and played speed_range times faster and slower (the speeds the model
    # must serve) fit each candidate's temperature and choose between them by that log loss.
    # None held out: the first is kept. One candidate: the temperature on the person as they are
    speeds = ((1.0 / opts.speed_range, 1.0, opts.speed_range) if opts.speed_range > 1 and len(scales) > 1
              else (1.0,))
    choice = []
    for n in scales:
        candidate = model.with_settings(horizon=horizon.with_time_scales(n, opts.speed_range))
        loss = None
        if opts.temperature is not None:
            temperature, how = opts.temperature, "given"
            if held_out and len(scales) > 1:
                loss = validation_log_loss(candidate.with_settings(evidence=Evidence(temperature, opts.tail)),
                                           dataset, valid_eps, opts.fractions, speeds)
        elif held_out:
            temperature, loss = fit_temperature(candidate, dataset, valid_eps, opts.fractions, with_loss=True,
                                                speeds=speeds)
            how = "fitted on held-out people" + (" at the served speeds" if len(speeds) > 1 else "")
        else:
            temperature, how = DEFAULT_TEMPERATURE, "default (no held-out person to fit it on)"
        choice.append((loss, n, candidate, temperature, how))
    best = min(choice, key=lambda c: c[0]) if held_out and len(choice) > 1 else choice[0]
    _, n_scales, model, temperature, how = best
    model = model.with_settings(evidence=Evidence(temperature=temperature, tail=opts.tail))
    model, temperature, how, training["goal_spread"] = choose_goal_spread(
        model, dataset, valid_eps if held_out else [], opts, speeds, temperature, how)
    training["evidence_temperature"] = {"value": temperature, "how": how,
                                        "validation_subjects": sorted(new_people)}
    training["end_offset"] = end_offset_statistic(dataset, train_eps)
    # no held-out person (one training subject): the training people's own reaches, as they are,
    # played speed_range times faster and slower and with their displacement scaled by
    # stand_in_sizes, stand in for a new person (a new tempo, a reach that stops short or runs on:
    # the differences the served model must take), cross-fitted so that the evidence the pool
    # learns to weigh is the model's on reaches it was not trained on. Chosen by training on one
    # person of JoV and of the synthetic handover and testing on the others (README, "One
    # training person" and "Size stand-ins")
    own_speeds = (1.0 / opts.speed_range, 1.0, opts.speed_range) if opts.speed_range > 1 else ()
    # the rule was chosen for one training person; several people validated on a split of their
    # own reaches (``--validate split``) keep the evidence alone, as before
    one_person = len({e.subject for e in train_eps + valid_eps}) == 1
    cues = None
    if opts.cues and held_out:
        from intentd.tools.cue_fit import fit_cues

        _log(opts.progress, f"fitting the kinematic cues on {len(valid_eps)} held-out reaches")
        cues, cue_report = fit_cues(model, dataset, valid_eps, opts.fractions, speeds, arrival=opts.arrival)
    elif opts.cues and own_speeds and one_person:
        from intentd.tools.cue_fit import fit_cues_cross_fitted

        # every reach of the training people (training and validation episodes), not only a
        # validation stride of a few reaches
        own = list({id(e): e for e in train_eps + valid_eps}.values())
        _log(opts.progress, f"fitting the kinematic cues on {len(own)} own reaches, cross-fitted "
                            "(the recipe trained on each half replays the other)")

        def recipe_without_cues(half: list[Episode]) -> InverseLQRPredictor:
            return train_inverse_lqr(dataset, half, half, replace(opts, cues=False, spread_hedge=0.0, progress=False))

        sizes = ", ".join(f"{k:g}" for k in opts.stand_in_sizes)
        cues, cue_report = fit_cues_cross_fitted(
            recipe_without_cues, dataset, own, opts.fractions, own_speeds, sizes=opts.stand_in_sizes,
            source=f"the training people's own reaches (as they are, {opts.speed_range:g} times faster "
                   "and slower" + (f", and their displacement scaled by {sizes}" if sizes else "") + "), cross-fitted",
            model_weight_shrink=opts.model_weight_shrink, arrival=opts.arrival)
    else:
        cue_report = {"how": "off" if not opts.cues else
                      "not fitted: no held-out person" + (" and one speed served" if one_person else
                                                          " (the own-reaches rule is for one training person)")}
    if "out_of_fold_log_loss" in cue_report:
        oof = cue_report["out_of_fold_log_loss"]
        forms = ", ".join(f"{k.removeprefix('pooled, ')} {v:.4f}" for k, v in oof.items() if k.startswith("pooled, "))
        _log(opts.progress, f"  out-of-fold log loss {oof['pooled']:.4f} pooled ({forms}) against {oof['model']:.4f} "
                            f"alone; model weight {cue_report['model_weight'][0]:.3f} "
                            f"+ {cue_report['model_weight'][1]:.3f} rho")
    if opts.cues:  # ``--no-cues`` serves neither cues nor arrival
        cues, cue_report = with_arrival_alone(cues, cue_report, opts.arrival)
    if cues is not None:
        model = model.with_settings(evidence=replace(model.evidence, cues=cues))
    training["cues"] = cue_report
    # the hedge last, on the served model with its cues: it insures against what the training and
    # held-out people cannot show (a new person stopping off the goals), so the pool is fitted on
    # the evidence without it (a hedged evidence on the training person's own reaches left the
    # pool nothing to learn there that carries to the next person: README, "The spread hedge")
    model, training["spread_hedge"] = choose_spread_hedge(model, dataset, valid_eps if held_out else [], opts,
                                                          speeds)
    model, training["forecast_path"] = choose_forecast_path(model, dataset, valid_eps, opts)
    training["time_scales"] = {
        "value": n_scales, "speed_range": opts.speed_range,
        "how": ("chosen on held-out people" if held_out and len(choice) > 1 else
                "default (no held-out person to choose on)" if len(choice) > 1 else "given"),
        "validation_log_loss": {str(c[1]): c[0] for c in choice if c[0] is not None and len(choice) > 1},
        "validation_speeds": list(speeds)}
    seconds = time.perf_counter() - t_start
    training["seconds"] = round(seconds, 2)
    _log(opts.progress, f"done in {seconds:.1f} s: " + ", ".join(f"{k} {v:.4f}" for k, v in losses.items())
         + f"; evidence temperature {temperature:.3f} ({how}); goal spread "
         + f"{model.evidence.goal_spread:g} m ({training['goal_spread']['how']}); spread hedge "
         + f"{model.evidence.spread_hedge:g} ({training['spread_hedge']['how']}); time scales {n_scales} "
         + f"({training['time_scales']['how']}); cues: {cue_report['how']}; forecast path "
         + f"{model.forecast_path.kind} ({training['forecast_path']['how']})")
    return model


def split_for_training(dataset: Dataset, validate: str = "split") -> tuple[list[Episode], list[Episode]]:
    """(train, valid). ``validate="subject"`` (what `intentd train` does by default) with two or
    more subjects among the train and valid episodes: one subject held out whole (``held_out_person``), so early stopping and the
    temperature are chosen on a person the model never saw. Otherwise the split column: the
    ``train`` episodes (all when no episode has a split) and the ``valid`` ones (the training
    episodes again when there are none). Test episodes are never used."""
    train = dataset.split("train") or list(dataset.episodes)
    if validate == "subject":
        fit, held = held_out_person(train + dataset.split("valid"))
        if held:
            return fit, held
    valid = dataset.split("valid") or train
    return train, valid


def choose_forecast_path(model: InverseLQRPredictor, dataset: Dataset, valid_eps: list[Episode],
                         opts: TrainOptions) -> tuple[InverseLQRPredictor, dict]:
    """The served forecast path (``daemon.model.paths``): ``opts.forecast_path`` when given; else
    the kind whose forecast mixture has the lower ADE at 0.5 s, averaged over 20-80% of the
    reach, on ``valid_eps`` (a held-out person when there is one; the training reaches
    otherwise, where neither kind has anything fitted to them but the durations). A horizon
    without lengths has no minimum-jerk timing: the closed loop. Returns the model and the
    report."""
    from intentd.tools.forecast_eval import mixture_ade

    if opts.forecast_path is not None:
        path = ForecastPath(opts.forecast_path)
        return model.with_settings(forecast_path=path), {"value": path.kind, "how": "given"}
    if model.horizon.mode == "stationary" or not valid_eps:
        return model.with_settings(forecast_path=ForecastPath("closed_loop")), {
            "value": "closed_loop", "how": "the only one (no horizon lengths)" if model.horizon.mode == "stationary"
            else "default (no validation episodes)"}
    t0 = time.perf_counter()
    ade = {}
    for kind in PATH_KINDS:
        try:
            ade[kind] = mixture_ade(model.with_settings(forecast_path=ForecastPath(kind)), dataset, valid_eps)
        except ValueError:  # no validation reach long enough to forecast on
            break
    if len(ade) < len(PATH_KINDS):
        return model.with_settings(forecast_path=ForecastPath("closed_loop")), {
            "value": "closed_loop", "how": "default (no validation reach long enough to score)"}
    best = min(ade, key=ade.get)
    how = "chosen on the validation episodes by the mixture's ADE at 0.5 s"
    _log(opts.progress, "forecast path on the validation episodes, mixture ADE at 0.5 s: " + ", ".join(
        f"{k} {100 * v:.2f} cm" for k, v in ade.items()) + f" -> {best} ({time.perf_counter() - t0:.1f} s)")
    return model.with_settings(forecast_path=ForecastPath(best)), {
        "value": best, "how": how, "validation_ade_m": ade, "validation_episodes": len(valid_eps)}


def with_forecast_spread(model: InverseLQRPredictor, dataset: Dataset, train_eps: list[Episode],
                         valid_eps: list[Episode], progress: bool = True) -> InverseLQRPredictor:
    """The model with its forecast covariance calibrated (``daemon.model.spread``): per look-ahead
    step and reach-progress bin, fitted on the validation episodes -- a held-out person when
    there is one -- so that the mixture's 90% region covers 90% of their positions
    (``tools.forecast_eval.fit_spread_coverage``) and the daemon serves a spread that means what
    it says. One training person, calibrated on their own reaches: the scales times
    ``ONE_PERSON_SPREAD_INFLATION`` (``tools.forecast_eval.spread_inflation``), as the next person
    deviates more than they do."""
    from intentd.tools.forecast_eval import fit_model_spread, spread_inflation

    t0 = time.perf_counter()
    inflation = spread_inflation(train_eps, valid_eps)
    spread = fit_model_spread(model, dataset, valid_eps, inflation=inflation)
    new_people = {e.subject for e in valid_eps} - {e.subject for e in train_eps}
    training = {**model.training, "forecast_spread": {
        "how": "fitted on held-out people" if new_people else (
            "fitted on the validation split" + (", times the one-person inflation" if inflation != 1.0 else "")),
        "fit": spread.fit, "level": spread.level, "inflation": inflation,
        "validation_subjects": sorted(new_people), "episodes": len(valid_eps),
        "seconds": round(time.perf_counter() - t0, 2)}}
    _log(progress, f"forecast spread calibrated on {len(valid_eps)} validation episodes in "
         f"{time.perf_counter() - t0:.1f} s" + (f", widened {inflation:g}x (one training person)" if inflation != 1.0 else ""))
    return replace(model, spread=spread, training=training)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="v1 dataset directory")
    parser.add_argument("--out", required=True, help="model file to write (JSON)")
    parser.add_argument("--kind", choices=("inverse-lqr", "grid", "medirl", "pooled"), default="inverse-lqr",
                        help="model kind (default inverse-lqr); pooled: --pool-base stacked with the learnt "
                        "reach shape, each trained by `intentd eval`'s recipe, the weights learnt on the "
                        "validation person (README, \"The reach shape stacked with the model\")")
    from intentd.tools.pooled_predictor import POOL_BASES

    parser.add_argument("--pool-base", choices=POOL_BASES, default="goal_likelihood",
                        help="with --kind pooled: the method stacked with the reach shape (default %(default)s)")
    parser.add_argument("--objective", choices=("trajectory", "goal", "both"), default="both",
                        help="training objective; both = trajectory likelihood, then goal likelihood from it")
    parser.add_argument("--fractions", default=",".join(str(f) for f in DEFAULT_FRACTIONS),
                        help="observed fractions used by the goal-likelihood objective")
    parser.add_argument("--seed", type=int, default=0)
    lqr = parser.add_argument_group("inverse-lqr options")
    lqr.add_argument("--dt", type=float, default=DEFAULT_DT, help="model step in seconds (default 1/30)")
    lqr.add_argument("--steps-trajectory", type=int, default=TrainOptions.steps_trajectory)
    lqr.add_argument("--steps-goal", type=int, default=TrainOptions.steps_goal)
    lqr.add_argument("--lr", type=float, default=TrainOptions.lr, help="Adam step size")
    lqr.add_argument("--batch-size", type=int, default=TrainOptions.batch_size,
                     help="episodes per goal-likelihood step (fixed seeded shards)")
    lqr.add_argument("--l1", type=float, default=TrainOptions.l1, help="L1 weight on the normalised M and Mf")
    lqr.add_argument("--horizon", choices=("hypotheses", "stationary", "known"), default="hypotheses",
                     help="how the served model treats the unknown reach length")
    lqr.add_argument("--hypotheses", type=int, default=TrainOptions.hypotheses,
                     help="number of horizon hypotheses (reach lengths) with --horizon hypotheses")
    lqr.add_argument("--validate", choices=("subject", "split"), default="subject",
                     help="validation episodes: one held-out subject when there are two or more (default), "
                     "or the dataset's valid split")
    lqr.add_argument("--speed-range", type=float, default=TrainOptions.speed_range,
                     help="horizon hypotheses hold for people this many times faster or slower than in training")
    lqr.add_argument("--time-scales", type=int, default=TrainOptions.time_scales,
                     help="within-reach time-scale hypotheses over [1/speed-range, speed-range] (1 = off); "
                     "kept only when they lower the held-out person's log loss")
    lqr.add_argument("--tail", choices=("stationary", "hold"), default=TrainOptions.tail,
                     help="steps past a horizon hypothesis: the stationary policy (default) or the seed's rule (it dies)")
    lqr.add_argument("--temperature", type=float, default=None,
                     help="evidence temperature in (0, 1]; default: fitted on held-out people when the "
                     f"validation episodes are other people, else {DEFAULT_TEMPERATURE}")
    lqr.add_argument("--goal-spread", type=float, default=None, metavar="M",
                     help="sigma (m) of the end-point offset the evidence is marginalised over (0 = off); "
                     f"default: chosen on held-out people among {', '.join(f'{x:g}' for x in GOAL_SPREAD_CANDIDATES)}, "
                     f"else {DEFAULT_GOAL_SPREAD}")
    lqr.add_argument("--spread-hedge", type=float, default=None, metavar="EPS",
                     help="probability in [0, 1) that a person's end points scatter by 2-8 cm instead of the "
                     f"goal spread (0 = off); default: the largest of "
                     f"{', '.join(f'{x:g}' for x in SPREAD_HEDGE_CANDIDATES)} within {SPREAD_HEDGE_TOLERANCE:g} nats "
                     f"of the lowest held-out log loss, else {DEFAULT_SPREAD_HEDGE}")
    lqr.add_argument("--no-cues", action="store_true",
                     help="serve the model's evidence alone, without the arrival either (default: pooled with "
                          "kinematic cues fitted on the held-out person when that beats the evidence alone there)")
    lqr.add_argument("--stand-in-sizes", default=",".join(f"{k:g}" for k in TrainOptions.stand_in_sizes),
                     metavar="K,K", help="one training person: the cue pool also learns on their reaches with the "
                     "displacement from the start scaled by these factors (\"\" = none; default %(default)s)")
    lqr.add_argument("--prior", choices=("uniform", "distance"), default="uniform")
    lqr.add_argument("--floor", type=float, default=0.0, help="uniform share mixed into every posterior")
    lqr.add_argument("--smoothing", choices=("default", "none"), default="default")
    parser.add_argument("--model-weight-shrink", type=float, default=TrainOptions.model_weight_shrink, metavar="KAPPA",
                        help="every kind, one training person: the share in (0, 1] of the cue pool's fitted weight on "
                        "the model's evidence that is served, the cues refitted to it (1 = as fitted; default %(default)s)")
    parser.add_argument("--no-arrival", action="store_true",
                        help="every kind: never hold the belief where the hand stopped at a goal (default: the "
                        "cue pool holds it from the first stop within 0.2 m of a goal, the stopping point "
                        "weighing the goals; README, \"Arrival\")")
    lqr.add_argument("--forecast-path", choices=PATH_KINDS, default=None,
                     help="the forecast's mean path to each goal (default: the one of lower mixture ADE at "
                     "0.5 s on the validation episodes; daemon/model/paths.py, README \"The hand-path forecast\")")
    parser.add_argument("--no-forecast-spread", action="store_true",
                        help="serve the forecast's own covariance, uncalibrated (default: calibrated on "
                             "held-out reaches, daemon/model/spread.py: the validation episodes; for grid "
                             "and MEDIRL without a validation person, the cue pool's cross-fitted reaches)")
    lqr.add_argument("--quiet", action="store_true", help="no progress output")
    try:
        from intentd.tools.train_grid import add_grid_arguments
    except ImportError:  # the grid models are optional
        return
    add_grid_arguments(parser.add_argument_group("grid / medirl options"))


def parse_numbers(text: str, option: str, what: str, valid, allow_empty: bool = False) -> tuple[float, ...]:
    """Comma-separated numbers of a command-line option, each ``valid``; SystemExit naming
    ``option`` and ``what`` it takes otherwise."""
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = None
    if values is None or (not values and not allow_empty) or not all(valid(v) for v in values):
        raise SystemExit(f"{option}: comma-separated numbers {what}")
    return values


def parse_fractions(text: str) -> tuple[float, ...]:
    return parse_numbers(text, "--fractions", "in (0, 1]", lambda f: 0 < f <= 1)


def parse_sizes(text: str) -> tuple[float, ...]:
    return parse_numbers(text, "--stand-in-sizes", "> 0", lambda k: math.isfinite(k) and k > 0, allow_empty=True)


def parse_share(value: float, option: str, lower_open: bool) -> float:
    """A command-line option's number, checked to lie in (0, 1] (``lower_open``) or [0, 1);
    SystemExit naming ``option`` otherwise."""
    if not ((0 < value <= 1) if lower_open else (0 <= value < 1)):
        raise SystemExit(f"{option}: a number in {'(0, 1]' if lower_open else '[0, 1)'}, got {value:g}")
    return value


def run(args: argparse.Namespace) -> int:
    from intentd.protocol.dataset import read_dataset
    from intentd.protocol.modelfile import write_model_file
    from intentd.tools.allocator import keep_freed_memory

    keep_freed_memory()  # a grid training reuses its freed temporaries' pages

    parse_share(args.model_weight_shrink, "--model-weight-shrink", True)
    dataset = read_dataset(args.data)
    if args.kind == "pooled":
        from intentd.tools.pooled_predictor import train_pooled

        model = train_pooled(dataset, args.pool_base, args.validate, args.seed,
                             progress=None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True)))
        write_model_file(args.out, model.to_dict())
        print(json.dumps({"out": args.out, "kind": "pooled", **{k: model.training[k] for k in
                                                               ("method", "weights", "valid_log_loss")}}))
        return 0
    if args.kind in ("grid", "medirl"):
        from intentd.tools.train_grid import train_grid

        model = train_grid(dataset, args.kind, args)
        write_model_file(args.out, model)
        print(f"wrote {args.out}")
        return 0
    train_eps, valid_eps = split_for_training(dataset, args.validate)
    opts = TrainOptions(objective=args.objective, dt=args.dt, fractions=parse_fractions(args.fractions),
                        steps_trajectory=args.steps_trajectory, steps_goal=args.steps_goal, lr=args.lr,
                        l1=args.l1, seed=args.seed, batch_size=args.batch_size,
                        smoothing=Smoothing() if args.smoothing == "default" else Smoothing(filter="none"),
                        horizon_mode=args.horizon, hypotheses=args.hypotheses, prior=args.prior, floor=args.floor,
                        speed_range=args.speed_range, tail=args.tail, temperature=args.temperature,
                        time_scales=args.time_scales, goal_spread=args.goal_spread,
                        spread_hedge=None if args.spread_hedge is None else
                        parse_share(args.spread_hedge, "--spread-hedge", False), cues=not args.no_cues,
                        stand_in_sizes=parse_sizes(args.stand_in_sizes), model_weight_shrink=args.model_weight_shrink,
                        arrival=None if args.no_arrival else DEFAULT_ARRIVAL, forecast_path=args.forecast_path,
                        progress=not args.quiet)
    model = train_inverse_lqr(dataset, train_eps, valid_eps, opts)
    if not args.no_forecast_spread:
        model = with_forecast_spread(model, dataset, train_eps, valid_eps, progress=not args.quiet)
    write_model_file(args.out, model.to_dict())
    print(json.dumps({"out": args.out, **model.training["final_losses"], "seconds": model.training["seconds"]}))
    return 0
