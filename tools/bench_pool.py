"""``intentd bench pool``: what serving a pooled model costs per sample, beside its base alone.

The same synthetic reaches (minimum-jerk, ``--rate`` Hz, to one of G goals on an arc) are fed
sample by sample, interleaved, to the pooled model's served posterior and to its base model's
(the runtime's calls: ``observe``, the track's states through ``update``, ``probabilities``
read), so both are timed on the same machine state. Reported per goal count: per-sample p50 / p99
/ max / mean of each (most samples are not kept by the reach shape's thinning, so the mean is
what a second of serving costs) and the ratio of the p50s; the first sample of a reach (the reach shape's stream
starts there) p50 and max; the (goal, node) pairs the stream still scores at the reach's end and
its arrays' memory; and what recomputing the reach shape's whole prefix at the reach's end would
cost instead (the batch, :func:`~intentd.daemon.model.reach_shape.prefix_log_likelihood` over
every node: the non-incremental way). Single-threaded numpy is advised for stable figures
(``OMP_NUM_THREADS=1``).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from intentd.daemon.model import reach_shape
from intentd.daemon.model.loader import load_model
from intentd.daemon.model.pooled import PooledGoalModel
from intentd.daemon.model.reach_shape_model import thinned_indices
from intentd.daemon.model.served import served_model


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="pooled model file (`intentd train --kind pooled`)")
    parser.add_argument("--goals", default="4,10,100", help="goal counts to measure (default %(default)s)")
    parser.add_argument("--reaches", type=int, default=10, help="reaches per goal count (default %(default)s)")
    parser.add_argument("--rate", type=float, default=120.0, help="hand samples per second (default %(default)s)")
    parser.add_argument("--duration", type=float, default=0.9, help="seconds per reach (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the results as JSON to this path")


def arc_goals(count: int) -> np.ndarray:
    """(G, 3): goals on a table arc 0.45 m from the start's foot, 0.05 m up."""
    angle = np.linspace(-0.9, 0.9, count)
    return np.stack([0.45 * np.cos(angle), 0.45 * np.sin(angle), np.full(count, 0.05)], axis=1)


def reach(rng, goals: np.ndarray, rate: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    start = np.array([0.05, 0.0, 0.25])
    goal = goals[rng.integers(len(goals))]
    t = 100.0 + np.arange(int(duration * rate)) / rate
    s = np.clip((t - t[0]) / (0.8 * duration), 0, 1)[:, None]
    bump = (64 * s**3 * (1 - s) ** 3) * np.array([0.0, 0.0, 0.04])
    return t, start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5) + bump + rng.normal(0, 0.002, (len(t), 3))


def _timed_sample(posterior, track, t: float, p: np.ndarray) -> float:
    began = time.perf_counter()
    posterior.observe(t, p)
    for _, state in track.push(t, p):
        posterior.update(state)
    posterior.probabilities
    return time.perf_counter() - began


def measure(model: PooledGoalModel, count: int, reaches: int, rate: float, duration: float, rng) -> dict:
    goals = arc_goals(count)
    pooled, base = served_model(model), served_model(model.base)
    pooled_post, base_post = pooled.new_posterior(goals), base.new_posterior(goals)
    pooled_track, base_track = pooled.new_track(), base.new_track()
    each, first = {"pooled": [], "base": []}, []
    pairs, memory, batch = [], [], []
    nodes, spreads = model.shape.habit()
    for _ in range(reaches):
        t, p = reach(rng, goals, rate, duration)
        for post, track in ((pooled_post, pooled_track), (base_post, base_track)):
            track.reset()
            post.reset()
        for i in range(len(t)):
            cost = _timed_sample(pooled_post, pooled_track, t[i], p[i])
            (first if i == 0 else each["pooled"]).append(cost)
            each["base"].append(_timed_sample(base_post, base_track, t[i], p[i]))
        stream = pooled_post.shape.stream
        pairs.append(stream.pairs)
        memory.append(stream.inverse.nbytes + stream.white.nbytes + stream.running.nbytes + stream.weights.nbytes)
        kept = thinned_indices(t, model.shape.sample_period)
        began = time.perf_counter()
        for g in goals:
            reach_shape.prefix_log_likelihood(nodes, t[kept] - t[0], p[kept], p[0], g, spreads,
                                              np.asarray(model.shape.up))
        batch.append(time.perf_counter() - began)

    def us(values, q) -> float:
        return float(np.percentile(values, q) * 1e6)

    row = {"G": count, "nodes": len(nodes), "samples": len(each["pooled"])}
    for name, values in each.items():
        row.update({f"{name}_p50_us": us(values, 50), f"{name}_p99_us": us(values, 99), f"{name}_max_us": us(values, 100),
                    f"{name}_mean_us": float(np.mean(values) * 1e6)})
    row.update(ratio_p50=row["pooled_p50_us"] / row["base_p50_us"], first_p50_us=us(first, 50), first_max_us=us(first, 100),
               pairs_at_end_median=float(np.median(pairs)), pairs_start=count * len(nodes),
               stream_bytes_max=int(max(memory)), batch_at_end_p50_us=us(batch, 50))
    return row


def run(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    if not isinstance(model, PooledGoalModel):
        raise SystemExit(f"intentd bench pool: {args.model} is a {model.kind} model, not a pooled one")
    rng = np.random.default_rng(args.seed)
    counts = [int(g) for g in args.goals.split(",") if g.strip()]
    print(f"{os.cpu_count()} cores; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}; "
          f"{args.reaches} reaches of {args.duration:g} s at {args.rate:g} Hz per goal count; base {model.base.kind}")
    print(f"{'G':>4} {'pooled p50':>11} {'p99':>8} {'max':>8} {'mean':>7} {'base p50':>9} {'p99':>7} {'mean':>6} {'ratio':>6} "
          f"{'first p50':>10} {'max':>8} {'pairs end':>10} {'stream MB':>9} {'batch end':>10}")
    rows = []
    for count in counts:
        row = measure(model, count, args.reaches, args.rate, args.duration, rng)
        rows.append(row)
        print(f"{count:4d} {row['pooled_p50_us']:9.0f}us {row['pooled_p99_us']:6.0f}us {row['pooled_max_us']:6.0f}us "
              f"{row['pooled_mean_us']:5.0f}us {row['base_p50_us']:7.0f}us {row['base_p99_us']:5.0f}us "
              f"{row['base_mean_us']:4.0f}us {row['ratio_p50']:5.2f}x "
              f"{row['first_p50_us']:8.0f}us {row['first_max_us']:6.0f}us "
              f"{row['pairs_at_end_median']:5.0f}/{row['pairs_start']:<5d}"
              f"{row['stream_bytes_max'] / 1e6:8.2f} {row['batch_at_end_p50_us'] / 1e3:8.1f}ms", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"model": str(args.model), "cores": os.cpu_count(), "rows": rows}, indent=2)
                                   + "\n")
    return 0
