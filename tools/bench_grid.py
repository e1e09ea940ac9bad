"""``intentd bench grid``: cost of grid MaxEnt value iteration and of the per-sample posterior
update, vectorised (``daemon.model.grid``, ``grid_predictor``) against a straightforward
loop-based implementation written here, in the same run, on the same inputs.

Default size is Mitra's: a 30 x 30 grid, five forward actions, four goals, horizon 60. The loop
versions compute the same quantities state by state and goal by goal with ``math``; the run
checks that both give the same numbers before it reports their times.

It also reports the cost of a new goal set (features, rewards and one soft value iteration: what
a goal set changed at run time costs, never a refit), of the served hand-path forecast (cold: the
expected walk computed; warm: a state seen before), the per-sample update at 10 and 100 goals
with the kinematic cues pooled in beside the same update without them, with the speed term
(each sample's speed as the least-squares slope over a chord and a share of the reach's time,
the default, beside the chord's two-point difference and over the last 0.1 s),
and the time to train a MEDIRL model with the default options on ``--train-episodes`` synthetic
handover reaches (progress on stderr), twice in fresh processes: keeping freed memory as the
training commands do (``intentd.tools.allocator``), and with the C heap at its defaults.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from intentd.daemon.model.grid import SPEED_CHORD, SPEED_SHARE, GridSpec, soft_value_iteration
from intentd.daemon.model.grid_predictor import GridGoalModel
from intentd.daemon.model.mitra_features import FEATURE_NAMES, FeatureScaler, cell_moments, raw_features
from intentd.daemon.model.reward import LinearReward


# ---------------------------------------------------------------------- loop-based reference
def loop_value_iteration(rewards: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, valid: np.ndarray,
                         horizon: int) -> list:
    """Mitra eq. 6-7 with Python loops over time, goals, states and actions."""
    G, S = rewards.shape
    A = next_state.shape[1]
    r = rewards.tolist()
    mask = goal_mask.tolist()
    nxt = next_state.tolist()
    ok = valid.tolist()
    V = [[[0.0 if mask[g][s] else -math.inf for s in range(S)] for g in range(G)]]
    for _ in range(horizon):
        prev = V[-1]
        cur = []
        for g in range(G):
            row = []
            for s in range(S):
                if mask[g][s]:
                    row.append(0.0)
                    continue
                q = [r[g][nxt[s][a]] + prev[g][nxt[s][a]] for a in range(A) if ok[s][a]]
                m = max(q) if q else -math.inf
                row.append(m + math.log(sum(math.exp(x - m) for x in q)) if m > -math.inf else -math.inf)
            cur.append(row)
        V.append(cur)
    return V


class LoopPosterior:
    """The per-sample update of :class:`GridPosterior` written with loops: cell by floor of the
    projection, forward clamp, greedy fill, one log-policy term per goal from V and r."""

    def __init__(self, model: GridGoalModel, goals: np.ndarray):
        tab = model.tables(goals)
        self.V = tab["V"].tolist()
        self.r = tab["rewards"].tolist()
        self.mask = tab["goal_mask"].tolist()
        self.spec = model.spec
        self.nxt = model.next_state.tolist()
        self.n_valid = model.valid.sum(axis=1).tolist()
        self.K = model.horizon
        self.lapse = model.lapse
        self.G = len(goals)
        self.origin = model.spec.origin.tolist()
        self.lat = model.spec.lateral.tolist()
        self.fwd = model.spec.forward.tolist()
        self.size = model.spec.cell_size
        self.offsets = [(du, dv) for _, du, dv in model.spec.actions]
        self.reset()

    def reset(self) -> None:
        self.cell = None
        self.max_j = -1
        self.steps = 0
        self.ll = [0.0] * self.G

    def _cell(self, p) -> tuple[int, int]:
        d = [p[0] - self.origin[0], p[1] - self.origin[1], p[2] - self.origin[2]]
        u = d[0] * self.lat[0] + d[1] * self.lat[1] + d[2] * self.lat[2]
        v = d[0] * self.fwd[0] + d[1] * self.fwd[1] + d[2] * self.fwd[2]
        nu, nv = self.spec.shape
        return min(max(int(math.floor(u / self.size[0])), 0), nu - 1), min(max(int(math.floor(v / self.size[1])), 0), nv - 1)

    def update(self, p) -> list[float]:
        nu, nv = self.spec.shape
        i, j = self._cell(p)
        self.max_j = max(self.max_j, j)
        j = self.max_j
        if self.cell is None:
            self.cell = (i, j)
        else:
            ci, cj = self.cell
            while (ci, cj) != (i, j):
                here = (ci - i) ** 2 + (cj - j) ** 2
                best, best_a = None, None
                for a, (du, dv) in enumerate(self.offsets):
                    ni, nj = ci + du, cj + dv
                    if 0 <= ni < nu and 0 <= nj < nv:
                        dist = (ni - i) ** 2 + (nj - j) ** 2
                        if best is None or dist < best:
                            best, best_a = dist, a
                if best is None or best >= here:
                    break
                s = cj * nu + ci
                s2 = self.nxt[s][best_a]
                k = max(self.K - self.steps, 1)
                uniform = 1.0 / self.n_valid[s]
                for g in range(self.G):
                    vk = self.V[k][g][s]
                    if self.mask[g][s]:
                        pi = uniform  # arrived: settling motion
                    elif vk == -math.inf:
                        pi = 0.0
                    else:
                        q = self.r[g][s2] + self.V[k - 1][g][s2]
                        pi = math.exp(q - vk) if q > -math.inf else 0.0
                    mixed = (1 - self.lapse) * pi + self.lapse * uniform
                    self.ll[g] += math.log(mixed) if mixed > 0 else -math.inf
                self.steps += 1
                ci, cj = ci + self.offsets[best_a][0], cj + self.offsets[best_a][1]
            self.cell = (ci, cj)
        m = max(self.ll)
        w = [math.exp(x - m) if m > -math.inf else 1.0 for x in self.ll]
        total = sum(w)
        return [x / total for x in w]


# ---------------------------------------------------------------------- the bench
def bench_model(size: tuple[int, int], goals: int, horizon: int, seed: int) -> tuple[GridGoalModel, np.ndarray, np.ndarray]:
    """A model of the requested size with a fixed reward (costs do not depend on training)."""
    rng = np.random.default_rng(seed)
    spec = GridSpec(np.zeros(3), [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], size, (0.02 * size[0], 0.02 * size[1]))
    wu, wv = spec.extent
    goal_pos = np.column_stack([np.linspace(0.15, 0.85, goals) * wu, np.full(goals, 0.9 * wv), np.zeros(goals)])
    start = np.array([0.5 * wu, 0.05 * wv, 0.0])
    states = rng.integers(0, spec.n_states, 2000)
    speed = rng.uniform(0.0, 1.0, 2000)
    moments = cell_moments(spec, states, speed, speed**2, speed**3)
    coef = np.array([-2.0, 1.5, 0.1])
    scaler = FeatureScaler.fit(raw_features(spec, moments, coef, start, goal_pos, 0.1).reshape(-1, len(FEATURE_NAMES)))
    reward = LinearReward(len(FEATURE_NAMES), theta=[1.5, 0.5, -0.3, -0.2], bias=-1.0)
    model = GridGoalModel("grid", spec, reward, start=start, moments=moments, velocity={"coef": coef.tolist()},
                          scaler=scaler, horizon=horizon)
    t = np.linspace(0.0, 1.0, 60)
    reach = start + (goal_pos[0] - start) * (10 * t**3 - 15 * t**4 + 6 * t**5)[:, None]
    reach[:, :2] += rng.normal(0.0, 0.003, (60, 2))
    return model, goal_pos, reach


def _best_time(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def update_cost(model: GridGoalModel, goal_pos: np.ndarray, reach: np.ndarray, repeats: int, samples: int):
    """Per-sample update time (s) of GridPosterior and of LoopPosterior, and their largest difference."""
    post = model.new_posterior(goal_pos)
    loop = LoopPosterior(model, goal_pos)
    diff = 0.0
    for p in reach:
        diff = max(diff, float(np.max(np.abs(post.update(p) - np.array(loop.update(p))))))
    n_reps = max(1, samples // len(reach))

    def replay(update, reset):
        for _ in range(n_reps):
            reset()
            for p in reach:
                update(p)

    t_post = _best_time(lambda: replay(post.update, post.reset), repeats) / (n_reps * len(reach))
    t_loop = _best_time(lambda: replay(loop.update, loop.reset), repeats) / (n_reps * len(reach))
    return t_post, t_loop, diff, n_reps * len(reach), post.steps


def cue_update_cost(model: GridGoalModel, goal_pos: np.ndarray, reach: np.ndarray, repeats: int,
                    samples: int) -> tuple[float, float]:
    """Per-sample update time (s) of the served posterior without and with kinematic cues pooled
    into its evidence (the default of a trained model), timed side by side on the same reach."""
    from intentd.daemon.model.cues import CUE_FEATURES, CueWeights

    cues = CueWeights(model_weight=0.8, coef=tuple(np.linspace(-1.0, 1.0, len(CUE_FEATURES))),
                      model_weight_travelled=0.2, coef_travelled=tuple(np.linspace(0.5, -0.5, len(CUE_FEATURES))))
    pooled = GridGoalModel.from_dict({**model.to_dict(), "cues": cues.to_dict()})
    plain_s, pooled_s = (_replay_cost(m, goal_pos, reach, repeats, samples) for m in (model, pooled))
    return plain_s, pooled_s


def speed_update_cost(model: GridGoalModel, goal_pos: np.ndarray, reach: np.ndarray, repeats: int,
                      samples: int) -> tuple[float, float, float]:
    """Per-sample update time (s) of the served posterior with the speed term (Mitra eq. 10-11),
    each sample's speed the slope over a chord and a share of the reach's time (the default), the
    chord's two-point difference, and over the last 0.1 s, side by side on the reach followed by
    as long a rest at its end (jitter only: where a chord and a share look back furthest)."""
    rng = np.random.default_rng(1)
    still = reach[-1] + np.column_stack([rng.normal(0.0, 0.002, (len(reach), 2)), np.zeros(len(reach))])
    replay = np.vstack([reach, still])
    knots = np.linspace(0.0, 1.5, 31)
    speed = {"knots": knots.tolist(), "mean": (1.5 * np.sin(np.pi * np.minimum(knots, 1.0)) + 0.1).tolist(),
             "sd": [0.2] * len(knots), "weight": 0.5, "lapse": 0.2}
    base = {**model.to_dict(), "speed": speed}
    share = GridGoalModel.from_dict({**base, "grid": {**base["grid"], "speed_chord": SPEED_CHORD,
                                                      "speed_share": SPEED_SHARE}})
    chord = GridGoalModel.from_dict({**base, "grid": {**base["grid"], "speed_chord": SPEED_CHORD}})
    window = GridGoalModel.from_dict(base)
    share_s, chord_s, window_s = (_replay_cost(m, goal_pos, replay, repeats, samples) for m in (share, chord, window))
    return share_s, chord_s, window_s


def _replay_cost(model: GridGoalModel, goal_pos: np.ndarray, reach: np.ndarray, repeats: int, samples: int) -> float:
    """Seconds per sample of the served posterior's update, the reach (at 30 Hz) replayed until
    ``samples`` updates are timed; the best of ``repeats``."""
    t = np.arange(len(reach)) / 30.0
    n_reps = max(1, samples // len(reach))
    post = model.new_posterior(goal_pos)

    def replay():
        for _ in range(n_reps):
            post.reset()
            for i, p in enumerate(reach):
                post.update(p, t[i])

    return _best_time(replay, repeats) / (n_reps * len(reach))


def forecast_cost(model: GridGoalModel, goal_pos: np.ndarray, reach: np.ndarray, repeats: int) -> tuple[float, float]:
    """Mean seconds of a served forecast (30 steps with covariances) at each cell step of the
    reach: cold (the expected walks computed) and warm (the same states again)."""
    from intentd.daemon.model.grid_predictor import ServedGridModel

    served = ServedGridModel(model)
    post = served.new_posterior(goal_pos)
    t = np.arange(len(reach)) / 30.0
    cold, n = 0.0, 0
    for i, p in enumerate(reach):
        before = post.steps
        post.update((t[i], tuple(p)))
        if post.steps > before:
            t0 = time.perf_counter()
            post.forecast(30, with_cov=True)
            cold += time.perf_counter() - t0
            n += 1
    warm = _best_time(lambda: post.forecast(30, with_cov=True), repeats)
    return cold / max(n, 1), warm


def training_time(episodes: int, seed: int, **options) -> dict:
    """Seconds of one MEDIRL training on synthetic handover reaches (85% train, 15% validation)
    at :data:`CELL_SIZE` cells and Mitra's forward moves unless ``options`` say otherwise: the
    default training's validation sweep trains one such model per candidate grid."""
    return _timed_training(episodes, seed, **options)[0]


def _timed_training(episodes: int, seed: int, **options) -> tuple[dict, list[np.ndarray]]:
    """:func:`training_time`'s figures and the trained reward's parameters."""
    from intentd.tools.synth import synthesise
    from intentd.tools.train_grid import CELL_SIZE, GridOptions, fit_grid_model

    options = {"cell_size": CELL_SIZE, "actions": "mitra5", **options}

    data = synthesise("handover", episodes, max(2, episodes // 60), seed)
    eps = list(data.episodes)
    n_valid = max(1, int(round(0.15 * len(eps))))
    t0 = time.perf_counter()
    model = fit_grid_model(data, "medirl", eps[n_valid:], eps[:n_valid], GridOptions(seed=seed, **options))
    seconds = time.perf_counter() - t0
    sweep = model.training.get("grid_sweep", {})
    return ({"episodes": episodes, "seconds": seconds, "grid": list(model.spec.shape), "horizon": model.horizon,
             "steps": model.training["steps"], "candidates": len(sweep.get("candidates", [])),
             "chosen": sweep.get("chosen"), "worker_processes": sweep.get("worker_processes", 0),
             "cross_fit_seconds": model.training.get("cross_fitting", {}).get("seconds", 0.0),
             "cue_fit_seconds": model.training.get("cues", {}).get("seconds", 0.0),
             "spread_fit_seconds": model.training.get("forecast_spread", {}).get("seconds", 0.0)},
            [np.array(p) for p in model.reward.params])


def _training_in_fresh_process(task) -> tuple[dict, list[np.ndarray], bool]:
    """One :func:`_timed_training` in a worker process that keeps freed memory or not
    (``intentd.tools.allocator``); whether it kept is the third item."""
    from intentd.tools.allocator import is_kept, keep_freed_memory

    episodes, seed, keep, options = task
    if keep:
        keep_freed_memory()
    row, params = _timed_training(episodes, seed, **options)
    return row, params, is_kept()


def allocator_times(episodes: int, seed: int, **options) -> tuple[dict, dict]:
    """The same training timed in two fresh processes, one after the other: the C heap at its
    defaults, then keeping freed memory as the training commands do
    (:func:`intentd.tools.allocator.keep_freed_memory`). Returns (kept, defaults) rows;
    ``defaults["same_parameters"]`` says whether the two trained the same reward to the last
    bit (the setting changes no arithmetic), ``defaults["ratio"]`` is its seconds over the
    kept run's."""
    from intentd.tools.train_grid import fresh_process_pool

    out = []
    for keep in (False, True):  # one process each, so neither inherits the other's heap
        with fresh_process_pool(1) as pool:
            out.append(pool.submit(_training_in_fresh_process, (episodes, seed, keep, options)).result())
    (defaults, p_default, _), (kept, p_kept, was_kept) = out
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(p_default, p_kept))
    kept["heap_kept"] = was_kept
    defaults.update(same_parameters=diff == 0.0, max_abs_parameter_difference=diff,
                    ratio=defaults["seconds"] / kept["seconds"])
    return kept, defaults


def _after_training(row: dict) -> str:
    """What a timed training spent after the reward's: the cross-fitted models' trainings, the
    cue pool's fit and the forecast spread's."""
    return (f"the cross-fitted models {row.get('cross_fit_seconds', 0):.1f} s, the cue pool "
            f"{row.get('cue_fit_seconds', 0):.1f} s, the forecast spread {row.get('spread_fit_seconds', 0):.1f} s")


def sweep_times(episodes: int, seed: int, jobs: tuple[int, ...], **options) -> list[dict]:
    """The default training (the validation sweep of cell size and action set, then the kept
    model) on the same synthetic reaches once per entry of ``jobs`` (processes at a time; 0: one
    per core), so the figures stand side by side in one run; each row says how many processes
    it used and whether it chose what the first row chose (it must: the sweep's result does
    not depend on how many candidates train at once)."""
    from intentd.tools.train_grid import sweep_jobs

    rows = []
    for j in jobs:
        t = training_time(episodes, seed, cell_size=None, actions="auto", jobs=j, **options)
        rows.append({**t, "jobs": j, "processes": sweep_jobs(j, t["candidates"])})
    for row in rows:
        row["same_choice"] = row["chosen"] == rows[0]["chosen"]
        row["ratio"] = rows[0]["seconds"] / row["seconds"]
    return rows


def run_bench(size=(30, 30), goals=4, horizon=60, repeats=3, samples=600, seed=0,
              scaling: tuple[int, ...] = (), train_episodes: int = 0, train_options: dict | None = None,
              sweep_processes: tuple[int, ...] = ()) -> dict:
    model, goal_pos, reach = bench_model(size, goals, horizon, seed)
    r = model.rewards(goal_pos)
    mask = model.goal_mask(goal_pos)
    nxt, valid = model.next_state, model.valid

    V = soft_value_iteration(r, mask, nxt, valid, horizon)
    V_loop = np.array(loop_value_iteration(r, mask, nxt, valid, horizon))
    same = np.isfinite(V) == np.isfinite(V_loop)
    finite = np.isfinite(V)
    vi_diff = float(np.max(np.abs(V[finite] - V_loop[finite]))) if same.all() else math.inf
    t_vec = _best_time(lambda: soft_value_iteration(r, mask, nxt, valid, horizon), repeats)
    t_loop = _best_time(lambda: loop_value_iteration(r, mask, nxt, valid, horizon), max(1, min(repeats, 2)))

    # per-sample update: the reach replayed until `samples` updates are timed
    t_post, t_loop_post, diff, n_samples, n_steps = update_cost(model, goal_pos, reach, repeats, samples)
    t_plain, t_cues = cue_update_cost(model, goal_pos, reach, repeats, samples)
    t_share, t_chord, t_window = speed_update_cost(model, goal_pos, reach, repeats, samples)
    by_goals = []
    for g in scaling:  # how the update cost grows with the number of goals
        m_g, pos_g, reach_g = bench_model(size, g, horizon, seed)
        tv, tl, d, _, _ = update_cost(m_g, pos_g, reach_g, repeats, samples)
        by_goals.append({"goals": g, "vectorised_us": 1e6 * tv, "loop_us": 1e6 * tl, "ratio": tl / tv,
                         "max_abs_difference": d})
    model.clear_cache()
    t_tables = _best_time(lambda: (model.clear_cache(), model.tables(goal_pos)), repeats)
    # a person-anchored model meeting a rest cell it has no tables for (a new person) does the
    # same work for that cell: the detour features, the rewards and one value iteration
    rest_cell = model.spec.centres(model.spec.to_states(reach[:1]) + 1)[0]
    t_rest = _best_time(lambda: (model.clear_cache(), model.tables(goal_pos, rest_cell)), repeats)
    t_cold, t_warm = forecast_cost(model, goal_pos, reach, repeats)
    train, train_defaults = (allocator_times(train_episodes, seed, **(train_options or {})) if train_episodes > 0
                             else (None, None))
    sweeps = sweep_times(train_episodes, seed, sweep_processes, **(train_options or {})) if train_episodes > 0 else []
    return {
        "size": list(size), "actions": model.spec.n_actions, "goals": goals, "horizon": horizon,
        "states": model.spec.n_states,
        "value_iteration": {"vectorised_s": t_vec, "loop_s": t_loop, "ratio": t_loop / t_vec,
                            "max_abs_difference": vi_diff},
        "update": {"vectorised_us": 1e6 * t_post, "loop_us": 1e6 * t_loop_post, "ratio": t_loop_post / t_post,
                   "max_abs_difference": diff, "samples": n_samples, "cell_steps": n_steps},
        "update_with_cues": {"without_us": 1e6 * t_plain, "with_us": 1e6 * t_cues, "ratio": t_cues / t_plain},
        "update_with_speed": {"share_us": 1e6 * t_share, "chord_us": 1e6 * t_chord, "window_us": 1e6 * t_window,
                              "share_ratio": t_share / t_chord, "ratio": t_chord / t_window},
        "update_by_goals": by_goals,
        "goal_set_tables_s": t_tables,
        "new_rest_cell_tables_s": t_rest,
        "forecast": {"cold_ms": 1e3 * t_cold, "warm_ms": 1e3 * t_warm},
        "training": train,
        "training_heap_defaults": train_defaults,
        "training_sweep": sweeps,
    }


def format_table(res: dict) -> str:
    vi, up = res["value_iteration"], res["update"]
    head = (f"grid {res['size'][0]}x{res['size'][1]} ({res['states']} states), {res['actions']} actions, "
            f"{res['goals']} goals, horizon {res['horizon']}")
    rows = [
        ("soft value iteration", f"{1e3 * vi['vectorised_s']:.2f} ms", f"{1e3 * vi['loop_s']:.1f} ms",
         f"{vi['ratio']:.0f}x", f"{vi['max_abs_difference']:.1e}"),
        ("per-sample update", f"{up['vectorised_us']:.1f} us", f"{up['loop_us']:.1f} us",
         f"{up['ratio']:.1f}x", f"{up['max_abs_difference']:.1e}"),
    ]
    widths = [22, 14, 14, 8, 10]
    lines = [head, "",
             "".join(h.ljust(w) for h, w in zip(("", "vectorised", "loops", "ratio", "max |diff|"), widths))]
    lines += ["".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    for row in res.get("update_by_goals", []):
        lines.append("".join(c.ljust(w) for c, w in zip(
            (f"  update, {row['goals']} goals", f"{row['vectorised_us']:.1f} us", f"{row['loop_us']:.1f} us",
             f"{row['ratio']:.1f}x", f"{row['max_abs_difference']:.1e}"), widths)))
    cu = res.get("update_with_cues")
    if cu:
        lines.append(f"per-sample update with the kinematic cues pooled in: {cu['with_us']:.1f} us against "
                     f"{cu['without_us']:.1f} us without, same run ({cu['ratio']:.2f}x)")
    sp = res.get("update_with_speed")
    if sp:
        lines.append(f"per-sample update with the speed term, a reach and a rest: {sp['share_us']:.1f} us with the "
                     f"speed's slope over a chord and a share of the reach (the default), {sp['chord_us']:.1f} us "
                     f"over the chord alone ({sp['share_ratio']:.2f}x), {sp['window_us']:.1f} us over 0.1 s, "
                     f"same run")
    lines.append(f"\nnew goal set (features, rewards, value iteration): "
                 f"{1e3 * res['goal_set_tables_s']:.1f} ms")
    if "new_rest_cell_tables_s" in res:
        lines.append(f"new person's rest cell (person anchor: the same, once per rest cell): "
                     f"{1e3 * res['new_rest_cell_tables_s']:.1f} ms")
    fc = res["forecast"]
    lines.append(f"forecast (30 steps, covariances): {fc['cold_ms']:.2f} ms cold, {fc['warm_ms']:.3f} ms warm")
    tr = res.get("training")
    if tr:
        lines.append(f"MEDIRL training, {tr['episodes']} synthetic handover episodes, grid {tr['grid'][0]}x{tr['grid'][1]}, "
                     f"horizon {tr['horizon']}, {tr['steps']['trajectory']} + {tr['steps']['goal']} Adam steps: "
                     f"{tr['seconds']:.1f} s, of which {_after_training(tr)}")
        td = res.get("training_heap_defaults")
        if td:
            lines.append(f"  the same training with the C heap at its defaults (freed memory returned at once): "
                         f"{td['seconds']:.1f} s ({td['ratio']:.2f}x the kept heap's, "
                         + ("the same parameters to the last bit)" if td["same_parameters"] else
                            f"parameters differ by up to {td['max_abs_parameter_difference']:.1e})")
                         + ("" if tr.get("heap_kept") else "; this C library has no such setting, both ran the same"))
    for row in res.get("training_sweep", []):
        chosen = row["chosen"] or {}
        lines.append(f"  default training (sweep of {row['candidates']} grids, then the kept one), "
                     f"{row['processes']} process{'es' if row['processes'] > 1 else ''}: {row['seconds']:.1f} s"
                     f" (of which {_after_training(row)})"
                     f" ({row['ratio']:.2f}x the first row; chose {100 * chosen.get('cell_m', 0):.2f} cm "
                     f"{chosen.get('actions', '?')}{'' if row['same_choice'] else ', NOT the first row choice'})")
    return "\n".join(lines)


def _size(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NxM, got {text!r}") from None
    if a < 2 or b < 2:
        raise argparse.ArgumentTypeError("grid sides must be at least 2")
    return a, b


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=_size, default=(30, 30), help="grid cells, lateral x forward (default 30x30)")
    parser.add_argument("--goals", type=int, default=4, help="number of goals (default 4)")
    parser.add_argument("--horizon", type=int, default=60, help="value-iteration steps (default 60)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repetitions; the best is reported")
    parser.add_argument("--samples", type=int, default=600, help="hand samples per timed update run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scaling", default="10,100", metavar="G,G,...",
                        help="also time the update for these goal counts (default 10,100; '' for none)")
    parser.add_argument("--train-episodes", type=int, default=500,
                        help="time MEDIRL training on this many synthetic reaches (default 500; 0 skips)")
    parser.add_argument("--sweep-jobs", default="1,0", metavar="J,J,...",
                        help="also time the default training (the validation sweep of grids) on the same "
                             "reaches with this many candidates at a time, each a process (0: one per core); "
                             "default 1,0: one after another, then in parallel; '' skips")
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    from intentd.tools.allocator import keep_freed_memory

    keep_freed_memory()  # as the training commands do; the default sweep's rows train here
    if args.goals < 1 or args.horizon < 1 or args.repeats < 1 or args.samples < 1:
        raise SystemExit("intentd bench grid: --goals, --horizon, --repeats and --samples must be positive")
    try:
        scaling = tuple(int(g) for g in args.scaling.split(",") if g.strip())
    except ValueError:
        raise SystemExit(f"intentd bench grid: --scaling expects comma-separated integers, got {args.scaling!r}") from None
    if args.train_episodes < 0:
        raise SystemExit("intentd bench grid: --train-episodes must be >= 0")
    try:
        jobs = tuple(int(j) for j in args.sweep_jobs.split(",") if j.strip())
    except ValueError:
        raise SystemExit(f"intentd bench grid: --sweep-jobs expects comma-separated integers, got {args.sweep_jobs!r}") from None
    if any(j < 0 for j in jobs):
        raise SystemExit("intentd bench grid: --sweep-jobs must be >= 0")
    res = run_bench(args.size, args.goals, args.horizon, args.repeats, args.samples, args.seed, scaling,
                    args.train_episodes, sweep_processes=jobs)
    print(format_table(res))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(res, fh, indent=2)
            fh.write("\n")
    ok = (res["value_iteration"]["max_abs_difference"] < 1e-9 and res["update"]["max_abs_difference"] < 1e-9
          and all(row["max_abs_difference"] < 1e-9 for row in res["update_by_goals"])
          and all(row["same_choice"] for row in res["training_sweep"])
          and (res["training_heap_defaults"] is None or res["training_heap_defaults"]["same_parameters"]))
    return 0 if ok else 1
