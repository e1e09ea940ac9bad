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
server process's CPU time per sample (all its threads: Zenoh, callbacks, loop; Linux only).

Baseline, first (``--no-baseline`` skips it): the same client and levels against the bare relay
and the queued relay of ``bench e2e``, which do no model work at all. They have no budget to
overrun; an answer later than ``RELAY_LATE_US`` at the client counts as a relay's overrun, and its
levels are judged by the daemon's rules. The most subjects a relay sustains is what the
transport, the Python binding and the client leave on this machine for any server, the daemon
included. A relay republishes the sample (some 100 bytes), while a prediction with its forecast
grows with G (77 kB at G = 100); so after each daemon sweep the bare relay runs once more
answering as many bytes as that daemon's median answer (``relay NN kB``), and the summary gives
the daemon's figure against it: the transport's cost of carrying the answers, at the server and at
the client on the same cores, is then in the baseline as well.

``--daemons 1,2,3``: the same question for K daemons sharing the subjects behind a router, against K
relays, with several load-generator processes (``intentd.tools.bench_scale``).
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

LEVELS = (1, 2, 4, 8, 16, 24, 32, 40, 50, 64, 100)
# a relay has no budget to overrun: an answer it gives later than this (put -> receipt, measured by
# the client) counts as its overrun, so its levels are judged by the daemon's rules
RELAY_LATE_US = 5000.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="model file (default: the packaged model, else a generated one)")
    parser.add_argument("--goals", default="4,10,100", help="goal-set sizes, comma separated (default 4,10,100)")
    parser.add_argument("--rate", type=float, default=120.0, help="samples per second per subject (default 120)")
    parser.add_argument("--seconds", type=float, default=2.0, help="duration of each level (default 2)")
    parser.add_argument("--max-subjects", type=int, default=64, help="largest level tried (default 64)")
    parser.add_argument("--no-forecast", action="store_true", help="serve posteriors only (posterior.forecast = false)")
    parser.add_argument("--forecast-dtype", choices=("f8", "f4"), default="f8",
                        help="the daemon's forecast arrays on the wire (posterior.forecast_dtype; default f8)")
    parser.add_argument("--receive", default="queue",
                        help="the daemon's ways of receiving to sweep, comma separated: queue (the default "
                             "configuration), direct (daemon.receive)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the bare relays (the transport's own limit on this machine)")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    parser.add_argument("--daemons", metavar="K[,K...]",
                        help="sharded: K daemons behind a router against K relays, for each K given (e.g. 1,2,3; "
                             "the daemons once per goal-set size of --goals); see intentd.tools.bench_scale")
    parser.add_argument("--generators", type=int, default=2,
                        help="with --daemons: load-generator processes (default 2)")
    parser.add_argument("--group", action="store_true",
                        help="with --daemons: also K members of one group (rendezvous ownership) beside the static shards")


def _status(session, prefix: str, daemon_id: str):
    from intentd.protocol import keys
    from intentd.protocol import messages as m

    replies = list(session.get(keys.status_key(prefix, daemon_id), timeout=5))
    if len(replies) != 1 or replies[0].ok is None:
        raise RuntimeError("no status reply")
    return m.decode_status(replies[0].ok.payload.to_bytes())


def _level(session, prefix: str, subjects: int, rate: float, seconds: float, goals: np.ndarray, t_base: float,
           server_pid: int | None = None, daemon_id: str | None = "bench") -> dict:
    """One level: ``subjects`` streams at ``rate`` Hz for ``seconds``. ``daemon_id`` None: the server
    is a relay (no status to read; answers later than ``RELAY_LATE_US`` count as its overruns)."""
    from intentd.protocol import messages as m

    names = [f"s{i}" for i in range(subjects)]
    probe = LatencyProbe(session, prefix, names)
    try:
        if not probe.wait_matched():
            raise RuntimeError("server did not subscribe")
        if daemon_id is not None:
            _status(session, prefix, daemon_id)  # a round trip: the answer subscription has propagated
        else:
            time.sleep(0.3)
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
        before = _status(session, prefix, daemon_id) if daemon_id is not None else None
        cpu_before = process_cpu_s(server_pid) if server_pid else None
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
        after = _status(session, prefix, daemon_id) if daemon_id is not None else None
        cpu_after = process_cpu_s(server_pid) if server_pid else None
        latencies = probe.latencies_us()
        lat = percentiles(latencies)
    finally:
        probe.close()
    lost = probe.lost()
    cpu_us = None
    if cpu_before is not None and cpu_after is not None:  # all of the server: Zenoh threads, loop, I/O
        cpu_us = (cpu_after - cpu_before) / len(payloads) * 1e6
    answer_bytes = int(np.median(probe.answer_bytes)) if probe.answer_bytes else None
    row = {"subjects": subjects, "samples": len(payloads), "offered_hz": total_rate, "server_cpu_us_per_sample": cpu_us,
           "achieved_send_hz": len(payloads) / send_s, "latency_us": lat, "lost": lost,
           "answer_bytes_p50": answer_bytes}
    if after is None:  # a relay
        late = int((latencies > RELAY_LATE_US).sum())
        return row | {"overruns": late, "drops": None, "forecasts_skipped": None,
                      "overrun_rate": late / max(1, len(payloads)),
                      "sustained": late == 0 and lost == 0, "sustained_1pct": late <= 0.01 * len(payloads) and lost == 0}
    overruns = after.overruns - before.overruns
    drops = after.drops - before.drops
    skipped = after.model.get("runtime.forecasts_skipped", 0) - before.model.get("runtime.forecasts_skipped", 0)
    return row | {"daemon_latency_us": after.latency_us, "overruns": overruns, "drops": drops,
                  "forecasts_skipped": skipped, "overrun_rate": overruns / max(1, len(payloads)),
                  "sustained": overruns == 0 and drops == 0 and lost == 0,
                  "sustained_1pct": overruns <= 0.01 * len(payloads) and drops == 0 and lost == 0}


def _cpu_text(value: float | None) -> str:
    return "   ?" if value is None else f"{value:4.0f}"


def _sweep(session, prefix: str, label: str, goals: np.ndarray, args, t_base: float, server_pid: int | None,
           daemon_id: str | None) -> tuple[list[dict], float]:
    """Levels 1, 2, 4, ... for one server until one drops, loses or overruns more than 5%."""
    # warm-up, not recorded: first calls grow caches and fill the interpreter's caches
    _level(session, prefix, 2, args.rate, 1.0, goals, t_base, daemon_id=daemon_id)
    t_base += 11.0
    rows = []
    for subjects in [s for s in LEVELS if s <= args.max_subjects]:
        row = _level(session, prefix, subjects, args.rate, args.seconds, goals, t_base, server_pid, daemon_id)
        t_base += args.seconds + 10.0
        row["server"] = label
        rows.append(row)
        lat = row["latency_us"]
        verdict = "ok" if row["sustained"] else ("ok at 1%" if row["sustained_1pct"] else "NOT sustained")
        if daemon_id is None:
            counters = f"late     {row['overruns']:<5} {'':32}lost {row['lost']:<5} {'':23}"
        else:
            counters = (f"overruns {row['overruns']:<5} drops {row['drops']:<5} lost {row['lost']:<5} "
                        f"forecasts skipped {row['forecasts_skipped']:<5}")
        print(f"{label:<13} S={subjects:<4} p50 {lat['p50']:8.0f} us  p99 {lat['p99']:8.0f} us  {counters} "
              f"cpu {_cpu_text(row['server_cpu_us_per_sample'])} us/sample  {verdict}", flush=True)
        # go on past the strict limit while the overrun rate stays small, to show the growth
        if row["lost"] or (row["drops"] or 0) or row["overrun_rate"] > 0.05:
            break
    return rows, t_base


def _best(rows: list[dict], key: str) -> int:
    """The largest level below which every level was sustained."""
    best = 0
    for r in rows:
        if not r[key]:
            break
        best = r["subjects"]
    return best


def _median_answer_bytes(rows: list[dict]) -> int:
    """The median size of a sweep's answers, over its levels (0 when none was answered)."""
    sizes = [row["answer_bytes_p50"] for row in rows if row.get("answer_bytes_p50")]
    return int(np.median(sizes)) if sizes else 0


def _relay_sweep(work: Path, label: str, args, t_base: float, queued: bool = False,
                 answer_bytes: int = 0) -> tuple[list[dict], float]:
    """One relay process, swept as the daemon is (``answer_bytes``: its answers' size, 0 = the sample)."""
    import zenoh

    from intentd.tools.bench_zenoh import RelayProcess

    name = "queued" if queued else f"relay-{answer_bytes}"
    endpoint = f"unixsock-stream/{work}/{name}.sock"
    relay = RelayProcess(work, endpoint, prefix="relay", queued=queued, answer_bytes=answer_bytes)
    session = None
    try:
        session = zenoh.open(client_config([endpoint]))
        rows, t_base = _sweep(session, "relay", label, goal_ring(10), args, t_base, relay.proc.pid, None)
    finally:
        if session is not None:
            session.close()
        relay.stop()
    for row in rows:
        row["answer_bytes"] = answer_bytes or None
    return rows, t_base


def run(args: argparse.Namespace) -> int:
    if args.daemons:
        from intentd.tools.bench_scale import run as run_sharded

        return run_sharded(args)
    import zenoh

    sizes = [int(g) for g in str(args.goals).split(",") if g.strip()]
    work = short_tempdir("intentd-load-")
    model = bench_model_path(work, args.model)
    results: list[dict] = []
    t_base = 1000.0
    # the transport's own limit on this machine: the same client against the bare relays
    baselines = [] if args.no_baseline else [("relay", False), ("queued relay", True)]
    for label, queued in baselines:
        rows, t_base = _relay_sweep(work, label, args, t_base, queued=queued)
        results += rows
    receives = [r.strip() for r in str(args.receive).split(",") if r.strip()]
    labels = []
    sized: dict[int, str] = {}  # answer bytes -> the label of the relay answering as many
    sized_for: dict[str, str | None] = {}  # daemon label -> its sized relay's label
    for n_goals in sizes:
        for receive in receives:
            goals = goal_ring(n_goals)
            config = write_bench_config(work / f"load-{n_goals}.toml", goals, model)
            with open(config, "a") as f:
                f.write(f'[posterior]\nforecast = {"false" if args.no_forecast else "true"}\n'
                        f'forecast_dtype = "{args.forecast_dtype}"\n')
            endpoint = f"unixsock-stream/{work}/load-{n_goals}-{receive}.sock"
            daemon = DaemonProcess(["--config", str(config), "--listen", endpoint, "--prefix", "load",
                                    "--daemon-id", "bench", "--receive", receive], work, watchdog_usec=None)
            # the default way of receiving keeps the plain label; the other says which it is
            label = f"daemon G={n_goals}" if receive == "queue" else f"daemon {receive} G={n_goals}"
            labels.append(label)
            session = None
            try:
                daemon.wait_ready()
                session = zenoh.open(client_config([endpoint]))
                rows, t_base = _sweep(session, "load", label, goals, args, t_base, daemon.pid, "bench")
                for row in rows:
                    row["goals"] = n_goals
                    row["receive"] = receive
                results += rows
            finally:
                if session is not None:
                    session.close()
                daemon.stop()
            answer = _median_answer_bytes(rows)
            if baselines and answer and receive == receives[0] and answer not in sized:
                sized[answer] = f"relay {answer / 1e3:.1f} kB"
                labels.append(sized[answer])
                rows, t_base = _relay_sweep(work, sized[answer], args, t_base, answer_bytes=answer)
                results += rows
            if answer:
                sized_for[label] = sized.get(answer)
    shutil.rmtree(work, ignore_errors=True)
    servers = [label for label, _ in baselines] + labels
    best = {name: _best([r for r in results if r["server"] == name], "sustained") for name in servers}
    best_1pct = {name: _best([r for r in results if r["server"] == name], "sustained_1pct") for name in servers}
    print()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    served = " [forecasts off]" if args.no_forecast else f" [forecasts as {args.forecast_dtype}]"
    print(f"most subjects at {args.rate:g} Hz each (goal: 50 at G=10){served}:")
    print(f"  {'server':<14} {'zero overruns, zero drops':>26} {'<= 1% overruns, zero drops':>28}")
    for name in servers:
        print(f"  {name:<14} {best[name]:>26} {best_1pct[name]:>28}")
    if baselines:
        print(f"  (a relay's overrun: an answer later than {RELAY_LATE_US / 1e3:g} ms at the client)")
    against_sized = {}
    for name, relay_name in sized_for.items():
        if relay_name is None:
            continue
        cpu = {r["subjects"]: r["server_cpu_us_per_sample"] for r in results if r["server"] == name}
        relay_cpu = {r["subjects"]: r["server_cpu_us_per_sample"] for r in results if r["server"] == relay_name}
        common = [s for s in cpu if s in relay_cpu and cpu[s] and relay_cpu[s]]
        against_sized[name] = {"relay": relay_name, "subjects_1pct": best_1pct[name],
                               "relay_subjects_1pct": best_1pct[relay_name],
                               "server_cpu_us_per_sample": {str(s): [cpu[s], relay_cpu[s]] for s in common}}
    if against_sized:
        print("against a relay answering as many bytes as the daemon (<= 1% overruns; server CPU us/sample, "
              "daemon / relay, by subjects):")
        for name, row in against_sized.items():
            cpu_text = "  ".join(f"S={s} {d:.0f}/{r:.0f}" for s, (d, r) in row["server_cpu_us_per_sample"].items())
            print(f"  {name:<14} {row['subjects_1pct']:>3} against {row['relay_subjects_1pct']:>3} ({row['relay']})  "
                  f"{cpu_text}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rate_hz": args.rate, "seconds_per_level": args.seconds,
                                               "forecast": not args.no_forecast, "model": model,
                                               "forecast_dtype": args.forecast_dtype,
                                               "levels": results, "max_sustained": best,
                                               "max_sustained_1pct_overruns": best_1pct,
                                               "against_sized_relay": against_sized,
                                               "relay_late_us": RELAY_LATE_US}, indent=2))
    return 0
