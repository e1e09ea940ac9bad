"""Fitting the pool of a model's evidence (inverse LQR; grid and MEDIRL) and the kinematic cues
on a held-out person.

The served posterior (``intentd.daemon.model.cues``) is

    log P(g | s) = (w_0 + w_1 rho) log L(g) + (c + rho d) . f(g) + log prior(g) - (normaliser)

This module replays a held-out person's reaches through the model as served without cues,
collects ``log L``, ``f``, ``rho`` (capped at ``RHO_MAX``) and the model's own log prior at fixed fractions of each reach (played at
each of the served speeds, as the temperature is fitted, and for one training person also with the
reach's size scaled), and minimises the mean log loss of the
true goal plus a ridge ``lam / 2 sum_k (s_k c_k)^2 + (t_k d_k)^2`` on the cue weights in
standardised units (``s_k``, ``t_k`` the spreads of ``f_k`` and ``rho f_k``): a conditional logit
with the model's log evidence as one more feature, and its product with ``rho`` another (McFadden
1974), their weights bounded below by 0. Gradient (``pool_loss``), with ``e_rg = p_rg - y_rg``:

    dL/dw_0 = mean_r sum_g e_rg log L_rg,   dL/dw_1 = mean_r rho_r sum_g e_rg log L_rg,
    dL/dc = mean_r sum_g e_rg f_rg + lam s^2 c,   dL/dd = mean_r rho_r sum_g e_rg f_rg + lam t^2 d

Which pool is served is chosen out of fold (two folds over the held-out person's reaches, each
fitted on one and scored on the other): the model alone, the pool with constant cue weights
(``d = 0``), or the pool whose cue weights move with ``rho``, and for a grid model also the pool
whose evidence weight is held in [0, 1] (``GRID_POOL_FORMS``); the lowest log loss wins.

With one training person the pool learns on their own reaches, cross-fitted
(``fit_cues_cross_fitted``), where the model's evidence is as good as it will ever be; its
weights are then served shrunk, ``kappa (w_0, w_1)``, the cue weights refitted to them
(``choose_pool``'s ``model_weight_shrink``): a prior on how far one person's model carries to
the next, chosen by training on one person of JoV and of the synthetic handover and scoring the
others (README, "Evidence shrink").
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize
from scipy.special import logsumexp

from intentd.daemon.estimation import track_episode
from intentd.daemon.model.cues import CUE_FEATURES, RHO_MAX, Arrival, CueTrack, CueWeights
from intentd.protocol.dataset import Dataset, Episode

__all__ = ["ONE_PERSON_MODEL_WEIGHT_SHRINK", "PoolRows", "pool_rows", "grid_pool_rows", "pool_loss", "fit_pool", "fit_cues", "check_model_weight_shrink",
           "fit_cues_cross_fitted", "choose_pool", "with_arrival_alone", "POOL_FORMS", "GRID_POOL_FORMS", "PoolForm", "feature_spread"]

RIDGE = 1e-2
#: One training person: the share of the cross-fitted pool's fitted model weight that is served
#: (``choose_pool``'s ``model_weight_shrink``), for the inverse-LQR and the grid and MEDIRL
#: recipes alike. Chosen among 1, 0.5, 0.25, 0.1 and 0 by the mean log loss at 20-80% of the
#: reach of one-person trainings (each of JoV's four participants and synthetic handover
#: subjects s01, s03, s05, s07), each scored on every other person of its set: 0.25 was the
#: lowest for both kinds (README, "Evidence shrink").
ONE_PERSON_MODEL_WEIGHT_SHRINK = 0.25


class PoolRows:
    """Per row r (a partial reach): ``loglik`` (G_r,), ``features`` (G_r, F), ``offset`` (G_r,)
    (the model's own log prior), ``rho`` and the true goal's index. Goal sets may differ in size,
    so the rows are stacked per goal-set size."""

    def __init__(self):
        self.by_size: dict[int, list[list]] = {}

    def add(self, loglik: np.ndarray, features: np.ndarray, offset: np.ndarray, rho: float, true: int,
            group: int) -> None:
        if not (np.all(np.isfinite(loglik)) and np.all(np.isfinite(offset))):
            return  # a hypothesis set the reach outlived (tail "hold"): not a row the pool can score
        rows = self.by_size.setdefault(len(loglik), [[], [], [], [], [], []])
        for bucket, value in zip(rows, (loglik, features, offset, min(rho, RHO_MAX), true, group)):
            bucket.append(value)

    def arrays(self, groups: set[int] | None = None):
        """``[(L (R, G), F (R, G, K), O (R, G), rho (R,), y (R,)), ...]`` per goal-set size,
        optionally only the rows of ``groups``."""
        out = []
        for rows in self.by_size.values():
            keep = np.array([groups is None or g in groups for g in rows[5]], dtype=bool)
            if keep.any():
                out.append(tuple(np.asarray(b)[keep] for b in rows[:5]))
        return out

    def __len__(self) -> int:
        return sum(len(r[4]) for r in self.by_size.values())


def stand_ins(episodes: list[Episode], speeds=(1.0,), sizes=()):
    """``(i, reach)`` for reach i of ``episodes`` played at every speed of ``speeds`` (times as
    slow), then as it is timed with its displacement from the start scaled by each factor of
    ``sizes``: the variants the pool learns on, variant by variant."""
    from intentd.tools.train import size_scaled_episode, time_scaled_episode

    for s in speeds:
        for index, e in enumerate(episodes):
            yield index, (e if s == 1.0 else time_scaled_episode(e, s))
    for k in sizes:
        for index, e in enumerate(episodes):
            yield index, (e if k == 1.0 else size_scaled_episode(e, k))


def pool_rows(model, dataset: Dataset, episodes: list[Episode], fractions, speeds=(1.0,),
              groups: list[int] | None = None, out: PoolRows | None = None, sizes=()) -> PoolRows:
    """Replay ``episodes`` (each at every speed of ``speeds``, and as it is timed with its
    displacement from the start scaled by each factor of ``sizes``) through ``model`` served
    without cues; the rows at ``fractions`` of each reach, added to ``out`` (a new ``PoolRows`` by
    default). ``group`` = ``groups[i]`` for episode i and every variant of it, by default its index
    (for folds: a reach and its stand-ins stay on one side)."""
    from intentd.tools.metrics import fraction_rows

    plain = model.with_settings(evidence=replace(model.evidence, cues=None))
    out = PoolRows() if out is None else out
    groups = list(range(len(episodes))) if groups is None else groups
    fr = np.asarray(fractions, dtype=float)
    for index, e in stand_ins(episodes, speeds, sizes):
        goals = dataset.goals_of(e)
        true = goals.index(e.goal)
        _, states, due = track_episode(e.t, e.hand, plain.dt, plain.smoothing)
        post = plain.new_posterior(goals.positions)
        track = CueTrack()
        wanted = Counter(int(r) for r in fraction_rows(e.t, fr))  # a row per fraction, as scored
        fed = 0
        # the served posterior reads the cues when its belief is formed (GoalPosterior.observe):
        # at its first read-out, and at every sample that completes a state, each sample
        # observed before its states; predict_proba reads the belief after every sample
        for i in range(len(e.t)):
            track.push(e.t[i], e.hand[i])
            if i == 0 or fed < due[i]:
                read = (track.features(goals.positions), track.travelled(goals.positions))
            while fed < due[i]:
                post.update(states[fed])
                fed += 1
            for _ in range(wanted.get(i, 0)):
                out.add(post.log_likelihood, read[0], post.log_prior, read[1], true, groups[index])
    return out


def grid_pool_rows(model, dataset: Dataset, episodes: list[Episode], fractions, speeds=(1.0,), sizes=(),
                   groups: list[int] | None = None, out: PoolRows | None = None) -> PoolRows:
    """:func:`pool_rows` for a grid or MEDIRL model (``GridGoalModel``): its own log evidence
    (``log_evidence``, the cues apart) and the cues after the sample each fraction's row reads,
    every variant of reach i in group ``groups[i]`` (default i). A person-anchored model
    hears each person's rest as served (``running_rests`` over ``episodes`` in order; neither a
    tempo nor a size changes a reach's first sample)."""
    from intentd.daemon.model.predictor import person_rest_kwargs
    from intentd.tools.metrics import fraction_rows

    out = PoolRows() if out is None else out
    groups = list(range(len(episodes))) if groups is None else groups
    fr = np.asarray(fractions, dtype=float)
    rests = person_rest_kwargs(model, episodes)
    for index, e in stand_ins(episodes, speeds, sizes):
        goals = dataset.goals_of(e)
        true = goals.index(e.goal)
        evidence = model.log_evidence(e, goals, **rests[index])
        offset = np.zeros(len(goals.ids))  # the grid model's own prior is uniform
        track = CueTrack()
        wanted = Counter(int(r) for r in fraction_rows(e.t, fr))
        for i in range(len(e.t)):
            track.push(e.t[i], e.hand[i])
            for _ in range(wanted.get(i, 0)):
                out.add(evidence[i], track.features(goals.positions), offset,
                        track.travelled(goals.positions), true, groups[index])
    return out


def feature_spread(data, travelled: bool = False) -> np.ndarray:
    """The spread of each cue feature (and with ``travelled`` of each ``rho f_k`` after them)."""
    f = np.concatenate([F.reshape(-1, F.shape[-1]) for _, F, *_ in data])
    if travelled:
        rf = np.concatenate([(rho[:, None, None] * F).reshape(-1, F.shape[-1]) for _, F, _, rho, _ in data])
        f = np.concatenate([f, rf], axis=1)
    return np.maximum(f.std(axis=0), 1e-6)


def pool_loss(theta: np.ndarray, data, spread: np.ndarray, lam: float = RIDGE) -> tuple[float, np.ndarray]:
    """Mean log loss of the true goal under ``theta = [w_0, w_1, c]`` (or ``[w_0, w_1, c, d]``,
    ``spread`` then of length 2K) over every row, plus the ridge, and its gradient (module
    docstring)."""
    K = len(CUE_FEATURES)
    w0, w1, c = float(theta[0]), float(theta[1]), np.asarray(theta[2:2 + K])
    travelled = len(theta) == 2 + 2 * K
    d_coef = np.asarray(theta[2 + K:]) if travelled else None
    n = sum(len(y) for *_, y in data)
    loss, grad = 0.0, np.zeros_like(theta, dtype=float)
    for L, F, O, rho, y in data:
        z = (w0 + w1 * rho)[:, None] * L + F @ c + O  # (R, G)
        if travelled:
            z = z + rho[:, None] * (F @ d_coef)
        logp = z - logsumexp(z, axis=1, keepdims=True)
        r = np.arange(len(y))
        loss -= float(logp[r, y].sum())
        e = np.exp(logp)
        e[r, y] -= 1.0  # p - onehot
        dL = (e * L).sum(axis=1)
        grad[0] += float(dL.sum())
        grad[1] += float(dL @ rho)
        per_row = np.einsum("rg,rgk->rk", e, F)
        grad[2:2 + K] += per_row.sum(axis=0)
        if travelled:
            grad[2 + K:] += rho @ per_row
    loss, grad = loss / n, grad / n
    sc = spread * np.asarray(theta[2:])
    loss += 0.5 * lam * float(sc @ sc)
    grad[2:] += lam * spread * sc
    return loss, grad


def fit_pool(data, spread: np.ndarray, lam: float = RIDGE, tempered: bool = False,
             model_weights: tuple[float, float] | None = None) -> np.ndarray:
    """``theta = [w_0, w_1, c]`` (``[w_0, w_1, c, d]`` when ``spread`` has 2K entries) minimising
    :func:`pool_loss` from the model alone (1, 0, 0); L-BFGS-B with w_0, w_1 >= 0. ``tempered``:
    the evidence may be softened, never sharpened (``0 <= w_0 <= 1``, ``w_1 = 0``).
    ``model_weights``: ``(w_0, w_1)`` held where given and the cue weights alone fitted to them
    (``choose_pool``'s ``model_weight_shrink``)."""
    start = _model_alone(len(spread) == 2 * len(CUE_FEATURES))
    if model_weights is not None:
        start[:2] = model_weights
        weights = [(float(w), float(w)) for w in model_weights]
    else:
        weights = [(0.0, 1.0), (0.0, 0.0)] if tempered else [(0.0, None)] * 2
    res = minimize(pool_loss, start, args=(data, spread, lam), jac=True, method="L-BFGS-B",
                   bounds=weights + [(None, None)] * (len(start) - 2), options={"maxiter": 500})
    return res.x


def check_model_weight_shrink(kappa: float) -> float:
    """``kappa`` if it is a share in (0, 1] (the served part of a fitted model weight), else
    ValueError."""
    if not (0.0 < kappa <= 1.0):
        raise ValueError(f"model_weight_shrink must be in (0, 1], got {kappa!r}")
    return kappa


def with_arrival_alone(cues: CueWeights | None, report: dict, arrival: Arrival | None):
    """``(cues, report)`` as fitted, or, where no pool is kept and ``arrival`` is given, the
    evidence alone serving it (``CueWeights.evidence_alone``): the arrival is about where a reach
    ends, not a cue, so whether a pool was kept does not decide it. The report says so."""
    if cues is not None or arrival is None:
        return cues, report
    return CueWeights.evidence_alone(arrival), {**report, "arrival": arrival.to_dict(),
                                                "how": report.get("how", "") + "; the arrival served over the evidence alone"}


def _model_alone(travelled: bool = False) -> np.ndarray:
    theta = np.zeros(2 + len(CUE_FEATURES) * (2 if travelled else 1))
    theta[0] = 1.0
    return theta


@dataclass(frozen=True)
class PoolForm:
    """One form of the pool: cue weights that move with rho (``travelled``), and a model weight
    held in [0, 1] (``tempered``)."""

    travelled: bool = False
    tempered: bool = False


#: The pools compared out of fold: constant cue weights, and cue weights that move with rho.
POOL_FORMS = {"cues": PoolForm(), "cues moving with rho": PoolForm(travelled=True)}
#: A grid model's pools add the tempered one: its evidence, a sum over cell steps, can come out
#: under-confident on half of one person's reaches and confidently wrong on the other half, where
#: a free weight that sharpened it (5x, fitted on one half of Intent_Traj's person B) cost 2.4 nats
#: of out-of-fold log loss against the model alone's 0.74 (README, "Grid MaxEnt IRL and MEDIRL").
GRID_POOL_FORMS = {**POOL_FORMS, "cues, the evidence tempered": PoolForm(tempered=True)}


def fit_cues(model, dataset: Dataset, episodes: list[Episode], fractions, speeds=(1.0,),
             source: str = "held-out people", arrival: Arrival | None = None):
    """``(CueWeights or None, report)``: the pool fitted on ``episodes`` (a held-out person, or
    what ``source`` says they are), kept only if its two-fold out-of-fold log loss is below the
    model alone's; it serves ``arrival`` (``choose_pool``)."""
    rows = pool_rows(model, dataset, episodes, fractions, speeds)
    return choose_pool(rows, len(episodes), {"rows": len(rows), "speeds": list(speeds), "ridge": RIDGE}, source,
                       arrival=arrival)


def fit_cues_cross_fitted(fit_model, dataset: Dataset, episodes: list[Episode], fractions, speeds=(1.0,),
                          source: str = "the training people's own reaches, cross-fitted", sizes=(),
                          model_weight_shrink: float = 1.0, arrival: Arrival | None = None):
    """``fit_cues`` on the training people's own reaches when no one is held out, with every row's
    evidence out of sample: the reaches are split in two (even and odd), ``fit_model(half)`` (the
    model's recipe without cues) is trained on each half and replays the other, so the pool
    learns how far the model's evidence carries to reaches it was not trained on, not how well
    it fits its own training reaches. The out-of-fold choice uses the same two halves. ``sizes``:
    the reaches also replayed with their displacement scaled (``pool_rows``), a person stopping
    short of a goal or running past it. ``model_weight_shrink``: the share of the fitted model
    weight served (``choose_pool``); a person's own reaches, even cross-fitted, cannot show how
    far the evidence carries to the next person. ``arrival``: served by the pool (``choose_pool``)."""
    rows = PoolRows()
    halves = [list(range(0, len(episodes), 2)), list(range(1, len(episodes), 2))]
    for k in range(2):
        if not halves[k] or not halves[1 - k]:
            break
        model = fit_model([episodes[i] for i in halves[k]])
        pool_rows(model, dataset, [episodes[i] for i in halves[1 - k]], fractions, speeds,
                  groups=halves[1 - k], out=rows, sizes=sizes)
    return choose_pool(rows, len(episodes), {"rows": len(rows), "speeds": list(speeds), "sizes": list(sizes),
                                             "ridge": RIDGE, "cross_fitted": True}, source,
                       model_weight_shrink=model_weight_shrink, arrival=arrival)


def choose_pool(rows: PoolRows, n: int, report: dict, source: str, forms: dict[str, PoolForm] = POOL_FORMS,
                model_weight_shrink: float = 1.0, arrival: Arrival | None = None):
    """The pool form of ``forms`` (or none) chosen two-fold out of fold over the groups
    ``0..n-1`` (even and odd) of ``rows``, refitted on all of them: ``(CueWeights or None, report)``.

    ``model_weight_shrink`` (kappa in (0, 1]): the refit's model weights ``(w_0, w_1)`` are
    served as ``kappa (w_0, w_1)``, the cue weights refitted to them (``fit_pool`` with
    ``model_weights``); which form is kept, and whether, is decided on the pools as fitted. The
    report keeps the fitted weights (``model_weight_fitted``) beside the served, and its ``how``
    says so. ``arrival``: the reach's end at a goal the kept pool serves (``cues.Arrival``; not
    fitted: the rows are read as the pool without it); the report records it."""
    check_model_weight_shrink(model_weight_shrink)
    if n < 4 or len(rows) == 0:
        report["how"] = "not fitted: fewer than 4 reaches"
        return None, report
    folds = [set(range(0, n, 2)), set(range(1, n, 2))]
    alone = 0.0
    fused = dict.fromkeys(forms, 0.0)
    for k in range(2):
        train, test = rows.arrays(folds[k]), rows.arrays(folds[1 - k])
        if not train or not test:
            report["how"] = "not fitted: a fold without rows"
            return None, report
        weight = sum(len(y) for *_, y in test)
        for name, form in forms.items():
            spread = feature_spread(train, form.travelled)
            fused[name] += pool_loss(fit_pool(train, spread, tempered=form.tempered), test, spread, 0.0)[0] * weight
        alone += pool_loss(_model_alone(), test, feature_spread(train), 0.0)[0] * weight
    total = sum(len(y) for *_, y in rows.arrays())
    form = min(fused, key=fused.get)
    report["out_of_fold_log_loss"] = {"model": alone / total, "pooled": fused[form] / total,
                                      **{f"pooled, {f}": v / total for f, v in fused.items()}}
    report["form"] = form
    data = rows.arrays()
    spread = feature_spread(data, forms[form].travelled)
    theta = fit_pool(data, spread, tempered=forms[form].tempered)
    if model_weight_shrink != 1.0:
        report["model_weight_fitted"] = [float(theta[0]), float(theta[1])]
        report["model_weight_shrink"] = float(model_weight_shrink)
        theta = fit_pool(data, spread, model_weights=(model_weight_shrink * theta[0], model_weight_shrink * theta[1]))
        source += f", the model weight served x {model_weight_shrink:g}"
    report["model_weight"] = [float(theta[0]), float(theta[1])]
    if fused[form] >= alone:
        report["how"] = "not kept: no better than the model alone out of fold"
        return None, report
    report["how"] = f"fitted on {source}, kept by two-fold validation on them ({form})"
    report["arrival"] = None if arrival is None else arrival.to_dict()
    K = len(CUE_FEATURES)
    return CueWeights(model_weight=float(theta[0]), model_weight_travelled=float(theta[1]),
                      coef=tuple(float(c) for c in theta[2:2 + K]),
                      coef_travelled=tuple(float(c) for c in theta[2 + K:]), arrival=arrival), report
