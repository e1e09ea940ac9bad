"""The `intentd` command line: one entry point, one module per subcommand.

Each subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int``; modules are
imported only when their command runs, so ``intentd --help`` stays fast and the daemon does not
pay for the offline tools' imports. Commands with their own sub-commands (``bench``, ``import``,
``sim``) list them in ``NESTED``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("intentd.tools.synth", "write a synthetic v1 dataset (handover or pointing scene)"),
    "train": ("intentd.tools.train", "learn a goal model from a v1 dataset"),
    "predict": ("intentd.tools.predict", "write per-sample goal posteriors for a dataset"),
    "eval": ("intentd.tools.evaluate", "score methods on held-out episodes: tables, JSON, plots"),
    "calibrate": ("intentd.tools.calibrate", "fit a camera-to-workspace affine map from point pairs"),
    "run": ("intentd.daemon.main", "run the prediction daemon over Zenoh"),
    "view": ("intentd.sim_bridge.view", "record the daemon's topics into a rerun recording"),
    "record": ("intentd.tools.record", "record every key under a prefix into an MCAP file"),
    "replay": ("intentd.tools.replay", "republish a recording's inputs with their original timing"),
    "install-service": ("intentd.tools.install_service", "write the systemd unit for this environment's Python"),
    "demo": ("intentd.tools.demo", "the closed loop live: daemon, robot, human and a rerun recording (--offline: the offline main job)"),
}

# command -> {sub-command: (module, help)}
NESTED: dict[str, dict[str, tuple[str, str]]] = {
    "bench": {
        "update": ("intentd.tools.bench_update", "per-sample posterior update cost against recomputation"),
        "train": ("intentd.tools.bench_train", "training time on the synthetic handover set"),
        "e2e": ("intentd.tools.bench_zenoh", "sample-to-prediction latency against a bare Zenoh relay"),
        "load": ("intentd.tools.bench_load", "subjects and goals the daemon sustains at 120 Hz"),
        "grid": ("intentd.tools.bench_grid", "grid MaxEnt value iteration and update cost"),
        "arm": ("intentd.tools.bench_arm", "handover, IK time and tracking per arm and IK solver"),
        "faults": ("intentd.tools.bench_faults", "the daemon under attack: one row per fault, survival and accounting"),
        "failover": ("intentd.tools.bench_failover", "a group of daemons losing and regaining a member: gaps and duplicates"),
        "pool": ("intentd.tools.bench_pool", "a pooled model's per-sample cost beside its base alone, and the stream's memory"),
    },
    "import": {
        "intent-traj": ("intentd.tools.import_intent_traj", "import the Intent_Traj Kinect pickle"),
        "jov": ("intentd.tools.import_jov", "import the JoV 2024 VR recordings"),
        "mcap": ("intentd.tools.import_mcap", "turn an MCAP recording into a v1 dataset (episodes, labels)"),
    },
    "sim": {
        "human": ("intentd.sim_bridge.human", "publish dataset episodes as hand and gaze streams"),
        "robot": ("intentd.sim_bridge.bridge", "the MuJoCo robot that meets the predicted hand"),
    },
}


def _add(sub, name: str, module: str, help_text: str, load: bool) -> None:
    parser = sub.add_parser(name, help=help_text, description=help_text)
    parser.set_defaults(_module=module)
    if load:  # only the module of the command being run (or asked for --help) is imported
        importlib.import_module(module).add_arguments(parser)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The full command tree; `argv` picks the one command whose options are loaded."""
    words = [a for a in argv if not a.startswith("-")][:2]
    parser = argparse.ArgumentParser(
        prog="intentd",
        description="Real-time human-intent prediction: goal posteriors and hand-path forecasts.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        _add(sub, name, module, help_text, load=words[:1] == [name])
    for group, table in NESTED.items():
        gparser = sub.add_parser(group, help=f"{group}: " + ", ".join(table), description=f"intentd {group}")
        gsub = gparser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
        for name, (module, help_text) in table.items():
            _add(gsub, name, module, help_text, load=words == [group, name])
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
