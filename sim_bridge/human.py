"""``intentd sim human``: a v1 dataset's episodes published as a hand tracker and eye tracker would.

For each selected episode, in dataset order:

1. the episode's goal set on ``{prefix}/{subject}/goals`` (``GoalSetMsg``);
2. its hand samples on ``{prefix}/{subject}/hand`` and gaze samples on ``{prefix}/{subject}/gaze``,
   merged in time order and paced at the recorded rate divided by ``--speed``; the first hand
   sample carries ``reach="start"`` (a tracker with onset detection); invalid gaze rows (NaN)
   go out as ``valid=false``;
3. a pause of ``--gap`` seconds.

Clock: each subject's samples are put on one continuous clock starting at ``--start-time`` and
advancing by each episode's length plus the gap, so ``t`` always increases per subject (datasets
keep per-subject recording clocks whose episodes may interleave across subjects). Times inside
an episode keep their recorded differences exactly; ``--speed`` changes the pacing only, never the
stamps, so the daemon sees the recorded kinematics. The robot bridge assumes ``--speed 1``.

The subject is the episode's (or ``--subject``, which sends every episode as that one subject;
``s01`` when the dataset has none).
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.protocol.dataset import Dataset, Episode, read_dataset
from intentd.sim_bridge.session import add_zenoh_arguments, config_from_args

DEFAULT_SUBJECT = "s01"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="DIR", help="a v1 dataset directory")
    parser.add_argument("--episodes", default="test",
                        help="split to publish: train, valid, test or all (default: %(default)s)")
    parser.add_argument("--limit", type=int, default=0, help="publish at most this many episodes (0: all)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="pace at recorded rate times this factor (default: %(default)s)")
    parser.add_argument("--gap", type=float, default=1.0, help="seconds between episodes (default: %(default)s)")
    parser.add_argument("--start-time", type=float, default=1.0,
                        help="the published clock's time at the first sample (default: %(default)s)")
    parser.add_argument("--subject", default=None, help="publish every episode as this subject")
    parser.add_argument("--no-gaze", action="store_true", help="publish hand samples only")
    parser.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    add_zenoh_arguments(parser)
    parser.add_argument("--wait-subscribers", type=float, default=5.0, metavar="SECONDS",
                        help="wait up to this long for a hand subscriber before publishing (default: %(default)s)")


def episode_messages(episode: Episode, goals, *, offset: float, hand_seq: int, gaze_seq: int,
                     with_gaze: bool = True) -> list[tuple[float, str, msgs.HandSample | msgs.GazeSample]]:
    """One episode's samples as ``(published t, kind, message)`` in time order.

    ``offset`` is added to the recorded times; sequence numbers continue from the given counters.
    """
    out: list[tuple[float, str, object]] = []
    for k, (t, p) in enumerate(zip(episode.t, episode.hand)):
        out.append((float(t) + offset, "hand", msgs.HandSample(
            t=float(t) + offset, seq=hand_seq + k, p=tuple(float(v) for v in p), reach="start" if k == 0 else None)))
    if with_gaze and episode.gaze_t is not None and episode.gaze is not None:
        valid = np.all(np.isfinite(episode.gaze), axis=1)
        for k, (t, p, ok) in enumerate(zip(episode.gaze_t, episode.gaze, valid)):
            out.append((float(t) + offset, "gaze", msgs.GazeSample(
                t=float(t) + offset, seq=gaze_seq + k, valid=bool(ok), p=tuple(float(v) for v in p) if ok else None)))
    # Stable merge by time; at equal times the hand sample goes first (it may start the reach).
    out.sort(key=lambda item: (item[0], item[1] != "hand"))
    return out


def episode_start(episode: Episode) -> float:
    """Earliest sample time of an episode (gaze may start before the hand onset)."""
    first = float(episode.t[0])
    if episode.gaze_t is not None and len(episode.gaze_t):
        first = min(first, float(episode.gaze_t[0]))
    return first


def episode_end(episode: Episode) -> float:
    last = float(episode.t[-1])
    if episode.gaze_t is not None and len(episode.gaze_t):
        last = max(last, float(episode.gaze_t[-1]))
    return last


def select_episodes(dataset: Dataset, split: str, limit: int = 0) -> list[Episode]:
    if split not in ("train", "valid", "test", "all"):
        raise ValueError(f"--episodes must be train, valid, test or all, got {split!r}")
    episodes = dataset.split(split)
    if not episodes and split != "all" and not any(e.split for e in dataset.episodes):
        episodes = list(dataset.episodes)  # a dataset without splits: every episode is fair game
    return episodes[:limit] if limit > 0 else episodes


def run(args: argparse.Namespace) -> int:
    if args.speed <= 0 or args.gap < 0 or args.start_time < 0:
        print("intentd sim human: --speed must be positive, --gap and --start-time non-negative", file=sys.stderr)
        return 2
    try:
        keys.validate_prefix(args.prefix)
        if args.subject is not None:
            keys.validate_subject(args.subject)
        dataset = read_dataset(Path(args.data))
        episodes = select_episodes(dataset, args.episodes, args.limit)
    except (keys.InvalidName, ValueError, OSError) as error:  # DatasetError is a ValueError
        print(f"intentd sim human: {error}", file=sys.stderr)
        return 2
    if not episodes:
        print(f"intentd sim human: no episodes in split {args.episodes!r}", file=sys.stderr)
        return 1
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))

    with zenoh.open(config_from_args(args)) as session:
        publishers: dict[tuple[str, str], zenoh.Publisher] = {}

        def publisher(subject: str, kind: str) -> zenoh.Publisher:
            if (subject, kind) not in publishers:
                publishers[subject, kind] = session.declare_publisher(
                    keys.subject_key(args.prefix, subject, kind), encoding=msgs.ENCODING,
                    congestion_control=zenoh.CongestionControl.BLOCK)
            return publishers[subject, kind]

        subjects = [args.subject or e.subject or DEFAULT_SUBJECT for e in episodes]
        for subject in dict.fromkeys(subjects):  # declare early so the wait below means something
            publisher(subject, "hand")
        deadline = time.monotonic() + args.wait_subscribers
        while time.monotonic() < deadline and not all(
                publishers[s, "hand"].matching_status.matching for s in dict.fromkeys(subjects)):
            time.sleep(0.02)

        clock: dict[str, float] = {}
        seqs: dict[tuple[str, str], int] = {}
        sent = 0
        for index, (episode, subject) in enumerate(zip(episodes, subjects)):
            if stop["now"]:
                break
            goals = dataset.goals_of(episode)
            base = clock.get(subject, args.start_time)
            offset = base - episode_start(episode)
            stamp = base
            goal_msg = msgs.GoalSetMsg(t=stamp, seq=seqs.get((subject, "goals"), 0), name=goals.name, ids=goals.ids,
                                       positions=tuple(tuple(float(v) for v in p) for p in goals.positions))
            seqs[subject, "goals"] = goal_msg.seq + 1
            publisher(subject, "goals").put(msgs.encode_goal_set(goal_msg))
            items = episode_messages(episode, goals, offset=offset, hand_seq=seqs.get((subject, "hand"), 0),
                                     gaze_seq=seqs.get((subject, "gaze"), 0), with_gaze=not args.no_gaze)
            seqs[subject, "hand"] = seqs.get((subject, "hand"), 0) + len(episode.t)
            seqs[subject, "gaze"] = seqs.get((subject, "gaze"), 0) + sum(1 for i in items if i[1] == "gaze")
            wall0 = time.perf_counter()
            for t, kind, message in items:
                if stop["now"]:
                    break
                delay = wall0 + (t - base) / args.speed - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                payload = msgs.encode_hand(message) if kind == "hand" else msgs.encode_gaze(message)
                publisher(subject, kind).put(payload)
                sent += 1
            clock[subject] = offset + episode_end(episode) + args.gap
            print(f"intentd sim human: episode {index + 1}/{len(episodes)} {episode.episode} "
                  f"({subject}, goal {episode.goal}) sent", file=sys.stderr, flush=True)
            gap_end = time.perf_counter() + args.gap / args.speed
            while not stop["now"] and time.perf_counter() < gap_end:
                time.sleep(min(0.05, max(0.0, gap_end - time.perf_counter())))
        print(f"intentd sim human: {sent} samples published", file=sys.stderr)
    return 0
