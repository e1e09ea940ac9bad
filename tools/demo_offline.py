"""The offline main job, end to end: synthesise a handover dataset, train the inverse-LQR model by
trajectory likelihood and by goal likelihood, predict the held-out episodes and print accuracy
by observed fraction against the nearest-goal baseline (Gaurav Table 1 layout).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo-offline", help="working directory (dataset, models)")
    parser.add_argument("--episodes", type=int, default=600, help="synthetic episodes")
    parser.add_argument("--subjects", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1, help="seed of the synthetic data (the shipped model used 0)")


def accuracy_table(dataset, episodes, predictors: dict, fractions=FRACTIONS) -> dict[str, list[float]]:
    """Accuracy of each predictor's MAP goal at each fraction of every episode's duration."""
    table = {}
    for name, predict in predictors.items():
        hits = np.zeros((len(episodes), len(fractions)))
        for i, e in enumerate(episodes):
            gs = dataset.goal_sets[e.goal_set]
            P = predict(e, gs)
            frac = (e.t - e.t[0]) / (e.t[-1] - e.t[0])
            for j, f in enumerate(fractions):
                row = np.nonzero(frac <= f + 1e-9)[0][-1]
                hits[i, j] = np.argmax(P[row]) == gs.index(e.goal)
        table[name] = list(100.0 * hits.mean(axis=0))
    return table


def print_table(table: dict[str, list[float]], fractions=FRACTIONS, out=None) -> None:
    out = out or sys.stdout
    print(f"{'accuracy (%)':<28}" + "".join(f"{int(f * 100):>7d}%" for f in fractions), file=out)
    for name, row in table.items():
        print(f"{name:<28}" + "".join(f"{v:8.1f}" for v in row), file=out)


def run(args: argparse.Namespace) -> int:
    from intentd.daemon.model.loader import load_model
    from intentd.tools.synth import synthesise
    from intentd.tools.train import TrainOptions, split_for_training, train_inverse_lqr
    from intentd.protocol.dataset import write_dataset
    from intentd.protocol.modelfile import write_model_file

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print(f"[1/4] synthesising {args.episodes} handover episodes (seed {args.seed})", file=sys.stderr, flush=True)
    dataset = synthesise("handover", args.episodes, args.subjects, args.seed)
    write_dataset(dataset, out / "handover")
    train, valid = split_for_training(dataset)
    test = dataset.split("test")
    models = {}
    for step, objective in ((2, "trajectory"), (3, "both")):
        print(f"[{step}/4] training by {'trajectory' if objective == 'trajectory' else 'goal'} likelihood",
              file=sys.stderr, flush=True)
        model = train_inverse_lqr(dataset, train, valid, TrainOptions(objective=objective, seed=0))
        write_model_file(out / f"model-{objective}.json", model.to_dict())
        models[objective] = model
    print(f"[4/4] predicting {len(test)} held-out episodes", file=sys.stderr, flush=True)
    from intentd.tools.baselines import NearestGoalBaseline

    shipped = load_model()
    nearest = NearestGoalBaseline().fit(train, dataset)
    table = accuracy_table(dataset, test, {
        "nearest goal": nearest.predict_proba,
        "trajectory likelihood": models["trajectory"].predict_proba,
        "goal likelihood": models["both"].predict_proba,
        "shipped default model": shipped.predict_proba,
    })
    print(f"\nheld-out synthetic handover episodes: {len(test)} (hand only, horizon hypotheses, uniform prior)")
    print_table(table)
    print(f"\nfinished in {time.perf_counter() - t0:.0f} s; dataset and models in {out}/")
    return 0
