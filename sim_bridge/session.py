"""The Zenoh session of the simulation commands (``sim human``, ``sim robot``, ``view``): one set
of command-line options and one configuration, explicit endpoints, multicast scouting only when
asked for, no shared memory. Free of the MuJoCo and pinocchio imports."""
from __future__ import annotations

import argparse
import json
import sys

import zenoh

from intentd.protocol import keys

ROBOTS = ("panda", "ur5", "light")  # the arms of intentd.sim_bridge.arms (ARMS), named here without importing it


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh mode (default: peer)")
    parser.add_argument("--scouting", action="store_true",
                        help="enable multicast scouting (off by default: explicit endpoints only)")


def session_config(connect: list[str], listen: list[str], mode: str = "peer", scouting: bool = False) -> zenoh.Config:
    """Explicit endpoints, multicast scouting off unless asked, no shared memory."""
    return zenoh.Config.from_json5(json.dumps({
        "mode": mode,
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": bool(scouting)}},
        "transport": {"shared_memory": {"enabled": False}},
    }))


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return session_config(args.connect, args.listen, args.mode, args.scouting)


def names_error(args: argparse.Namespace, command: str) -> int | None:
    """Exit code 2 with a message on stderr when ``--prefix`` or ``--subject`` is not a valid key
    name (PROTOCOL.md section 2), else None."""
    try:
        keys.validate_prefix(args.prefix)
        if getattr(args, "subject", None) is not None:
            keys.validate_subject(args.subject)
    except keys.InvalidName as error:
        print(f"intentd {command}: {error}", file=sys.stderr)
        return 2
    return None


def add_robot_arguments(parser: argparse.ArgumentParser, default: str = "panda", base: str | None = None) -> None:
    """``--robot`` and ``--robot-base``, shared by ``sim robot``, ``view`` and ``demo``."""
    parser.add_argument("--robot", choices=ROBOTS, default=default,
                        help="the arm: Franka Panda, UR5 (example-robot-data) or the project's light arm "
                             "(default: %(default)s)")
    parser.add_argument("--robot-base", default=base, metavar="X,Y,Z,YAW|auto",
                        help="base position (m) and yaw (degrees about +z) in the workspace frame (with a "
                             "negative x, write --robot-base=-0.3,0.8,0,10), or auto: "
                             "placed so the goals and the forecast region are in reach (default: "
                             + (base if base else "the arm's own, (0, 1.05, 0) facing the user") + ")")


def base_from_args(args: argparse.Namespace):
    """The parsed ``--robot-base``: a BasePose, "auto" or None (the arm's default); ValueError with the reason."""
    from intentd.sim_bridge.arms import parse_base  # MuJoCo and pinocchio only when a base is given

    return None if args.robot_base is None else parse_base(args.robot_base)
