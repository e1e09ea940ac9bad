"""``intentd bench train``: training time on the synthetic handover set, and the cost of one
goal-likelihood gradient with the one-pass feature accumulation against the per-start reference
(one expected-feature recursion per (episode, fraction, goal) sample, as Algorithm 1 reads).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", type=int, default=1000, help="synthetic handover episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference-samples", type=int, default=300,
                        help="samples timed with the per-start reference (its cost is linear in samples)")
    parser.add_argument("--json", default=None, help="write the results as JSON to this path")


def run(args: argparse.Namespace) -> int:
    from intentd.daemon.model.likelihood import SampleTerms, expected_features, terms_gradient
    from intentd.daemon.model.lqr import dynamics, soft_riccati
    from intentd.tools.synth import synthesise
    from intentd.tools.train import (
        Parameters, TrainOptions, data_scales, make_batch, split_for_training, train_inverse_lqr,
    )

    dataset = synthesise("handover", args.episodes, max(2, args.episodes // 100), args.seed)
    train, valid = split_for_training(dataset)
    opts = TrainOptions(seed=args.seed)
    t0 = time.perf_counter()
    model = train_inverse_lqr(dataset, train, valid, opts)
    total = time.perf_counter() - t0

    # one gradient: one-pass accumulation vs one recursion per start, on the same samples
    batch = make_batch(dataset, train, opts.dt, opts.smoothing)
    params = Parameters.initial(data_scales(batch))
    M, Mf = params.matrices()
    A, B = dynamics(opts.dt)
    cache = soft_riccati(A, B, M, Mf, int(batch.length.max()))
    n_obs = batch.observed_counts(opts.fractions)
    E, F = n_obs.shape
    G = batch.goals.shape[1]
    ep = np.repeat(np.arange(E), F * G)
    n = np.repeat(n_obs.ravel(), G)
    goals = np.broadcast_to(batch.goals[:, None], (E, F, G, 3)).reshape(-1, 3)
    terms = SampleTerms.build(batch, ep, n, goals, batch.length[ep])
    coef = np.random.default_rng(0).normal(size=len(ep)) / len(ep)
    t1 = time.perf_counter()
    reps = 5
    for _ in range(reps):
        terms_gradient(cache, batch, terms, coef)
    one_pass = (time.perf_counter() - t1) / reps
    m = min(args.reference_samples, len(ep))
    t2 = time.perf_counter()
    for i in range(m):
        expected_features(cache, terms.zl[i], int(terms.kl[i]))
        expected_features(cache, terms.z0[i], int(terms.k0[i]))
    per_start = (time.perf_counter() - t2) / m * len(ep)
    result = {
        "benchmark": "train", "episodes": {"train": len(train), "valid": len(valid)},
        "training_seconds": total, "stages_seconds": model.training["seconds"],
        "final_losses": model.training["final_losses"], "gradient_samples": int(len(ep)),
        "gradient_one_pass_s": one_pass, "gradient_per_start_reference_s": per_start,
        "ratio": per_start / one_pass,
    }
    print(f"training ({opts.objective}, {len(train)} train / {len(valid)} valid episodes): {total:.1f} s")
    print(f"one gradient over {len(ep)} (episode, fraction, goal) samples: one-pass {one_pass * 1e3:.1f} ms, "
          f"per-start reference {per_start * 1e3:.0f} ms (extrapolated from {m}), ratio {per_start / one_pass:.0f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
