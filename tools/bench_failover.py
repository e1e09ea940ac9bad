"""``intentd bench failover``: a group of daemons behind a router losing and regaining a member.

Every node is its own process on loopback: a Zenoh router (``intentd.tools.router``), K daemons of
one group in client mode (``daemon.group``), a publisher process streaming S subjects with plain
puts (``python -m intentd.tools.bench_failover publish``: it declares nothing, as a plain tracker
would), and this process subscribing to every prediction. Each round SIGKILLs the member owning
the most subjects (no goodbye), waits, starts it again under the same id, and waits again.

Printed per round:

* **gap** -- the largest time between two consecutive predictions of one subject around the kill
  (the failover: survivors take the dead member's subjects), and around the rejoin (break before
  make: the others let go, the joiner claims after its settle time);
* **duplicates** -- answers of one sample (subject, seq, state) received more than once, and how
  long a subject was answered twice (first to last duplicate); the goal is at most one tick;
* whether every subject was answered after the kill and after the rejoin.

Also the discovery leader's cost: CPU per hand sample of each member over a quiet window (the
leader receives every hand sample once more than the others, on its discovery subscription).
The core count is printed beside the figures. The pieces (``Cluster``, ``Answers``, ``analyse``)
are what the tests use too.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from intentd.tools.bench_zenoh import DaemonProcess, client_config, process_cpu_s, short_tempdir, write_random_model
from intentd.tools.router import RouterProcess, free_tcp_endpoint, spawn_until_ready, stop_process

GOALS = np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]])


# --- the publisher process -------------------------------------------------------------------------------


def publish_main(argv: list[str]) -> int:
    """Stream hand samples of ``--subjects`` at ``--rate`` Hz each, reaches one second long, until
    SIGTERM (or ``--seconds``). Plain ``session.put``: nothing is declared, unless ``--announce``
    declares each subject's liveliness token (an intent-aware publisher)."""
    import zenoh

    from intentd.daemon.sharding import announce_key
    from intentd.protocol import keys
    from intentd.protocol import messages as m

    parser = argparse.ArgumentParser(prog="bench_failover publish")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--subjects", required=True, help="comma separated")
    parser.add_argument("--rate", type=float, default=60.0)
    parser.add_argument("--seconds", type=float, default=0.0, help="0: until SIGTERM")
    parser.add_argument("--announce", action="store_true", help="declare each subject's liveliness token")
    parser.add_argument("--ready-file")
    parser.add_argument("--offset", type=int, default=0, help="spreads several publishers' samples over the period")
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    names = [s for s in args.subjects.split(",") if s]
    reach_len = int(args.rate)  # a reach a second
    start_p = np.array([0.1, 0.0, 0.2])
    s = np.clip(np.arange(reach_len) / (0.8 * reach_len), 0, 1)[:, None]
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    paths = [start_p + (g - start_p) * shape for g in GOALS]
    with zenoh.open(client_config([args.connect], mode="client")) as session:
        tokens = [session.liveliness().declare_token(announce_key(args.prefix, n)) for n in names] if args.announce else []
        hand_keys = [keys.hand_key(args.prefix, n) for n in names]
        if args.ready_file:
            Path(args.ready_file).write_text("ready")
        period = 1.0 / args.rate
        t0 = time.monotonic()
        k = 0
        while not stop.is_set() and (not args.seconds or time.monotonic() - t0 < args.seconds):
            i = k % reach_len
            for j, key in enumerate(hand_keys):
                due = t0 + (k + (j + args.offset) / max(1, len(hand_keys) + args.offset)) * period
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                p = paths[(k // reach_len + j) % len(paths)][i]
                sample = m.HandSample(t=1000.0 + k * period, seq=k, p=tuple(map(float, p)),
                                      reach="start" if i == 0 else None)
                session.put(key, m.encode_hand(sample))
            k += 1
        for token in tokens:
            token.undeclare()
    return 0


class Publisher:
    def __init__(self, workdir: Path, endpoint: str, prefix: str, subjects: list[str], rate: float,
                 announce: bool = False):
        ready = Path(workdir) / f"publisher-{time.monotonic_ns()}.ready"
        self.proc = spawn_until_ready([sys.executable, "-m", "intentd.tools.bench_failover", "publish",
                                       "--connect", endpoint, "--prefix", prefix, "--subjects", ",".join(subjects),
                                       "--rate", str(rate), "--ready-file", str(ready),
                                       *(["--announce"] if announce else [])], ready, "publisher")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self) -> None:
        stop_process(self.proc)


# --- the answers -------------------------------------------------------------------------------------------


class Answers:
    """Every prediction under ``prefix``, as (arrival monotonic s, subject, seq, state)."""

    def __init__(self, endpoint: str, prefix: str):
        import msgpack
        import zenoh

        from intentd.protocol import keys

        self.session = zenoh.open(client_config([endpoint], mode="client"))
        self.lock = threading.Lock()
        self.rows: list[tuple[float, str, int, str]] = []

        def on_prediction(sample):
            now = time.monotonic()
            obj = msgpack.unpackb(sample.payload.to_bytes())
            with self.lock:
                self.rows.append((now, obj["subject"], obj["seq"], obj["state"]))

        self.sub = self.session.declare_subscriber(keys.prediction_selector(prefix),
                                                   zenoh.handlers.Callback(on_prediction, indirect=False))

    def snapshot(self) -> list[tuple[float, str, int, str]]:
        with self.lock:
            return list(self.rows)

    def answered_since(self, since: float) -> set[str]:
        with self.lock:
            return {r[1] for r in self.rows if r[0] >= since}

    def close(self) -> None:
        self.session.close()


@dataclass
class Window:
    """What one window of answers shows, per subject."""

    max_gap_s: dict[str, float] = field(default_factory=dict)
    duplicates: dict[str, int] = field(default_factory=dict)
    duplicate_span_s: dict[str, float] = field(default_factory=dict)
    unanswered: list[str] = field(default_factory=list)

    @property
    def worst_gap(self) -> tuple[str, float]:
        return max(self.max_gap_s.items(), key=lambda kv: kv[1]) if self.max_gap_s else ("", float("nan"))

    @property
    def worst_duplicates(self) -> tuple[str, int]:
        return max(self.duplicates.items(), key=lambda kv: kv[1]) if self.duplicates else ("", 0)


def analyse(rows, subjects: list[str], start: float, end: float) -> Window:
    """Largest gap between consecutive answers of each subject in [start, end] (the window's ends
    count as answers, so a subject silent from a kill on shows the whole silence) and the answers
    of one sample received more than once."""
    out = Window()
    for subject in subjects:
        mine = sorted(r for r in rows if r[1] == subject and start <= r[0] <= end)
        if not mine:
            out.unanswered.append(subject)
            out.max_gap_s[subject] = end - start
            out.duplicates[subject], out.duplicate_span_s[subject] = 0, 0.0
            continue
        times = np.array([start] + [r[0] for r in mine] + [end])
        out.max_gap_s[subject] = float(np.diff(times).max())
        seen: dict[tuple[int, str], float] = {}
        dup_times = []
        for t, _, seq, state in mine:
            if (seq, state) in seen:
                dup_times.append(t)
            else:
                seen[(seq, state)] = t
        out.duplicates[subject] = len(dup_times)
        out.duplicate_span_s[subject] = (max(dup_times) - min(dup_times)) if len(dup_times) > 1 else 0.0
    return out


# --- the cluster --------------------------------------------------------------------------------------------


class Cluster:
    """A router and daemons of one group, each its own process, on loopback TCP."""

    def __init__(self, workdir: Path, prefix: str, group: str, model: Path, goals: np.ndarray = GOALS,
                 extra_config: str = ""):
        self.workdir, self.prefix, self.group, self.model = Path(workdir), prefix, group, Path(model)
        self.goals, self.extra_config = goals, extra_config
        self.router = RouterProcess(self.workdir, free_tcp_endpoint())
        self.daemons: dict[str, DaemonProcess] = {}

    @property
    def endpoint(self) -> str:
        return self.router.endpoint

    def config(self, daemon_id: str) -> Path:
        ids = ", ".join(f'"g{i}"' for i in range(len(self.goals)))
        rows = ", ".join("[" + ", ".join(repr(float(c)) for c in g) + "]" for g in self.goals)
        path = self.workdir / f"{daemon_id}.toml"
        path.write_text(f'[daemon]\nmodel = "{self.model}"\nid = "{daemon_id}"\nprefix = "{self.prefix}"\n'
                        f'group = "{self.group}"\ndefault_goal_set = "bench"\nstatus_period_s = 0.5\n'
                        f"{self.extra_config}"
                        f"[goal_sets.bench]\nids = [{ids}]\npositions = [{rows}]\n")
        return path

    def start(self, daemon_id: str) -> DaemonProcess:
        daemon = DaemonProcess(["--config", str(self.config(daemon_id)), "--mode", "client", "--connect",
                                self.endpoint], self.workdir, watchdog_usec=None)
        daemon.wait_ready()
        self.daemons[daemon_id] = daemon
        return daemon

    def kill(self, daemon_id: str) -> None:
        """SIGKILL: no goodbye, the router sees the links close."""
        daemon = self.daemons.pop(daemon_id)
        daemon.signal(signal.SIGKILL)
        daemon.proc.wait(10)
        daemon.stop()  # closes its log and notify socket

    def members(self) -> list[str]:
        return sorted(self.daemons)

    def close(self) -> None:
        for daemon in self.daemons.values():
            daemon.stop()
        self.daemons.clear()
        self.router.stop()


def owners_now(subjects: list[str], members: list[str]) -> dict[str, str]:
    from intentd.daemon.sharding import owners

    return owners(subjects, members)


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# --- the benchmark --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--daemons", type=int, default=3, help="members of the group (default 3)")
    parser.add_argument("--subjects", type=int, default=12, help="subjects streamed (default 12)")
    parser.add_argument("--rate", type=float, default=60.0, help="hand samples per second per subject (default 60)")
    parser.add_argument("--rounds", type=int, default=3, help="kill-and-rejoin rounds (default 3)")
    parser.add_argument("--hold", type=float, default=3.0, help="seconds after a kill and after a rejoin (default 3)")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")


def run(args: argparse.Namespace) -> int:
    work = short_tempdir("intentd-failover-")
    model = write_random_model(work / "model.json", dt=1 / args.rate)
    prefix, group = "failover", "bench"
    subjects = [f"person-{i}" for i in range(args.subjects)]
    ids = [f"d{i + 1}" for i in range(args.daemons)]
    tick = 1 / args.rate
    results = []
    cluster = Cluster(work, prefix, group, model)
    answers = publisher = None
    try:
        for daemon_id in ids:
            cluster.start(daemon_id)
        answers = Answers(cluster.endpoint, prefix)
        # when the router reports a member gone (the detection part of a failover)
        from intentd.daemon.sharding import member_selector

        left: list[float] = []
        answers.session.liveliness().declare_subscriber(
            member_selector(prefix, group),
            lambda sample: left.append(time.monotonic()) if str(sample.kind).endswith("DELETE") else None)
        publisher = Publisher(work, cluster.endpoint, prefix, subjects, args.rate)
        t = time.monotonic()
        if not wait_until(lambda: answers.answered_since(t) >= set(subjects), 30):
            raise RuntimeError(f"not every subject answered: {sorted(set(subjects) - answers.answered_since(t))}")
        # discovery of plain subjects: from the publisher's first put to each subject's first answer
        first = {}
        for when, subject, _, _ in answers.snapshot():
            first.setdefault(subject, when)
        discovery_s = [first[s] - t for s in subjects]
        # the discovery leader's cost: CPU per hand sample of each member over a quiet window
        time.sleep(1.0)
        cpu0 = {d: process_cpu_s(cluster.daemons[d].pid) for d in ids}
        time.sleep(3.0)
        cpu1 = {d: process_cpu_s(cluster.daemons[d].pid) for d in ids}
        from intentd.daemon.sharding import leader

        offered = 3.0 * args.rate * len(subjects)
        cpu_us = {d: (cpu1[d] - cpu0[d]) / offered * 1e6 if cpu0[d] is not None else None for d in ids}
        share = {d: sum(1 for o in owners_now(subjects, ids).values() if o == d) for d in ids}
        print(f"{len(ids)} members, {len(subjects)} subjects at {args.rate:g} Hz, {os.cpu_count()} cores; "
              f"discovery leader {leader(ids)}")
        print(f"  new plain subjects: first answer {min(discovery_s) * 1e3:.0f}-{max(discovery_s) * 1e3:.0f} ms "
              f"after the publisher started (the leader hears, announces; the owner subscribes)")
        for d in ids:
            print(f"  {d}: owns {share[d]:>3} subjects, cpu {cpu_us[d]:6.1f} us per group hand sample"
                  f"{'  (leader: + the discovery subscription)' if d == leader(ids) else ''}")
        for r in range(args.rounds):
            victim = max(ids, key=lambda d: (share[d], d))
            t_kill = time.monotonic()
            cluster.kill(victim)
            time.sleep(args.hold)
            t_rejoin = time.monotonic()
            cluster.start(victim)
            time.sleep(args.hold)
            t_end = time.monotonic()
            rows = answers.snapshot()
            kill = analyse(rows, subjects, t_kill, t_rejoin)
            # the rejoin: from its token on (start() returns at READY, after the token and the settle)
            rejoin = analyse(rows, subjects, t_rejoin, t_end)
            moved_out = [s for s, o in owners_now(subjects, ids).items() if o == victim]
            detected = [t for t in left if t >= t_kill]
            row = {"round": r + 1, "killed": victim, "subjects_moved": len(moved_out),
                   "detection_s": (detected[0] - t_kill) if detected else None,
                   "kill_max_gap_s": kill.worst_gap[1], "kill_unanswered": kill.unanswered,
                   "rejoin_max_gap_s": rejoin.worst_gap[1], "rejoin_unanswered": rejoin.unanswered,
                   "rejoin_duplicates_max": rejoin.worst_duplicates[1],
                   "rejoin_duplicates_total": sum(rejoin.duplicates.values()),
                   "rejoin_duplicate_span_max_s": max(rejoin.duplicate_span_s.values()),
                   "kill_duplicates_total": sum(kill.duplicates.values())}
            results.append(row)
            detection = "?" if row["detection_s"] is None else f"{row['detection_s'] * 1e3:.0f} ms"
            print(f"round {r + 1}: SIGKILL {victim} ({len(moved_out)} subjects, token gone after {detection}): largest gap "
                  f"{row['kill_max_gap_s'] * 1e3:6.0f} ms ({kill.worst_gap[0]}), unanswered {len(kill.unanswered)}; "
                  f"rejoin: largest gap {row['rejoin_max_gap_s'] * 1e3:6.0f} ms, duplicates "
                  f"{row['rejoin_duplicates_total']} (most {row['rejoin_duplicates_max']} for one subject, "
                  f"over {row['rejoin_duplicate_span_max_s'] * 1e3:.0f} ms; a tick is {tick * 1e3:.1f} ms), "
                  f"unanswered {len(rejoin.unanswered)}", flush=True)
        gaps = [r["kill_max_gap_s"] for r in results]
        print(f"\nfailover largest gap over {len(results)} rounds: {min(gaps) * 1e3:.0f}-{max(gaps) * 1e3:.0f} ms "
              f"(goal < 1000 ms); rejoin duplicates per subject at most "
              f"{max(r['rejoin_duplicates_max'] for r in results)} (goal <= 1 tick); "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        if args.json:
            Path(args.json).write_text(json.dumps({"cores": os.cpu_count(), "rate_hz": args.rate,
                                                   "subjects": len(subjects), "members": ids,
                                                   "discovery_first_answer_s": discovery_s,
                                                   "cpu_us_per_sample": cpu_us, "rounds": results}, indent=2))
    finally:
        if publisher is not None:
            publisher.stop()
        if answers is not None:
            answers.close()
        cluster.close()
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "publish":
        raise SystemExit(publish_main(sys.argv[2:]))
    raise SystemExit(f"usage: {sys.argv[0]} publish ...")
