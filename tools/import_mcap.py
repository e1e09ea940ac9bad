"""``intentd import mcap``: an MCAP recording of a session -> a v1 dataset to train the next model on.

    intentd import mcap session.mcap data/session
    intentd import mcap session.mcap data/session --test-fraction 0.25 --stop-radius 0.08

Reads the recording's hand, gaze and goal-set messages (``intentd record``'s layout), per subject:

* **episodes**: from reach markers when the subject's hand samples carry them (a reach starts at a
  ``reach = "start"`` sample and runs to its ``"end"`` sample, the next start, or a pause longer
  than ``--max-gap`` seconds), otherwise from reaches detected in the hand speed by the daemon's own
  detector with the daemon's default ``[reach]`` settings (:class:`intentd.daemon.reach.ReachDetector`);
  episodes of fewer than ``--min-samples`` hand samples are skipped;
* **goal set**: the subject's own goal set (``{prefix}/{subject}/goals``) in force at the episode's
  first sample, else the latest named goal set ``--goal-set`` received before it;
* **label**: with ``--label-key SUFFIX``, the ``goal`` of the first msgpack map received on
  ``{prefix}/{subject}/{SUFFIX}`` between the episode's first sample and the next episode's (for
  a scene manager that publishes what was taken; ``--label-key label`` reads the protocol's own
  ``label`` messages, PROTOCOL.md 4.10); otherwise the goal the hand stopped at: the goal
  nearest the episode's last hand sample, if it lies within ``--stop-radius`` metres. An episode
  without a label is skipped and counted;
* **samples**: hand positions are the tracked point (PROTOCOL.md 4.1); gaze samples between the
  last hand sample and ``--gaze-before`` seconds before the first (not before the previous reach's
  end: the gaze prior looks at fixations before the onset) are kept (invalid ones as NaN rows, rays as their point nearest the
  goal set's centroid, as the daemon does). Samples that do not decode, or whose time does not
  increase, are dropped and counted.

Splits: the last ``--test-fraction`` of the episodes (in recorded order) are ``test``, the others
``train`` (with 0, the default, every episode is ``train``). The counts of everything skipped are
printed; nothing is silently lost.
"""
from __future__ import annotations

import argparse
import math
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from intentd.daemon.config import ReachSettings
from intentd.daemon.reach import ReachDetector
from intentd.protocol import messages as msgs
from intentd.protocol.dataset import Dataset, Episode, GoalSet, write_dataset
from intentd.tools.mcap_log import Recording, read_recording


@dataclass
class _Stream:
    """One subject's decoded inputs in recorded order."""

    hand: list[msgs.HandSample] = field(default_factory=list)
    hand_index: list[int] = field(default_factory=list)  # file positions: which goal set was in force
    gaze: list[msgs.GazeSample] = field(default_factory=list)
    goals: list[tuple[int, GoalSet]] = field(default_factory=list)  # (file position, set)
    labels: list[tuple[float, str]] = field(default_factory=list)


def _goal_set(msg: msgs.GoalSetMsg) -> GoalSet:
    return GoalSet(msg.name, tuple(msg.ids), np.asarray(msg.positions, dtype=float))


def _gaze_point(msg: msgs.GazeSample, goals: GoalSet) -> np.ndarray:
    if not msg.valid:
        return np.full(3, np.nan)
    if msg.p is not None:
        return np.asarray(msg.p, dtype=float)
    from intentd.sim_bridge.view import ray_point

    return ray_point(msg.origin, msg.dir, goals.positions.mean(axis=0))


def streams(recording: Recording, label_key: str | None, skipped: Counter) -> tuple[dict[str, _Stream], list]:
    """Per-subject decoded streams and the named goal sets as ``(position in file, GoalSet)``."""
    out: dict[str, _Stream] = {}
    named: list[tuple[int, GoalSet]] = []
    prefix = recording.prefix
    for index, m in enumerate(recording.messages):
        if m.encoding != "msgpack":
            continue
        if m.kind == "goal_set":
            msg = msgs.decode_goal_set(m.data)
            if isinstance(msg, msgs.DecodeError):
                skipped["undecodable goal set"] += 1
            else:
                named.append((index, _goal_set(msg)))
            continue
        if label_key and m.kind == "label" and label_key == "label":
            # the protocol's own labels (PROTOCOL.md 4.10): decoded and checked; a reset names no goal
            msg = msgs.decode_label(m.data)
            if isinstance(msg, msgs.DecodeError):
                skipped["undecodable label"] += 1
            elif msg.goal is not None:
                out.setdefault(m.subject, _Stream()).labels.append((msg.t, msg.goal))
            continue
        if label_key and m.kind == "other" and m.key.startswith(prefix + "/") and m.key.endswith("/" + label_key):
            subject = m.key[len(prefix) + 1: -len(label_key) - 1]
            try:
                value = msgpack.unpackb(m.data)
                out.setdefault(subject, _Stream()).labels.append((float(value["t"]), str(value["goal"])))
            except (ValueError, KeyError, TypeError, msgpack.UnpackException):
                skipped["undecodable label"] += 1
            continue
        if m.subject is None or m.kind not in ("hand", "gaze", "goals"):
            continue
        stream = out.setdefault(m.subject, _Stream())
        decoder = {"hand": msgs.decode_hand, "gaze": msgs.decode_gaze, "goals": msgs.decode_goal_set}[m.kind]
        msg = decoder(m.data)
        if isinstance(msg, msgs.DecodeError):
            skipped[f"undecodable {m.kind}"] += 1
            continue
        if m.kind == "hand":
            if stream.hand and msg.t <= stream.hand[-1].t:
                skipped["hand sample not after the previous one"] += 1
                continue
            stream.hand.append(msg)
            stream.hand_index.append(index)
        elif m.kind == "gaze":
            stream.gaze.append(msg)
        else:
            stream.goals.append((index, _goal_set(msg)))
    return out, named


def segments(hand: list[msgs.HandSample], max_gap: float) -> list[tuple[int, int]]:
    """``[first, last]`` hand-sample index pairs of the reaches (module docstring)."""
    if any(h.reach is not None for h in hand):
        out, start = [], None
        for i, h in enumerate(hand):
            gap = i > 0 and h.t - hand[i - 1].t > max_gap
            if start is not None and (h.reach == "start" or gap):
                out.append((start, i - 1))
                start = None
            if h.reach == "start":
                start = i
            elif start is not None and h.reach == "end":
                out.append((start, i))
                start = None
        if start is not None:
            out.append((start, len(hand) - 1))
        return out
    detector = ReachDetector.from_settings(ReachSettings())
    out, start = [], None
    index_of = {h.t: i for i, h in enumerate(hand)}
    for i, h in enumerate(hand):
        if i > 0 and h.t - hand[i - 1].t > max_gap:
            if start is not None:
                out.append((start, i - 1))
                start = None
            detector.reset()
        event = detector.update(h.t, h.point)
        if event is not None and event.kind == "start":
            start = index_of.get(event.t, i)
        elif event is not None and event.kind == "end" and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(hand) - 1))
    return out


def build_dataset(recording: Recording, *, name: str, goal_set_name: str = "table", label_key: str | None = None,
                  stop_radius: float = 0.1, max_gap: float = 0.5, min_samples: int = 5,
                  test_fraction: float = 0.0, subject: str | None = None, gaze_before: float = 1.0) -> tuple[Dataset, Counter]:
    """The dataset of a recording and the counts of what was skipped, by reason."""
    skipped: Counter = Counter()
    per_subject, named = streams(recording, label_key, skipped)
    goal_sets: dict[str, GoalSet] = {}
    episodes: list[tuple[int, Episode]] = []

    def register(g: GoalSet) -> str:
        """The name ``g`` is stored under: its own, or name-2, name-3... for a changed set."""
        candidate, n = g.name, 1
        while candidate in goal_sets:
            known = goal_sets[candidate]
            if known.ids == g.ids and np.array_equal(known.positions, g.positions):
                return candidate
            n += 1
            candidate = f"{g.name}-{n}"
        goal_sets[candidate] = GoalSet(candidate, g.ids, g.positions)
        return candidate

    for who, stream in per_subject.items():
        if subject is not None and who != subject:
            continue
        hand = stream.hand
        if not hand:
            continue
        spans = segments(hand, max_gap)
        for k, (a, b) in enumerate(spans):
            if b - a + 1 < min_samples:
                skipped["episode shorter than --min-samples"] += 1
                continue
            where = stream.hand_index[a]
            own = [g for i, g in stream.goals if i < where]
            shared = [g for i, g in named if i < where and g.name == goal_set_name]
            goals = own[-1] if own else (shared[-1] if shared else None)
            if goals is None:
                skipped["episode without a goal set"] += 1
                continue
            t = np.array([h.t for h in hand[a:b + 1]])
            p = np.array([h.point for h in hand[a:b + 1]], dtype=float)
            label = None
            if label_key:
                until = hand[spans[k + 1][0]].t if k + 1 < len(spans) else math.inf
                label = next((g for lt, g in stream.labels if t[0] <= lt < until), None)
                if label is not None and label not in goals.ids:
                    skipped["label not in the goal set"] += 1
                    continue
            else:
                d = np.linalg.norm(goals.positions - p[-1], axis=1)
                label = goals.ids[int(np.argmin(d))] if d.min() <= stop_radius else None
            if label is None:
                skipped["episode without a label"] += 1
                continue
            since = max(t[0] - gaze_before, hand[spans[k - 1][1]].t if k > 0 else -math.inf)
            gaze = [g for g in stream.gaze if since < g.t <= t[-1]]
            gaze_t = np.array([g.t for g in gaze]) if gaze else None
            if gaze_t is not None and not (np.diff(gaze_t) > 0).all():
                keep = np.concatenate([[True], np.diff(gaze_t) > 0])
                skipped["gaze sample not after the previous one"] += int((~keep).sum())
                gaze = [g for g, ok in zip(gaze, keep) if ok]
                gaze_t = gaze_t[keep]
            stored = register(goals)
            episodes.append((where, Episode(
                episode=f"{who}-{len(episodes) + 1:04d}", goal_set=stored, goal=label, t=t, hand=p, subject=who,
                gaze_t=gaze_t, gaze=None if not gaze else np.array([_gaze_point(g, goals) for g in gaze]))))
    episodes.sort(key=lambda item: item[0])
    ordered = [e for _, e in episodes]
    n_test = int(math.ceil(test_fraction * len(ordered))) if test_fraction > 0 else 0
    for i, e in enumerate(ordered):
        e.split = "test" if i >= len(ordered) - n_test else "train"
    dataset = Dataset(name=name, goal_sets=goal_sets, episodes=ordered,
                      description=f"imported from the MCAP recording {recording.path.name}",
                      source=f"intentd import mcap (recorded prefix {recording.prefix})")
    return dataset, skipped


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="FILE.mcap", help="an MCAP file of intentd record")
    parser.add_argument("out", metavar="OUT", help="dataset directory to write")
    parser.add_argument("--subject", default=None, help="import this subject only")
    parser.add_argument("--goal-set", default="table",
                        help="named goal set for subjects without their own (default: %(default)s)")
    parser.add_argument("--label-key", default=None, metavar="SUFFIX",
                        help="labels from {prefix}/{subject}/SUFFIX maps {goal, t} instead of where the hand stopped "
                             "('label': the protocol's label messages)")
    parser.add_argument("--stop-radius", type=float, default=0.1,
                        help="label: the goal within this many metres of the reach's last sample (default: %(default)s)")
    parser.add_argument("--max-gap", type=float, default=0.5,
                        help="a pause longer than this (s) ends an episode (default: %(default)s)")
    parser.add_argument("--min-samples", type=int, default=5, help="shorter episodes are skipped (default: %(default)s)")
    parser.add_argument("--test-fraction", type=float, default=0.0,
                        help="the last fraction of episodes becomes the test split (default: %(default)s)")
    parser.add_argument("--gaze-before", type=float, default=1.0,
                        help="keep gaze from this long before a reach's onset (default: %(default)s s)")
    parser.add_argument("--name", default=None, help="dataset name (default: the recording's file name)")


def run(args: argparse.Namespace) -> int:
    if (not 0 <= args.test_fraction < 1 or args.stop_radius <= 0 or args.max_gap <= 0 or args.min_samples < 2
            or args.gaze_before < 0):
        print("intentd import mcap: need 0 <= --test-fraction < 1, positive --stop-radius and --max-gap, "
              "--min-samples >= 2, --gaze-before >= 0", file=sys.stderr)
        return 2
    try:
        recording = read_recording(args.recording)
    except (OSError, ValueError) as exc:
        print(f"intentd import mcap: {exc}", file=sys.stderr)
        return 2
    if recording.truncated:
        print(f"intentd import mcap: {args.recording} ends early ({recording.truncated}); importing what it holds",
              file=sys.stderr)
    dataset, skipped = build_dataset(
        recording, name=args.name or Path(args.recording).stem, goal_set_name=args.goal_set,
        label_key=args.label_key, stop_radius=args.stop_radius, max_gap=args.max_gap,
        min_samples=args.min_samples, test_fraction=args.test_fraction, subject=args.subject,
        gaze_before=args.gaze_before)
    for reason, count in sorted(skipped.items()):
        print(f"intentd import mcap: skipped {count}: {reason}", file=sys.stderr)
    if not dataset.episodes:
        print("intentd import mcap: no episode could be imported", file=sys.stderr)
        return 1
    write_dataset(dataset, Path(args.out))
    splits = Counter(e.split for e in dataset.episodes)
    print(f"intentd import mcap: {len(dataset.episodes)} episodes ({', '.join(f'{n} {s}' for s, n in splits.items())}) "
          f"of {len({e.subject for e in dataset.episodes})} subject(s), {len(dataset.goal_sets)} goal set(s) -> {args.out}")
    return 0
