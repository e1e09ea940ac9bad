"""``intentd bench load``: how many subjects at 120 Hz the daemon sustains, and latency vs goals.

The daemon runs in its own process (loopback unix socket, its default 2 ms budget, forecasts on).
For each goal-set size G (default 4, 10, 100) the client streams S subjects at ``--rate`` Hz each
(their samples spread evenly over the period, as independent trackers would be), for S = 1, 2, 4,
... up to ``--max-subjects``, ``--seconds`` per level. A level is *sustained* when the daemon's
status shows zero overruns and zero drops over it and every sample was answered. The sweep of a G
stops once a level drops or loses samples or overruns more than 5% of them (bounded time); a
warm-up second before each sweep is not recorded. Each subject's stream is a reach restarted
every second (``reach: "start"``), so beliefs stay within the model's horizon.

Reported per level: client-measured put -> prediction latency p50/p99/max, the daemon's own
processing latency p50/p99 (status), overruns, drops, forecasts skipped, samples lost, and the
daemon process's CPU time per sample (all its threads: Zenoh, callbacks, loop; Linux only).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from intentd.tools.bench_zenoh import (
    DaemonProcess,
    LatencyProbe,
    bench_model_path,
    client_config,
    goal_ring,
    percentiles,
    process_cpu_s,
    reach_samples,
    short_tempdir,
    write_bench_config,
)

LEVELS = (1, 2, 4, 8, 16, 32, 50, 64, 100)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="model file (default: the packaged model, else a generated one)")
    parser.add_argument("--goals", default="4,10,100", help="goal-set sizes, comma separated (default 4,10,100)")
    parser.add_argument("--rate", type=float, default=120.0, help="samples per second per subject (default 120)")
    parser.add_argument("--seconds", type=float, default=2.0, help="duration of each level (default 2)")
    parser.add_argument("--max-subjects", type=int, default=64, help="largest level tried (default 64)")
    parser.add_argument("--no-forecast", action="store_true", help="serve posteriors only (posterior.forecast = false)")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")


def _status(session, prefix: str, daemon_id: str):
    from intentd.protocol import keys
    from intentd.protocol import messages as m

    replies = list(session.get(keys.status_key(prefix, daemon_id), timeout=5))
    if len(replies) != 1 or replies[0].ok is None:
        raise RuntimeError("no status reply")
    return m.decode_status(replies[0].ok.payload.to_bytes())


def _level(session, prefix: str, subjects: int, rate: float, seconds: float, goals: np.ndarray, t_base: float,
           daemon_pid: int | None = None) -> dict:
    from intentd.protocol import messages as m

    names = [f"s{i}" for i in range(subjects)]
    probe = LatencyProbe(session, prefix, names)
    try:
        if not probe.wait_matched():
            raise RuntimeError("daemon did not subscribe")
        _status(session, prefix, "bench")  # a round trip: the answer subscription has propagated
        per_subject = int(seconds * rate)
        reach_len = int(rate)  # one reach per second
        t, p = reach_samples(reach_len, rate, goals[0])
        payloads = []
        for k in range(per_subject):
            i = k % reach_len
            for s, name in enumerate(names):
                sample = m.HandSample(t=t_base + k / rate + s * 1e-6, seq=k, p=tuple(p[i] + 0.01 * s),
                                      reach="start" if i == 0 else None)
                payloads.append((name, k, m.encode_hand(sample)))
        before = _status(session, prefix, "bench")
        cpu_before = process_cpu_s(daemon_pid) if daemon_pid else None
        total_rate = rate * subjects
        start = time.perf_counter()
        for j, (name, seq, payload) in enumerate(payloads):
            delay = start + j / total_rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            probe.put(name, seq, payload)
        send_s = time.perf_counter() - start
        deadline = time.monotonic() + 5
        while probe.lost() and time.monotonic() < deadline:
            time.sleep(0.05)
        after = _status(session, prefix, "bench")
        cpu_after = process_cpu_s(daemon_pid) if daemon_pid else None
        lat = percentiles(probe.latencies_us())
    finally:
        probe.close()
    overruns = after.overruns - before.overruns
    drops = after.drops - before.drops
    skipped = after.model.get("runtime.forecasts_skipped", 0) - before.model.get("runtime.forecasts_skipped", 0)
    lost = probe.lost()
    cpu_us = None
    if cpu_before is not None and cpu_after is not None:  # all of the daemon: Zenoh threads, loop, I/O
        cpu_us = (cpu_after - cpu_before) / len(payloads) * 1e6
    return {"subjects": subjects, "samples": len(payloads), "offered_hz": total_rate, "daemon_cpu_us_per_sample": cpu_us,
            "achieved_send_hz": len(payloads) / send_s, "latency_us": lat,
            "daemon_latency_us": after.latency_us, "overruns": overruns, "drops": drops,
            "forecasts_skipped": skipped, "lost": lost, "overrun_rate": overruns / max(1, len(payloads)),
            "sustained": overruns == 0 and drops == 0 and lost == 0,
            "sustained_1pct": overruns <= 0.01 * len(payloads) and drops == 0 and lost == 0}


def _cpu_text(value: float | None) -> str:
    return "   ?" if value is None else f"{value:4.0f}"


def run(args: argparse.Namespace) -> int:
    import zenoh

    sizes = [int(g) for g in str(args.goals).split(",") if g.strip()]
    work = short_tempdir("intentd-load-")
    model = bench_model_path(work, args.model)
    results = []
    t_base = 1000.0
    for n_goals in sizes:
        goals = goal_ring(n_goals)
        config = write_bench_config(work / f"load-{n_goals}.toml", goals, model)
        if args.no_forecast:
            with open(config, "a") as f:
                f.write("[posterior]\nforecast = false\n")
        endpoint = f"unixsock-stream/{work}/load-{n_goals}.sock"
        daemon = DaemonProcess(["--config", str(config), "--listen", endpoint, "--prefix", "load",
                                "--daemon-id", "bench"], work, watchdog_usec=None)
        session = None
        try:
            daemon.wait_ready()
            session = zenoh.open(client_config([endpoint]))
            # warm-up, not recorded: first calls grow caches and fill the interpreter's caches
            _level(session, "load", 2, args.rate, 1.0, goals, t_base)
            t_base += 11.0
            for subjects in [s for s in LEVELS if s <= args.max_subjects]:
                row = _level(session, "load", subjects, args.rate, args.seconds, goals, t_base, daemon.pid)
                t_base += args.seconds + 10.0
                row["goals"] = n_goals
                results.append(row)
                lat = row["latency_us"]
                print(f"G={n_goals:<4} S={subjects:<4} p50 {lat['p50']:8.0f} us  p99 {lat['p99']:8.0f} us  "
                      f"overruns {row['overruns']:<5} drops {row['drops']:<5} lost {row['lost']:<5} "
                      f"forecasts skipped {row['forecasts_skipped']:<5} "
                      f"daemon cpu {_cpu_text(row['daemon_cpu_us_per_sample'])} us/sample  "
                      f"{'ok' if row['sustained'] else ('ok at 1%' if row['sustained_1pct'] else 'NOT sustained')}",
                      flush=True)
                # go on past the strict limit while the overrun rate stays small, to show the growth
                if row["drops"] or row["lost"] or row["overrun_rate"] > 0.05:
                    break
        finally:
            if session is not None:
                session.close()
            daemon.stop()
    shutil.rmtree(work, ignore_errors=True)
    best, best_1pct = {}, {}
    for n_goals in sizes:
        rows = [r for r in results if r["goals"] == n_goals]
        # the largest level below which every level was sustained
        for key, into in (("sustained", best), ("sustained_1pct", best_1pct)):
            into[n_goals] = 0
            for r in rows:
                if not r[key]:
                    break
                into[n_goals] = r["subjects"]
    print()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"most subjects at {args.rate:g} Hz each (goal: 50 at G=10){' [forecasts off]' if args.no_forecast else ''}:")
    print(f"  {'G':<5} {'zero overruns, zero drops':>26} {'<= 1% overruns, zero drops':>28}")
    for n_goals in sizes:
        print(f"  {n_goals:<5} {best[n_goals]:>26} {best_1pct[n_goals]:>28}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rate_hz": args.rate, "seconds_per_level": args.seconds,
                                               "forecast": not args.no_forecast, "model": model,
                                               "levels": results, "max_sustained": best,
                                               "max_sustained_1pct_overruns": best_1pct}, indent=2))
    return 0
