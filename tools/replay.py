"""``intentd replay``: republish a recording's inputs with their original timing.

    intentd replay session.mcap --connect tcp/127.0.0.1:7447
    intentd replay session.mcap --speed 4 --prefix intentd-test

The inputs of the session (hand and gaze samples, subjects' goal sets and named goal sets) are put
on their recorded keys, in recorded order, each at its recorded receive time relative to the first
one, divided by ``--speed``; the payloads are the recorded bytes, so a fresh daemon sees the
session as the first one did (a test replays a demo run and gets the same predictions to 1e-9).
``--prefix`` moves the keys from the recorded prefix to another one. Predictions, status and robot
topics are not republished: they are outputs, which the new daemon (and robot) produce.

Goal sets go out with congestion control BLOCK (they must arrive), samples with BLOCK too by
default (a replay is a test bench: ``--drop`` to behave like a live tracker). Before the first put
the replay waits up to ``--wait-subscribers`` seconds for the hand keys to have a subscriber.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time

import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.sim_bridge.session import add_zenoh_arguments, config_from_args
from intentd.tools.mcap_log import INPUT_KINDS, read_recording


def moved(key: str, old: str, new: str) -> str:
    """``key`` under prefix ``new`` instead of ``old``."""
    return new + key[len(old):] if new != old else key


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="FILE.mcap", help="an MCAP file of intentd record")
    parser.add_argument("--speed", type=float, default=1.0, help="pace factor (default: %(default)s)")
    parser.add_argument("--prefix", default=None, help="publish under this prefix (default: the recorded one)")
    parser.add_argument("--drop", action="store_true", help="hand and gaze with congestion control DROP")
    parser.add_argument("--wait-subscribers", type=float, default=10.0, metavar="SECONDS",
                        help="wait up to this long for a hand subscriber (default: %(default)s)")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.speed <= 0:
        print("intentd replay: --speed must be positive", file=sys.stderr)
        return 2
    try:
        recording = read_recording(args.recording)
        prefix = keys.validate_prefix(args.prefix or recording.prefix)
    except (OSError, ValueError) as exc:  # InvalidName is a ValueError
        print(f"intentd replay: {exc}", file=sys.stderr)
        return 2
    if recording.truncated:
        print(f"intentd replay: {args.recording} ends early ({recording.truncated}); replaying what it holds",
              file=sys.stderr)
    items = recording.of(*INPUT_KINDS)
    if not items:
        print(f"intentd replay: no inputs under {recording.prefix} in {args.recording}", file=sys.stderr)
        return 1
    stop = {"now": False}
    previous = {s: signal.signal(s, lambda *_: stop.update(now=True)) for s in (signal.SIGINT, signal.SIGTERM)}
    sent = 0
    try:
        with zenoh.open(config_from_args(args)) as session:
            publishers: dict[str, zenoh.Publisher] = {}
            for m in items:
                if m.key not in publishers:
                    drop = args.drop and m.kind in ("hand", "gaze")
                    publishers[m.key] = session.declare_publisher(
                        moved(m.key, recording.prefix, prefix), encoding=msgs.ENCODING,
                        congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK)
            hands = [publishers[key] for key in {m.key for m in items if m.kind == "hand"}]
            deadline = time.monotonic() + args.wait_subscribers
            while hands and not all(p.matching_status.matching for p in hands) and time.monotonic() < deadline:
                time.sleep(0.02)
            t0, wall0 = items[0].log_time_ns, time.perf_counter()
            for i, m in enumerate(items):
                if stop["now"]:
                    break
                delay = wall0 + (m.log_time_ns - t0) / 1e9 / args.speed - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                publishers[m.key].put(m.data)
                sent += 1
                if sent % 5000 == 0:
                    print(f"intentd replay: {sent}/{len(items)} inputs", file=sys.stderr, flush=True)
            time.sleep(0.2)  # let the last puts leave before the session closes
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"intentd replay: {sent} inputs republished under {prefix}", file=sys.stderr)
    return 0 if not stop["now"] else 130
