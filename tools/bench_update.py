"""``intentd bench update``: the cost of one posterior update against recomputation from scratch.

For each goal count G and horizon mode, reaches are fed state by state to ``GoalPosterior.update``
(the daemon's per-sample path: one O(G x H) vectorised step) and, in the same run on the same
states, to a from-scratch recomputation of every goal's (and hypothesis') log-likelihood of the
whole prefix (what a non-incremental implementation pays, growing with the reach). Percentiles are
over individual updates; the ratio column is recomputation p50 / update p50.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np

from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.loader import default_model_path, load_model
from intentd.daemon.model.lqr import log_policy
from intentd.daemon.model.paths import PATH_KINDS, ForecastPath
from intentd.daemon.model.posterior import Evidence, Horizon


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, help="inverse-lqr model file (default: the shipped model)")
    parser.add_argument("--goals", default="4,10,100,1000", help="goal counts to measure")
    parser.add_argument("--modes", default="known,hypotheses,stationary", help="horizon modes to measure")
    parser.add_argument("--reaches", type=int, default=40, help="reaches per configuration")
    parser.add_argument("--length", type=int, default=30, help="states per reach")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the results as JSON to this path")


def synthetic_reaches(rng, n: int, length: int, dt: float) -> list[np.ndarray]:
    from intentd.daemon.estimation import states_from_positions

    out = []
    for _ in range(n):
        goal = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.3, 0.6), 0.0])
        s = np.linspace(0, 1, length)[:, None]
        p = (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5) * goal + rng.normal(scale=0.002, size=(length, 3))
        out.append(states_from_positions(p, dt))
    return out


def recompute_from_scratch(post, X: np.ndarray, n: int) -> np.ndarray:
    """Log-likelihood of the first n states for every goal and hypothesis, recomputed (G,)."""
    lqr, goals = post.lqr, post.goals
    z = X[:n - 1, None, :] - np.pad(goals, ((0, 0), (0, 7)))[None]  # (n-1, G, 10)
    u = np.broadcast_to(X[1:n, None, 3:6], z.shape[:2] + (3,))
    tau = np.arange(n - 1)
    if post.horizon.mode == "stationary":
        st = lqr.stationary
        r = u + z @ st.K.T
        return np.sum(-np.einsum("tgi,ij,tgj->tg", r, st.Huu, r) + 0.5 * st.logdet_Huu, axis=0)
    lengths = post._lengths
    k = lengths[:, None] - 1 - tau[None, :]  # (H, n-1)
    alive = np.all(k >= 1, axis=1)
    c = lqr.cache()
    ll = np.stack([np.sum(log_policy(c, np.broadcast_to(k[h][:, None], z.shape[:2]), z, u), axis=0)
                   if alive[h] else np.full(len(goals), -np.inf) for h in range(len(lengths))])
    a = ll + post._log_h
    m = np.max(a, axis=0)
    return m + np.log(np.sum(np.exp(a - m), axis=0))


def measure(model: InverseLQRPredictor, G: int, mode: str, reaches: list[np.ndarray], rng) -> dict:
    goals = np.column_stack([rng.uniform(-0.4, 0.4, G), rng.uniform(0.3, 0.7, G), rng.uniform(-0.1, 0.1, G)])
    length = len(reaches[0])
    if mode == "known":
        horizon = Horizon("known")
    elif mode == "hypotheses":
        horizon = model.horizon if model.horizon.mode == "hypotheses" else Horizon.from_durations([length] * 5)
    else:
        horizon = Horizon("stationary")
    # the reference below is the seed's recursion (tau = 1, hypotheses die past their length, the
    # training time scale alone); the model's own evidence settings and time scales are timed beside
    # it on the same reaches ("served"), and the served settings without the time scales ("one scale")
    seed_horizon = replace(horizon, time_scales=(1.0,), time_scale_log_prior=(0.0,))
    m = model.with_settings(horizon=seed_horizon, evidence=Evidence(temperature=1.0, tail="hold"))
    post = m.new_posterior(goals, length=length if mode == "known" else None)
    known = length if mode == "known" else None
    served = model.with_settings(horizon=horizon).new_posterior(goals, length=known)
    one_scale = model.with_settings(horizon=seed_horizon).new_posterior(goals, length=known)
    # the served settings without the kinematic cues (the same model when it has none)
    no_cues = model.with_settings(horizon=horizon, evidence=replace(model.evidence, cues=None)).new_posterior(
        goals, length=known)
    # and without the arrival (the same model when it has none)
    cues = model.evidence.cues
    unheld = None if cues is None else cues.without_arrival()
    no_arrival = model.with_settings(horizon=horizon, evidence=replace(model.evidence, cues=unheld)).new_posterior(
        goals, length=known)
    # and without the goal spread's hedge (the same model when it has none)
    no_hedge = model.with_settings(horizon=horizon, evidence=replace(model.evidence, spread_hedge=0.0)).new_posterior(
        goals, length=known)
    # the forecast (30 steps with covariances, as the daemon answers) of each path kind, served
    # settings, at every state of the same reaches; a stationary horizon has the closed loop alone
    paths = ("closed_loop",) if mode == "stationary" else PATH_KINDS
    forecasters = {kind: model.with_settings(horizon=horizon, forecast_path=ForecastPath(kind)).new_posterior(
        goals, length=known) for kind in paths}
    forecast_ns: dict[str, list[int]] = {kind: [] for kind in paths}
    upd, rec, srv, one, bare, unhedged, unheld_t = [], [], [], [], [], [], []
    max_err = 0.0
    for X in reaches:
        for kind, p_ in forecasters.items():
            p_.reset(length=known)
            for k, x in enumerate(X):
                p_.observe(k * model.dt, x[0:3])
                p_.update(x)
                t0 = time.perf_counter_ns()
                p_.forecast(30, with_cov=True)
                forecast_ns[kind].append(time.perf_counter_ns() - t0)
        for p_, out in ((served, srv), (one_scale, one), (no_cues, bare), (no_hedge, unhedged), (no_arrival, unheld_t)):
            p_.reset(length=known)
            for k, x in enumerate(X):
                t0 = time.perf_counter_ns()
                p_.observe(k * model.dt, x[0:3])  # the sample completing the state (the cues' input)
                p_.update(x)
                p_.probabilities
                out.append(time.perf_counter_ns() - t0)
        post.reset(length=length if mode == "known" else None)
        for n in range(1, len(X) + 1):
            t0 = time.perf_counter_ns()
            post.update(X[n - 1])
            p = post.probabilities
            t1 = time.perf_counter_ns()
            upd.append(t1 - t0)
            if n >= 2:
                t2 = time.perf_counter_ns()
                ll = recompute_from_scratch(post, X, n)
                q = np.exp(ll - ll.max())
                q /= q.sum()
                t3 = time.perf_counter_ns()
                rec.append(t3 - t2)
                max_err = max(max_err, float(np.max(np.abs(q - p))))
    u = np.array(upd[len(upd) // 10:]) / 1e3  # drop warm-up
    r = np.array(rec[len(rec) // 10:]) / 1e3
    sv = np.array(srv[len(srv) // 10:]) / 1e3
    sv1 = np.array(one[len(one) // 10:]) / 1e3
    sv0 = np.array(bare[len(bare) // 10:]) / 1e3
    svh = np.array(unhedged[len(unhedged) // 10:]) / 1e3
    sva = np.array(unheld_t[len(unheld_t) // 10:]) / 1e3
    return {"G": G, "mode": mode, "H": int(len(post._lengths)), "update_p50_us": float(np.percentile(u, 50)),
            "served_update_p50_us": float(np.percentile(sv, 50)), "served_evidence": model.evidence.to_dict(),
            "served_time_scales": len(horizon.time_scales), "served_hypotheses": int(len(served._lengths)),
            "served_one_scale_update_p50_us": float(np.percentile(sv1, 50)),
            "served_cues": model.evidence.cues is not None,
            "served_no_cues_update_p50_us": float(np.percentile(sv0, 50)),
            "served_hedge": model.evidence.spread_hedge,
            "served_no_hedge_update_p50_us": float(np.percentile(svh, 50)),
            "served_arrival": cues is not None and cues.arrival is not None,
            "served_no_arrival_update_p50_us": float(np.percentile(sva, 50)),
            "update_p99_us": float(np.percentile(u, 99)), "recompute_p50_us": float(np.percentile(r, 50)),
            "recompute_p99_us": float(np.percentile(r, 99)), "ratio_p50": float(np.percentile(r, 50) / np.percentile(u, 50)),
            "max_abs_diff": max_err,
            "served_forecast_path": model.forecast_path.kind,
            **{f"forecast_{kind}_p50_us": float(np.percentile(np.array(v[len(v) // 10:]) / 1e3, 50))
               for kind, v in forecast_ns.items()}}


def run(args: argparse.Namespace) -> int:
    model = load_model(args.model or default_model_path())
    if model.kind != "inverse-lqr":
        raise SystemExit("bench update measures inverse-lqr models")
    rng = np.random.default_rng(args.seed)
    reaches = synthetic_reaches(rng, args.reaches, args.length, model.dt)
    rows = []
    print(f"served evidence: {model.evidence.to_dict()} (timed beside the seed's settings, same reaches)")
    print(f"time scales served: {model.horizon.time_scales} ('one scale': the served settings with the "
          f"training scale alone, same reaches)")
    print(f"kinematic cues served: {model.evidence.cues is not None} ('no cues': the served settings without "
          f"them, same reaches)")
    print(f"spread hedge served: {model.evidence.spread_hedge:g} ('no hedge': the served settings without it, "
          f"same reaches)")
    cues = model.evidence.cues
    print(f"arrival served: {cues is not None and cues.arrival is not None} ('no arrival': the served settings "
          f"without it, same reaches)")
    print(f"forecast path served: {model.forecast_path.kind} (each path's 30-step forecast with covariances "
          f"timed at every state, same reaches)")
    print(f"{'G':>5} {'mode':>11} {'H':>3} {'update p50':>11} {'p99':>9} {'served p50':>11} {'one scale':>10} "
          f"{'no cues':>10} {'no hedge':>10} {'no arrival':>11} "
          f"{'recompute p50':>14} {'p99':>10} {'ratio':>7} {'max |dp|':>9} {'forecast: closed loop':>22} "
          f"{'min. jerk':>10}")
    for G in (int(x) for x in args.goals.split(",")):
        for mode in args.modes.split(","):
            row = measure(model, G, mode, reaches, rng)
            rows.append(row)
            print(f"{G:5d} {mode:>11} {row['H']:3d} {row['update_p50_us']:9.1f}us {row['update_p99_us']:7.1f}us "
                  f"{row['served_update_p50_us']:9.1f}us {row['served_one_scale_update_p50_us']:8.1f}us "
                  f"{row['served_no_cues_update_p50_us']:8.1f}us {row['served_no_hedge_update_p50_us']:8.1f}us "
                  f"{row['served_no_arrival_update_p50_us']:9.1f}us "
                  f"{row['recompute_p50_us']:12.1f}us {row['recompute_p99_us']:8.1f}us {row['ratio_p50']:6.1f}x "
                  f"{row['max_abs_diff']:9.1e} {row['forecast_closed_loop_p50_us']:20.1f}us "
                  + (f"{row['forecast_minimum_jerk_p50_us']:8.1f}us" if "forecast_minimum_jerk_p50_us" in row
                     else f"{'-':>10}"), flush=True)
    by = {(r["G"], r["mode"]): r for r in rows}
    for mode in args.modes.split(","):
        if (10, mode) in by and (1000, mode) in by:
            print(f"G=1000 / G=10 update p99 ({mode}): "
                  f"{by[(1000, mode)]['update_p99_us'] / by[(10, mode)]['update_p99_us']:.1f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"benchmark": "update", "reaches": args.reaches, "length": args.length, "rows": rows}, f, indent=1)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
