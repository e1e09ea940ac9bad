"""``intentd predict``: per-sample goal posteriors of a model on a v1 dataset, as CSV.

One row per hand sample per goal: ``episode,t,fraction,goal,probability`` with
``fraction = (t - t_first) / (t_last - t_first)``. The posterior answering a sample has seen every
hand sample up to it (the daemon's per-sample path, run offline).

``--horizon known --smoothing none --prior uniform`` on a dataset sampled exactly at the model's
``dt`` gives exactly the posterior of the inverse-LQR equations (first sample: v = a = 0): the
setting an independent check of the mathematics uses.
"""
from __future__ import annotations

import argparse
import csv
import sys

import numpy as np

from intentd.daemon.model.loader import default_model_path, load_model
from intentd.daemon.model.predictor import person_rest_kwargs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, help="model file (default: the shipped handover model)")
    parser.add_argument("--data", required=True, help="v1 dataset directory")
    parser.add_argument("--out", required=True, help="CSV file to write ('-' for standard output)")
    parser.add_argument("--episodes", choices=("train", "valid", "test", "all"), default="test",
                        help="which split to predict (default test; all = every episode)")
    parser.add_argument("--prior", choices=("model", "uniform", "distance"), default="model",
                        help="goal prior (inverse-lqr): the model's own, uniform, or distance (Gaurav eq. 17)")
    parser.add_argument("--beta", type=float, default=None, help="distance-prior coefficient in 1/m "
                        "(default: the model's)")
    parser.add_argument("--horizon", choices=("model", "known", "hypotheses", "stationary"), default="model",
                        help="reach-length handling (inverse-lqr): the model's, or known = each episode's own length")
    parser.add_argument("--smoothing", choices=("model", "default", "none"), default="model",
                        help="hand smoothing (inverse-lqr): the model's, the default One Euro filter, or none")
    parser.add_argument("--gaze", action="store_true",
                        help="fuse the episodes' gaze as the AFD gaze prior (Mitra eq. 1-2), as the daemon does")
    parser.add_argument("--gaze-viewpoint", metavar="X,Y,Z", default=None,
                        help="with --gaze: the head position used as the eye origin (fixations on gaze "
                        "directions, robust to depth noise); default: none")


def configured_model(args: argparse.Namespace):
    """The model with the run-time settings of ``args`` applied (inverse-lqr only)."""
    model = load_model(args.model or default_model_path())
    overrides = (args.prior != "model", args.horizon != "model", args.smoothing != "model", args.beta is not None)
    if model.kind != "inverse-lqr":
        if any(overrides):
            raise SystemExit(f"--prior/--beta/--horizon/--smoothing apply to inverse-lqr models, not {model.kind}")
        return model
    from intentd.daemon.estimation import NO_SMOOTHING, Smoothing
    from intentd.daemon.model.posterior import Horizon, Prior

    horizon = None
    if args.horizon in ("known", "stationary"):
        horizon = Horizon(mode=args.horizon)
    elif args.horizon == "hypotheses":
        if model.horizon.mode != "hypotheses":
            raise SystemExit("--horizon hypotheses: this model has no horizon hypotheses")
        horizon = model.horizon
    prior = model.prior
    if args.prior != "model" or args.beta is not None:
        kind = prior.kind if args.prior == "model" else args.prior
        beta = args.beta if args.beta is not None else prior.beta
        if kind == "distance" and beta <= 0:
            raise SystemExit("--prior distance needs --beta > 0 (this model has none fitted)")
        prior = Prior(kind=kind, beta=beta, floor=prior.floor)
    smoothing = {"model": None, "default": Smoothing(), "none": NO_SMOOTHING}[args.smoothing]
    return model.with_settings(horizon=horizon, prior=prior, smoothing=smoothing)


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def csv_text(text: str) -> str:
    """An id as a CSV cell a spreadsheet shows as text: one that would start a formula (``=``,
    ``+``, ``-``, ``@``, tab, CR) gets a leading apostrophe (the OWASP CSV-injection rule)."""
    return "'" + text if text.startswith(FORMULA_STARTS) else text


def run(args: argparse.Namespace) -> int:
    from intentd.protocol.dataset import DatasetError, read_dataset
    from intentd.protocol.messages import MAX_ABS_POSITION_M

    try:
        dataset = read_dataset(args.data)
    except DatasetError as exc:  # the file:line problems alone, no traceback
        print(f"intentd predict: invalid dataset {args.data}: {exc}", file=sys.stderr)
        return 2
    for goal_set in dataset.goal_sets.values():
        # the wire protocol's bound on positions: a goal at 1e308 m is finite, but every distance
        # to it overflows, and the probabilities would be NaN
        far = np.abs(np.asarray(goal_set.positions, dtype=float)) > MAX_ABS_POSITION_M
        if far.any():
            row = int(np.argwhere(far)[0][0])
            print(f"intentd predict: invalid dataset {args.data}: goals.csv: goal set {goal_set.name!r}, goal "
                  f"{goal_set.ids[row]!r}: a position beyond {MAX_ABS_POSITION_M:g} m", file=sys.stderr)
            return 2
    model = configured_model(args)
    episodes = dataset.split(args.episodes)
    if not episodes:
        raise SystemExit(f"no episodes in split {args.episodes!r}")
    gaze_options = {}
    if args.gaze_viewpoint is not None:
        try:
            viewpoint = [float(v) for v in args.gaze_viewpoint.split(",")]
        except ValueError:
            viewpoint = []
        if len(viewpoint) != 3 or not np.all(np.isfinite(viewpoint)):
            print(f"intentd predict: --gaze-viewpoint needs X,Y,Z in metres, got {args.gaze_viewpoint!r}", file=sys.stderr)
            return 2
        gaze_options["viewpoint"] = viewpoint
    if args.gaze:
        missing = [e.episode for e in episodes if e.gaze_t is None or len(e.gaze_t) == 0]
        if missing:
            print(f"intentd predict: --gaze: {len(missing)} episode(s) have no gaze samples, e.g. {missing[0]!r}",
                  file=sys.stderr)
            return 2
        from intentd.tools.evaluate import episode_gaze_prior
    out = sys.stdout if args.out == "-" else open(args.out, "w", newline="")
    try:
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["episode", "t", "fraction", "goal", "probability"])
        # a person-anchored grid model hears each person's rest from their reaches so far, in file order
        person = person_rest_kwargs(model, episodes)
        for i, ep in enumerate(episodes):
            goals = dataset.goal_sets[ep.goal_set]
            prior = episode_gaze_prior(ep, goals, **gaze_options) if args.gaze else None
            P = model.predict_proba(ep, goals, prior=prior, **person[i])
            span = ep.t[-1] - ep.t[0]
            frac = (ep.t - ep.t[0]) / span if span > 0 else np.ones_like(ep.t)
            for j in range(len(ep.t)):
                for g, gid in enumerate(goals.ids):
                    writer.writerow([csv_text(ep.episode), repr(float(ep.t[j])), repr(float(frac[j])), csv_text(gid),
                                     repr(float(P[j, g]))])
            if args.out != "-" and (i + 1) % 50 == 0:
                print(f"  {i + 1}/{len(episodes)} episodes", file=sys.stderr, flush=True)
    finally:
        if out is not sys.stdout:
            out.close()
    if args.out != "-":
        print(f"wrote {args.out}: {len(episodes)} episodes", file=sys.stderr)
    return 0
