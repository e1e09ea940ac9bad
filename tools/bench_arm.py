"""``intentd bench arm``: the handover with each arm and IK solver, side by side on the same reaches.

For every (arm, solver) pair the predictive behaviour (fed by the shipped inverse-LQR model,
hand only: :func:`intentd.sim_bridge.handover.predictions_from_model`) runs in simulated time on
the same synthetic handover reaches (``intentd synth``'s ``handover`` scene, seed ``--seed``,
its test split). Printed per pair: handover success and correct-delivery rates, the median
takeover time, the IK wall time per control tick (p50 / p99 over every tick) and the tracking
error |set-point - tool point| after each tick (p50 / p99). The base is ``--robot-base``
(default ``auto``: :func:`intentd.sim_bridge.arms.place_base` over the goals and hand paths).
Figures on a shared 2-core machine vary by tens of percent between runs: compare within a run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arms", default="light,panda", help="arms to compare (default: %(default)s)")
    parser.add_argument("--solvers", default="dls,pink", help="IK solvers to compare (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=20, help="reaches per pair (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=7, help="seed of the synthetic reaches (default: %(default)s)")
    parser.add_argument("--robot-base", default="auto", metavar="X,Y,Z,YAW|auto|default",
                        help="where the arm stands (default: %(default)s; 'default' is each arm's own)")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    from intentd.daemon.model.loader import load_model
    from intentd.sim_bridge.arms import PlacementError, parse_base, place_base
    from intentd.sim_bridge.handover import HandoverConfig, predictions_from_model, run_episode
    from intentd.sim_bridge.human import select_episodes
    from intentd.sim_bridge.robot import Robot, RobotLimits
    from intentd.tools.synth import synthesise

    dataset = synthesise("handover", max(40, int(args.episodes / 0.15) + 1), 8, args.seed)
    episodes = select_episodes(dataset, "test", args.episodes)
    model = load_model(None)
    config = HandoverConfig()
    points = np.concatenate([e.hand for e in episodes] + [dataset.goals_of(e).positions for e in episodes])
    rows = []
    print(f"{len(episodes)} reaches (synthetic handover, seed {args.seed}), {os.cpu_count()} cores", flush=True)
    print(f"{'arm':7} {'ik':5} {'base':26} {'success':>8} {'delivery':>9} {'takeover':>9} "
          f"{'ik p50 us':>10} {'ik p99 us':>10} {'track p50 mm':>13} {'track p99 mm':>13}")
    for arm in args.arms.split(","):
        try:
            base = None if args.robot_base == "default" else parse_base(args.robot_base)
            if base == "auto":
                base = place_base(points, arm)
        except (ValueError, PlacementError) as error:
            print(f"intentd bench arm: {arm}: {error}", file=sys.stderr)
            return 2
        for solver in args.solvers.split(","):
            robot = Robot.load(robot=arm, base=base, limits=RobotLimits(ik_solver=solver))
            original = robot.step_to
            errors: list[float] = []

            def step_to(target, dt=None, _original=original, _errors=errors):
                report = _original(target, dt)
                _errors.append(float(np.linalg.norm(report.setpoint - report.position)))
                return report

            robot.step_to = step_to
            results = []
            t0 = time.perf_counter()
            for e in episodes:
                goals = dataset.goals_of(e)
                source = predictions_from_model(model, goals.ids, goals.positions)
                results.append(run_episode(robot, e.t, e.hand, goals.ids, goals.positions, e.goal, mode="predict",
                                           predictions=source, config=config))
            ik = np.asarray(robot.ik_tick_s) * 1e6
            took = [r.handover_time for r in results if r.handover_time is not None]
            row = {
                "arm": arm, "ik": solver, "base": robot.base.text(),
                "success_rate": float(np.mean([r.success for r in results])),
                "correct_delivery_rate": float(np.mean([r.correct_delivery for r in results])),
                "median_takeover_s": float(np.median(took)) if took else None,
                "ik_us": {"p50": float(np.percentile(ik, 50)), "p99": float(np.percentile(ik, 99))},
                "tracking_mm": {"p50": 1e3 * float(np.percentile(errors, 50)), "p99": 1e3 * float(np.percentile(errors, 99))},
                "wall_s": time.perf_counter() - t0,
            }
            rows.append(row)
            takeover = "n/a" if row["median_takeover_s"] is None else f"{row['median_takeover_s']:.2f} s"
            print(f"{arm:7} {solver:5} {row['base']:26} {100 * row['success_rate']:7.0f}% "
                  f"{100 * row['correct_delivery_rate']:8.0f}% {takeover:>9} {row['ik_us']['p50']:10.0f} "
                  f"{row['ik_us']['p99']:10.0f} {row['tracking_mm']['p50']:13.2f} {row['tracking_mm']['p99']:13.2f}",
                  flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"episodes": len(episodes), "seed": args.seed, "rows": rows}, f, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="intentd bench arm", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
