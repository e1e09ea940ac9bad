"""``intentd bench load --daemons K``: subjects at 120 Hz that K sharded daemons sustain, against K relays.

Topology, every node its own process on loopback: a Zenoh router (``intentd.tools.router``), K
servers in client mode, each serving one static shard of the subjects (``daemon.subjects =
"shard{k}-$*"``; the router delivers each sample to one shard only), and ``--generators``
load-generator processes (``python -m intentd.tools.bench_scale generate``), each publishing an
equal part of the subjects and timing the answers of its own subjects (one subscriber per subject
it publishes, so no generator receives another's answers). The generators are told each level's
subjects and start time on their standard input and print their results on their standard output.

For K = each of ``--daemons`` (``1,2,3``), first K bare relays (``bench_zenoh relay --subjects
shard{k}-$*``: decode, republish, no model), then K daemons for each goal-set size of ``--goals``
(4, 10, 100 by default: the latency percentiles per level show the growth with subjects and with
goals), each swept over the levels of ``bench load`` (S = 1, 2, 4, ... subjects in total, split round-robin over the shards), ``--seconds`` per
level. A level is sustained, as in ``bench load``, when there are no drops and no answer is lost,
with at most 1% of the samples over budget (the daemons' status; a relay's answer later than 5 ms
at the client counts as its overrun); the sweep stops after a level with more than 5% over budget,
and the figure is the largest level sustained. Printed per level: client latency p50/p99, overruns, drops,
lost, the servers' CPU per sample (all K together) and the generators' CPU per sample (so that a
generator near a core's worth shows it is the bottleneck). Then per K the most subjects sustained by
the daemons and by the relays, their ratio (goal >= 0.9) and the scaling over K = 1, beside the
the core count: on a machine with fewer cores than K servers + router + generators, the servers share
cores and K > 1 cannot scale.

``--group``: also K daemons of one group (``daemon.group``) in place of the static shards, the
generators announcing their subjects (liveliness tokens, as an intent-aware client does) so the
owners subscribe before the first sample. Beside the static shards at the same K, the difference
is the group's own cost: the discovery leader's extra delivery of every hand sample and the
per-subject declarations.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from intentd.tools.bench_zenoh import (
    MSGPACK,
    DaemonProcess,
    RelayProcess,
    bench_model_path,
    client_config,
    goal_ring,
    percentiles,
    process_cpu_s,
    reach_samples,
    short_tempdir,
    write_bench_config,
)
from intentd.tools.router import RouterProcess, free_tcp_endpoint

PREFIX = "scale"
RELAY_LATE_US = 5000.0  # as bench load: a relay's answer later than this is its overrun
LEVELS = (1, 2, 4, 8, 16, 24, 32, 40, 50, 64, 100)


def subject_name(i: int, shards: int) -> str:
    """Subject ``i`` of a level, in shard ``i mod K``: ``shard{k}-s{i}``."""
    return f"shard{i % shards}-s{i}"


def shard_chunk(k: int) -> str:
    return f"shard{k}-$*"


# --- the generator process -------------------------------------------------------------------------------


def generate_main(argv: list[str]) -> int:
    """Read one JSON command a line: ``{"subjects": [...], "rate", "seconds", "start", "t_base",
    "offset", "of"}``; stream, wait for the answers, print ``{"sent", "latency_us": [...], "lost",
    "cpu_s"}``. An empty line or end of input stops it."""
    import zenoh

    from intentd.daemon.sharding import announce_key
    from intentd.protocol import keys
    from intentd.protocol import messages as m
    from intentd.tools.bench_zenoh import _seq_of

    parser = argparse.ArgumentParser(prog="bench_scale generate")
    parser.add_argument("--connect", required=True)
    args = parser.parse_args(argv)
    goal = goal_ring(10)[0]
    with zenoh.open(client_config([args.connect], mode="client")) as session:
        print(json.dumps({"ready": True}), flush=True)
        for line in sys.stdin:
            if not line.strip():
                break
            cmd = json.loads(line)
            names, rate = cmd["subjects"], float(cmd["rate"])
            sent: dict[tuple[str, int], float] = {}
            received: dict[tuple[str, int], float] = {}
            lock = threading.Lock()

            def answer(name):
                def on_prediction(sample):
                    now = time.perf_counter()
                    seq = _seq_of(sample.payload.to_bytes())
                    if seq is not None:
                        with lock:
                            received.setdefault((name, seq), now)
                return on_prediction

            # an intent-aware client announces its subjects first, so a group's owners subscribe before
            # the first sample (without it a group loses each new subject's first samples)
            tokens = [session.liveliness().declare_token(announce_key(cmd["prefix"], n))
                      for n in names] if cmd.get("announce") else []
            subs = [session.declare_subscriber(keys.prediction_key(cmd["prefix"], n),
                                               zenoh.handlers.Callback(answer(n), indirect=False)) for n in names]
            pubs = [session.declare_publisher(keys.hand_key(cmd["prefix"], n), encoding=MSGPACK, express=True,
                                              congestion_control=zenoh.CongestionControl.BLOCK) for n in names]
            per_subject = int(cmd["seconds"] * rate)
            reach_len = int(rate)
            t, p = reach_samples(reach_len, rate, goal)
            payloads = []
            for k in range(per_subject):
                i = k % reach_len
                for j, name in enumerate(names):
                    sample = m.HandSample(t=cmd["t_base"] + k / rate + j * 1e-6, seq=k, p=tuple(p[i] + 0.01 * j),
                                          reach="start" if i == 0 else None)
                    payloads.append((j, name, k, m.encode_hand(sample)))
            total_rate = rate * max(1, len(names))
            # the generators' samples interleave: this one's are offset by its share of a period
            phase = cmd["offset"] / max(1, cmd["of"]) / total_rate
            deadline = time.monotonic() + 5
            while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
                time.sleep(0.01)
            wait = cmd["start"] - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            cpu0 = process_cpu_s(os.getpid())
            start = time.perf_counter() + phase
            for n, (j, name, seq, payload) in enumerate(payloads):
                delay = start + n / total_rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                sent[(name, seq)] = time.perf_counter()
                pubs[j].put(payload)
            cpu1 = process_cpu_s(os.getpid())
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline:
                with lock:
                    if len(received) >= len(sent):
                        break
                time.sleep(0.02)
            for e in subs + pubs + tokens:
                e.undeclare()
            with lock:
                lat = [(received[k] - v) * 1e6 for k, v in sent.items() if k in received]
                lost = sum(1 for k in sent if k not in received)
            print(json.dumps({"sent": len(sent), "latency_us": lat, "lost": lost,
                              "cpu_s": None if cpu0 is None else cpu1 - cpu0}), flush=True)
    return 0


class Generators:
    """``count`` generator processes connected to the router, driven over their stdin/stdout."""

    def __init__(self, count: int, endpoint: str):
        self.procs = [subprocess.Popen([sys.executable, "-m", "intentd.tools.bench_scale", "generate",
                                        "--connect", endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       text=True, start_new_session=True) for _ in range(count)]
        for proc in self.procs:
            if json.loads(proc.stdout.readline() or "{}").get("ready") is not True:
                raise RuntimeError("a load generator did not start")

    def level(self, names: list[str], rate: float, seconds: float, t_base: float, announce: bool = False) -> list[dict]:
        start = time.monotonic() + 1.0  # every generator declares its publishers, then all begin together
        parts = [names[g::len(self.procs)] for g in range(len(self.procs))]
        for g, proc in enumerate(self.procs):
            proc.stdin.write(json.dumps({"subjects": parts[g], "rate": rate, "seconds": seconds, "start": start,
                                         "t_base": t_base, "offset": g, "of": len(self.procs),
                                         "prefix": PREFIX, "announce": announce}) + "\n")
            proc.stdin.flush()
        return [json.loads(proc.stdout.readline()) for proc in self.procs]

    def close(self) -> None:
        for proc in self.procs:
            try:
                proc.stdin.write("\n")
                proc.stdin.close()
            except OSError:
                pass
        for proc in self.procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


# --- servers ------------------------------------------------------------------------------------------------


class Servers:
    """K relays or K daemons, one shard each, clients of the router."""

    def __init__(self, kind: str, shards: int, workdir: Path, endpoint: str, config: Path | None):
        self.kind, self.ids = kind, [f"shard{k}" for k in range(shards)]
        if kind == "group":  # K members of one group: rendezvous ownership, the leader's discovery subscription
            self.ids = [f"member{k}" for k in range(shards)]
            self.procs = [DaemonProcess(["--config", str(config), "--mode", "client", "--connect", endpoint,
                                         "--prefix", PREFIX, "--daemon-id", self.ids[k], "--group", "bench"],
                                        workdir, watchdog_usec=None) for k in range(shards)]
            for d in self.procs:
                d.wait_ready()
            self.pids = [d.pid for d in self.procs]
        elif kind == "relay":
            self.procs = [RelayProcess(workdir, endpoint, prefix=PREFIX, connect=True, subjects=shard_chunk(k))
                          for k in range(shards)]
            self.pids = [r.proc.pid for r in self.procs]
        else:
            self.procs = [DaemonProcess(["--config", str(config), "--mode", "client", "--connect", endpoint,
                                         "--prefix", PREFIX, "--daemon-id", self.ids[k], "--subjects", shard_chunk(k)],
                                        workdir, watchdog_usec=None) for k in range(shards)]
            for d in self.procs:
                d.wait_ready()
            self.pids = [d.pid for d in self.procs]

    def cpu_s(self) -> float | None:
        values = [process_cpu_s(pid) for pid in self.pids]
        return None if any(v is None for v in values) else sum(values)

    def counters(self, session) -> dict[str, int] | None:
        """Overruns and drops summed over the daemons (their status); None for relays."""
        if self.kind == "relay":
            return None
        from intentd.protocol import keys
        from intentd.protocol import messages as m

        total = {"overruns": 0, "drops": 0}
        for daemon_id in self.ids:
            replies = [r for r in session.get(keys.status_key(PREFIX, daemon_id), timeout=5) if r.ok is not None]
            if len(replies) != 1:
                raise RuntimeError(f"no status from {daemon_id}")
            status = m.decode_status(replies[0].ok.payload.to_bytes())
            total["overruns"] += status.overruns
            total["drops"] += status.drops
        return total

    def stop(self) -> None:
        for p in self.procs:
            p.stop()


def _level(session, servers: Servers, generators: Generators, subjects: int, shards: int, rate: float,
           seconds: float, t_base: float) -> dict:
    names = [subject_name(i, shards) for i in range(subjects)]
    before = servers.counters(session)
    cpu0 = servers.cpu_s()
    results = generators.level(names, rate, seconds, t_base, announce=servers.kind == "group")
    cpu1 = servers.cpu_s()
    after = servers.counters(session)
    sent = sum(r["sent"] for r in results)
    latencies = np.array([x for r in results for x in r["latency_us"]])
    lost = sum(r["lost"] for r in results)
    gen_cpu = [r["cpu_s"] for r in results]
    row = {"subjects": subjects, "samples": sent, "latency_us": percentiles(latencies), "lost": lost,
           "server_cpu_us_per_sample": None if cpu0 is None or cpu1 is None else (cpu1 - cpu0) / max(1, sent) * 1e6,
           "generator_cpu_us_per_sample": None if None in gen_cpu else sum(gen_cpu) / max(1, sent) * 1e6}
    if after is None:
        overruns, drops = int((latencies > RELAY_LATE_US).sum()), 0
    else:
        overruns, drops = after["overruns"] - before["overruns"], after["drops"] - before["drops"]
    row |= {"overruns": overruns, "drops": drops, "overrun_rate": overruns / max(1, sent),
            "sustained_1pct": overruns <= 0.01 * sent and drops == 0 and lost == 0}
    return row


def _cpu(value) -> str:
    return "   ?" if value is None else f"{value:4.0f}"


def sweep(session, servers: Servers, generators: Generators, shards: int, args, t_base: float, label: str):
    generators.level([subject_name(i, shards) for i in range(2 * shards)], args.rate, 1.0, t_base,
                     announce=servers.kind == "group")  # warm-up
    t_base += 12.0
    rows = []
    for subjects in [s for s in LEVELS if shards <= s <= args.max_subjects]:
        row = _level(session, servers, generators, subjects, shards, args.rate, args.seconds, t_base)
        t_base += args.seconds + 10.0
        row |= {"server": label, "shards": shards}
        rows.append(row)
        lat = row["latency_us"]
        print(f"{label:<16} K={shards} S={subjects:<4} p50 {lat['p50']:8.0f} us  p99 {lat['p99']:8.0f} us  "
              f"{'late' if servers.kind == 'relay' else 'overruns'} {row['overruns']:<5} drops {row['drops']:<4} "
              f"lost {row['lost']:<5} server cpu {_cpu(row['server_cpu_us_per_sample'])} us/sample  generators "
              f"{_cpu(row['generator_cpu_us_per_sample'])} us/sample  "
              f"{'ok at 1%' if row['sustained_1pct'] else 'NOT sustained'}", flush=True)
        if row["lost"] or row["drops"] or row["overrun_rate"] > 0.05:
            break
    return rows, t_base


def best(rows: list[dict]) -> int:
    """The largest level sustained. Unlike ``bench load`` a failed level below it does not count
    against it: 1% of a small level's samples is two or three, which one hiccup of a shared machine
    exceeds, and with K servers there are K times as many chances of one."""
    return max((r["subjects"] for r in rows if r["sustained_1pct"]), default=0)


def run(args: argparse.Namespace) -> int:
    import zenoh

    ks = [int(k) for k in str(args.daemons).split(",") if k.strip()]
    if not ks or min(ks) < 1:
        print("intentd bench load: --daemons takes positive counts, e.g. 1,2,3", file=sys.stderr)
        return 2
    sizes = [int(g) for g in str(args.goals).split(",") if g.strip()]
    work = short_tempdir("intentd-scale-")
    model = bench_model_path(work, args.model)
    configs = {}
    for n_goals in sizes:
        configs[n_goals] = write_bench_config(work / f"scale-{n_goals}.toml", goal_ring(n_goals), model)
        if args.no_forecast:
            with open(configs[n_goals], "a") as f:
                f.write("[posterior]\nforecast = false\n")
    router = RouterProcess(work, free_tcp_endpoint())
    generators = Generators(args.generators, router.endpoint)
    results: list[dict] = []
    t_base = 1000.0
    cores = os.cpu_count()
    print(f"{cores} cores; router + K servers + {args.generators} load generators, goal sets of "
          f"{', '.join(map(str, sizes))}, {args.rate:g} Hz per subject, {args.seconds:g} s per level", flush=True)
    try:
        with zenoh.open(client_config([router.endpoint], mode="client")) as session:
            for k in ks:
                # a relay does no model work: one sweep per K; the daemons, one per goal-set size
                runs = [("relay", None, f"{k} relay(s)")]
                for n_goals in sizes:
                    runs.append(("daemon", n_goals, f"{k} daemon(s) G={n_goals}"))
                    if args.group:
                        runs.append(("group", n_goals, f"{k} grouped G={n_goals}"))
                for kind, n_goals, label in runs:
                    servers = Servers(kind, k, work, router.endpoint, configs[n_goals or sizes[0]])
                    try:
                        time.sleep(0.5)  # the subscriptions reach the router
                        rows, t_base = sweep(session, servers, generators, k, args, t_base, label)
                    finally:
                        servers.stop()
                    for row in rows:
                        row["kind"], row["goals"] = kind, n_goals
                    results += rows
    finally:
        generators.close()
        router.stop()
        shutil.rmtree(work, ignore_errors=True)
    summary: dict[int, dict] = {}
    print()
    print(f"most subjects at {args.rate:g} Hz (<= 1% over budget, no drops, nothing lost), {cores} cores, "
          f"load average {os.getloadavg()[0]:.1f}:")
    print(f"  {'K':>2} {'G':>4} {'daemons':>8} {'relays':>8} {'daemons/relays':>15} {'daemons vs K=1':>15}"
          f"{'   group' if args.group else ''}")
    for k in ks:
        relays = best([r for r in results if r["shards"] == k and r["kind"] == "relay"])
        summary[k] = {"relays": relays, "daemons": {}, "group": {}}
        for n_goals in sizes:
            def of(kind, shards=k):
                return best([r for r in results if r["shards"] == shards and r["kind"] == kind
                             and r["goals"] == n_goals])

            d = summary[k]["daemons"][n_goals] = of("daemon")
            base = of("daemon", 1) if 1 in ks else 0
            ratio = f"{d / relays:.2f}" if relays else "-"
            scale = f"{d / base:.2f}x" if base else "-"
            grouped = ""
            if args.group:
                summary[k]["group"][n_goals] = g = of("group")
                grouped = f" {g:>7}"
            print(f"  {k:>2} {n_goals:>4} {d:>8} {relays:>8} {ratio:>15} {scale:>15}{grouped}   ({cores} cores)")
    print("  (goal: daemons >= 0.9x relays at every K; K=2 >= 1.6x K=1 where the machine has the cores)")
    if args.json:
        Path(args.json).write_text(json.dumps({"cores": cores, "rate_hz": args.rate, "goals": sizes,
                                               "generators": args.generators, "levels": results,
                                               "max_sustained_1pct": summary}, indent=2))
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["generate"]:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        raise SystemExit(generate_main(sys.argv[2:]))
    raise SystemExit("usage: python -m intentd.tools.bench_scale generate --connect ENDPOINT")
