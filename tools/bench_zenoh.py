"""``intentd bench e2e``: hand-sample-to-prediction latency through the daemon, against a bare relay.

Three servers run in their own processes on loopback unix sockets: the daemon (``intentd run``,
its model, a G-goal set); a bare Zenoh relay that decodes each hand sample in its subscriber
callback and republishes it with no model (``python -m intentd.tools.bench_zenoh relay``); and
the same relay ``--queued``, which first hands each sample from the Zenoh thread to a loop thread
through the daemon's own ``Inbox`` (as the daemon must: it never works on a Zenoh thread). One
client process publishes the same payloads at the same rate to each, alternating rounds (relay,
queued relay, daemon, relay, ...) so all see the same machine noise, and measures put -> receipt
of the answer for each sequence number. daemon / relay of p50 and p99 is the daemon's overhead
over the transport alone (the goal is stated against it); daemon / queued relay is the model's
own share, the hand-over being part of both. The daemon's own share (inbox arrival to
publication, from its status) is printed too.

Also what tests and ``bench load`` share: a client session configuration, the daemon
as a child process with its own sd_notify socket (``DaemonProcess``), and the relay.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

MSGPACK = "application/msgpack"


# --- shared pieces ------------------------------------------------------------------------------


def client_config(connect: list[str], listen: list[str] | None = None, mode: str = "peer"):
    """A loopback session: explicit endpoints, multicast scouting and shared memory off."""
    import zenoh

    return zenoh.Config.from_json5(json.dumps({
        "mode": mode,
        "listen": {"endpoints": list(listen or [])},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }))


def short_tempdir(prefix: str = "intentd-") -> Path:
    """A temporary directory with a short path (unix socket paths are limited to 107 bytes)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp" if os.path.isdir("/tmp") else None))


class NotifyListener:
    """An sd_notify socket of our own: collects the datagrams a child sends to NOTIFY_SOCKET."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            with self._cond:
                for line in data.decode(errors="replace").split("\n"):
                    self.messages.append((time.monotonic(), line))
                self._cond.notify_all()

    def lines(self, key: str) -> list[str]:
        with self._cond:
            return [line for _, line in self.messages if line.startswith(key)]

    def wait_for(self, key: str, count: int = 1, timeout: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while len([1 for _, line in self.messages if line.startswith(key)]) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=1)
        self.sock.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass


class DaemonProcess:
    """``intentd run`` as a child process with a notify socket, WATCHDOG_USEC and WATCHDOG_PID.

    The child is started through ``sh -c 'WATCHDOG_PID=$$ exec python ...'`` so the watchdog PID is
    the daemon's own (exec keeps the shell's PID). stderr goes to ``log_path``.
    """

    def __init__(self, args: list[str], workdir: Path, watchdog_usec: int | None = 2_000_000,
                 env: dict | None = None):
        self.workdir = Path(workdir)
        self.notify = NotifyListener(self.workdir / f"notify-{time.monotonic_ns()}.sock")
        self.log_path = self.workdir / f"daemon-{time.monotonic_ns()}.log"
        child_env = dict(os.environ if env is None else env)
        child_env["NOTIFY_SOCKET"] = self.notify.path
        child_env.pop("JOURNAL_STREAM", None)
        child_env["PYTHONUNBUFFERED"] = "1"
        if watchdog_usec:
            child_env["WATCHDOG_USEC"] = str(int(watchdog_usec))
        command = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "intentd.tools.cli", "run", *args])
        prefix = "WATCHDOG_PID=$$; export WATCHDOG_PID; " if watchdog_usec else ""
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(["/bin/sh", "-c", prefix + "exec " + command], env=child_env,
                                     stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.notify.wait_for("READY=1", timeout=0.2):
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"daemon exited with {self.proc.returncode}:\n{self.log()}")
        raise RuntimeError(f"daemon not ready within {timeout} s:\n{self.log()}")

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait; SIGKILL (and return -9) only if it hangs."""
        self.signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return -9
        finally:
            self._log.close()
            self.notify.close()


def relay_main(argv: list[str]) -> int:
    """The bare relay: decode each hand sample, republish its bytes on the prediction key.

    ``--queued``: the same, through the daemon's own receiving path -- the subscriber's callback
    puts the sample into an ``Inbox`` and a loop thread waits on it, pops, decodes and publishes --
    so the relay pays the daemon's hand-over from the Zenoh thread to its loop, and nothing else.

    ``--answer-bytes N``: answer instead with a msgpack map of the sample's ``seq`` and ``N`` bytes
    of padding, packed per sample: a relay whose answers are as large as the daemon's predictions
    (a forecast at 100 goals is some 77 kB), so the transport's cost of carrying them, to the
    server and to the client on the same cores, is in the baseline too.
    """
    import msgpack
    import zenoh

    from intentd.daemon.inbox import HAND, Inbox
    from intentd.protocol import keys
    from intentd.protocol.messages import DecodeError, decode_hand

    parser = argparse.ArgumentParser(prog="bench_zenoh relay")
    parser.add_argument("--listen", help="listen here (peer mode)")
    parser.add_argument("--connect", help="connect to this router instead (client mode)")
    parser.add_argument("--subjects", default="*", help="the subjects relayed, one key-expression chunk (default *)")
    parser.add_argument("--prefix", default="relay")
    parser.add_argument("--ready-file", required=True)
    parser.add_argument("--queued", action="store_true", help="hand samples over to a loop thread first")
    parser.add_argument("--answer-bytes", type=int, default=0,
                        help="answer with a map of the sample's seq and this many bytes of padding (default 0: "
                             "republish the sample's own bytes)")
    args = parser.parse_args(argv)
    padding = bytes(max(0, args.answer_bytes))
    stop = threading.Event()
    inbox = Inbox(4096)

    def request_stop(*_):
        stop.set()
        inbox.wake()

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    if args.queued:
        sys.setswitchinterval(0.0005)  # as the daemon
    if args.connect:
        session = zenoh.open(client_config([args.connect], mode="client"))
    else:
        session = zenoh.open(client_config([], [args.listen]))
    try:
        publishers: dict[str, object] = {}

        def relay(key: str, payload: bytes) -> None:
            subject = keys.parse_subject(args.prefix, key, "hand")
            if subject is None:
                return
            sample = decode_hand(payload)
            if isinstance(sample, DecodeError):
                return
            if padding:
                payload = msgpack.packb({"v": 1, "kind": "prediction", "seq": sample.seq, "state": "reaching",
                                         "pad": padding})
            pub = publishers.get(subject)
            if pub is None:
                pub = publishers[subject] = session.declare_publisher(
                    keys.prediction_key(args.prefix, subject), encoding=MSGPACK)
            pub.put(payload)

        if args.queued:
            def on_hand(sample):
                inbox.put(HAND, str(sample.key_expr), sample.payload.to_bytes())
        else:
            def on_hand(sample):
                relay(str(sample.key_expr), sample.payload.to_bytes())

        session.declare_subscriber(keys.hand_selector(args.prefix, args.subjects),
                                   zenoh.handlers.Callback(on_hand, indirect=False))
        Path(args.ready_file).write_text("ready")
        while not stop.is_set():
            if not args.queued:
                stop.wait()
                break
            inbox.wait(0.05)
            while (item := inbox.pop()) is not None:
                relay(item.key, item.payload)
    finally:
        session.close()
    return 0


class RelayProcess:
    """The relay as a child process: listening on ``endpoint``, or (``connect``) a client of that router."""

    def __init__(self, workdir: Path, endpoint: str, prefix: str = "relay", queued: bool = False,
                 connect: bool = False, subjects: str = "*", answer_bytes: int = 0):
        ready = Path(workdir) / f"{prefix}-{time.monotonic_ns()}.ready"
        self.proc = subprocess.Popen([sys.executable, "-m", "intentd.tools.bench_zenoh", "relay",
                                      "--connect" if connect else "--listen", endpoint, "--subjects", subjects,
                                      "--prefix", prefix, "--ready-file", str(ready), *(["--queued"] if queued else []),
                                      *(["--answer-bytes", str(answer_bytes)] if answer_bytes else [])],
                                     start_new_session=True)
        deadline = time.monotonic() + 30
        while not ready.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("relay did not start")
            time.sleep(0.02)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def goal_ring(n_goals: int, radius: float = 0.3, centre=(0.5, 0.0, 0.05)) -> np.ndarray:
    angles = 2 * np.pi * np.arange(n_goals) / n_goals
    return np.asarray(centre) + radius * np.c_[np.cos(angles), np.sin(angles), np.zeros(n_goals)]


def write_bench_config(path: Path, goals: np.ndarray, model: str, budget_ms: float = 2.0) -> Path:
    ids = ", ".join(f'"g{i}"' for i in range(len(goals)))
    rows = ", ".join("[" + ", ".join(repr(float(c)) for c in g) + "]" for g in goals)
    Path(path).write_text(
        f'[daemon]\nmodel = "{model}"\nbudget_ms = {budget_ms}\ndefault_goal_set = "bench"\n'
        f"status_period_s = 0.5\n[goal_sets.bench]\nids = [{ids}]\npositions = [{rows}]\n")
    return Path(path)


def bench_model_path(workdir: Path, model: str | None) -> str:
    """The model to serve: the given file, the packaged default, or a generated well-posed one."""
    if model:
        return model
    from intentd.daemon.model.loader import default_model_path

    if default_model_path().exists():
        return str(default_model_path())
    return str(write_random_model(Path(workdir) / "bench-model.json"))


def write_random_model(path: Path, seed: int = 0, dt: float = 1 / 120) -> Path:
    """A well-posed inverse-LQR model from random PSD M, Mf (benchmarks when no trained model ships)."""
    from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
    from intentd.daemon.model.lqr import InverseLQR
    from intentd.daemon.model.posterior import Horizon
    from intentd.protocol.modelfile import write_model_file

    rng = np.random.default_rng(seed)
    F = rng.normal(size=(13, 13)) * 0.3
    H = rng.normal(size=(10, 10)) * 0.3
    lengths = (60, 120, 180)
    model = InverseLQRPredictor(lqr=InverseLQR(F @ F.T + 0.5 * np.eye(13), H @ H.T + np.eye(10), dt, k_max=180),
                                horizon=Horizon("hypotheses", lengths, tuple(np.log(np.full(3, 1 / 3)))))
    write_model_file(path, model.to_dict())
    return Path(path)


def reach_samples(n: int, rate: float, goal: np.ndarray, t0: float = 100.0, seed: int = 0):
    """Times and positions of a minimum-jerk reach of ``n`` samples at ``rate`` Hz (then held)."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    duration = min(1.0, n / rate)
    s = np.clip((t - t0) / duration, 0, 1)[:, None]
    start = np.array([0.1, 0.0, 0.3])
    p = start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return t, p + rng.normal(0, 0.0005, p.shape)


class LatencyProbe:
    """Publishes hand samples for subjects and times the answers on ``{prefix}/{subject}/prediction``."""

    def __init__(self, session, prefix: str, subjects: list[str]):
        import zenoh

        from intentd.protocol import keys

        self.session = session
        self.prefix = prefix
        self.sent: dict[tuple[str, int], float] = {}
        self.received: dict[tuple[str, int], float] = {}
        self.answer_bytes: list[int] = []  # the size of every answer received
        self._lock = threading.Lock()
        self.publishers = {s: session.declare_publisher(keys.hand_key(prefix, s), encoding=MSGPACK,
                                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                                        express=True)
                           for s in subjects}

        def on_prediction(sample):
            now = time.perf_counter()
            key = str(sample.key_expr)
            subject = keys.parse_subject(prefix, key, "prediction")
            payload = sample.payload.to_bytes()
            seq = _seq_of(payload)
            if subject is not None and seq is not None:
                with self._lock:
                    self.received.setdefault((subject, seq), now)
                    self.answer_bytes.append(len(payload))

        self.subscriber = session.declare_subscriber(keys.prediction_selector(prefix),
                                                     zenoh.handlers.Callback(on_prediction, indirect=False))

    def wait_matched(self, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(p.matching_status.matching for p in self.publishers.values()):
                return True
            time.sleep(0.01)
        return False

    def put(self, subject: str, seq: int, payload: bytes) -> None:
        self.sent[(subject, seq)] = time.perf_counter()
        self.publishers[subject].put(payload)

    def latencies_us(self, seqs: range | None = None) -> np.ndarray:
        """Put -> receipt of every answered sample (``seqs``: only those sequence numbers)."""
        with self._lock:
            return np.array([(self.received[k] - t) * 1e6 for k, t in self.sent.items()
                             if k in self.received and (seqs is None or k[1] in seqs)])

    def lost(self) -> int:
        with self._lock:
            return sum(1 for k in self.sent if k not in self.received)

    def close(self) -> None:
        self.subscriber.undeclare()
        for p in self.publishers.values():
            p.undeclare()


def _seq_of(payload: bytes) -> int | None:
    import msgpack

    try:
        obj = msgpack.unpackb(payload, raw=False)
        seq = obj.get("seq")
        return seq if isinstance(seq, int) and obj.get("state", "reaching") == "reaching" else None
    except Exception:
        return None


def paced(n: int, rate: float):
    """Yield 0..n-1 at ``rate`` Hz (absolute deadlines, so lateness does not accumulate)."""
    start = time.perf_counter()
    for i in range(n):
        delay = start + i / rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        yield i


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``; None elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def percentiles(lat_us: np.ndarray) -> dict:
    if not len(lat_us):
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    p50, p99 = np.percentile(lat_us, [50, 99])
    return {"n": int(len(lat_us)), "p50": float(p50), "p99": float(p99), "max": float(lat_us.max())}


# --- the benchmark --------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="model file (default: the packaged model, else a generated one)")
    parser.add_argument("--goals", type=int, default=10, help="goals in the goal set (default 10)")
    parser.add_argument("--rate", type=float, default=120.0, help="hand samples per second (default 120)")
    parser.add_argument("--samples", type=int, default=360, help="samples per round (default 360)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds per server, alternating (default 5)")
    parser.add_argument("--no-forecast", action="store_true", help="serve posteriors only (posterior.forecast = false)")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON")


SERVERS = (("relay", "relay"), ("queued relay", "queued"), ("daemon", "bench"), ("daemon queue", "benchq"))


def run(args: argparse.Namespace) -> int:
    import zenoh

    from intentd.protocol import keys
    from intentd.protocol import messages as m

    work = short_tempdir("intentd-e2e-")
    goals = goal_ring(args.goals)
    model = bench_model_path(work, args.model)
    endpoint = {prefix: f"unixsock-stream/{work}/{prefix}.sock" for _, prefix in SERVERS}
    config = write_bench_config(work / "bench.toml", goals, model)
    if args.no_forecast:
        with open(config, "a") as f:
            f.write("[posterior]\nforecast = false\n")
    # the same daemon twice: samples handled on the Zenoh thread (the default), and handed to the
    # loop thread through the queue (receive = "queue", the design before)
    daemons = [DaemonProcess(["--config", str(config), "--listen", endpoint[prefix], "--prefix", prefix,
                              "--daemon-id", prefix, "--receive", receive], work, watchdog_usec=None)
               for prefix, receive in (("bench", "direct"), ("benchq", "queue"))]
    relays: list[RelayProcess] = []
    session = None
    try:
        for daemon in daemons:
            daemon.wait_ready()
        relays.append(RelayProcess(work, endpoint["relay"]))
        relays.append(RelayProcess(work, endpoint["queued"], prefix="queued", queued=True))
        session = zenoh.open(client_config(list(endpoint.values())))
        probes = {name: LatencyProbe(session, prefix, ["s0"]) for name, prefix in SERVERS}
        for name, probe in probes.items():
            if not probe.wait_matched():
                raise RuntimeError(f"{name} did not subscribe")
        time.sleep(0.3)  # let the answer subscriptions propagate both ways
        t, p = reach_samples(args.samples, args.rate, goals[0])
        seq = 0
        rounds: dict[str, list[range]] = {name: [] for name in probes}
        for _ in range(args.rounds):
            for name in probes:
                probe, first = probes[name], seq
                for i in paced(args.samples, args.rate):
                    msg = m.HandSample(t=float(t[0]) + seq / args.rate, seq=seq, p=tuple(p[i]),  # sender clock at the rate
                                       reach="start" if i == 0 else None)
                    probe.put("s0", seq, m.encode_hand(msg))
                    seq += 1
                rounds[name].append(range(first, seq))
                time.sleep(0.2)
        time.sleep(0.5)
        results = {name: percentiles(probe.latencies_us()) | {"lost": probe.lost()} for name, probe in probes.items()}
        per_round = {name: [percentiles(probes[name].latencies_us(r)) for r in rounds[name]] for name in probes}
        # the daemon's own share: receipt -> prediction published (its status)
        replies = list(session.get(keys.status_key("bench", "bench"), timeout=5))
        status = m.decode_status(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok is not None else None
        internal = status.latency_us if isinstance(status, m.Status) else None
    finally:
        if session is not None:
            session.close()
        for relay in relays:
            relay.stop()
        rcs = [daemon.stop() for daemon in daemons]
        shutil.rmtree(work, ignore_errors=True)
    r = results["relay"]

    def round_ratios(name: str) -> dict:
        """Per round, the server's percentile over the relay's in the same round; their median."""
        out = {}
        for q in ("p50", "p99"):
            ratios = [a[q] / b[q] for a, b in zip(per_round[name], per_round["relay"])]
            out[q] = float(np.median(ratios))
            out[f"{q}_rounds"] = ratios
        return out

    ratios = {name: round_ratios(name) for name, _ in SERVERS if name != "relay"}
    out = {"goals": args.goals, "rate_hz": args.rate, "samples_per_server": args.samples * args.rounds,
           "rounds": args.rounds, "model": model, "servers_us": results, "rounds_us": per_round,
           "relay_us": r, "queued_relay_us": results["queued relay"], "daemon_us": results["daemon"],
           "daemon_queue_us": results["daemon queue"],
           "ratio": ratios["daemon"], "ratio_queue_daemon": ratios["daemon queue"],
           "ratio_queued_relay": ratios["queued relay"],
           "goal": {"p50": 1.15, "p99": 1.5}, "daemon_exit": rcs, "forecast": not args.no_forecast,
           "daemon_internal_us": internal, "cores": os.cpu_count(), "load_average": os.getloadavg()}
    print(f"sample put -> prediction receipt, G={args.goals}, {args.rate:g} Hz, {args.rounds} alternating rounds of "
          f"{args.samples} samples per server, separate processes, unix sockets, forecast "
          f"{'off' if args.no_forecast else 'on'}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    print(f"{'':14} {'n':>6} {'p50 us':>9} {'p99 us':>9} {'max us':>9} {'lost':>5}")
    for name, _ in SERVERS:
        row = results[name]
        print(f"{name:14} {row['n']:>6} {row['p50']:>9.0f} {row['p99']:>9.0f} {row['max']:>9.0f} {row['lost']:>5}")
    print("over the relay in the same round, median over rounds (and each round's):")
    for name, ratio in ratios.items():
        rounds_text = " ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(ratio["p50_rounds"], ratio["p99_rounds"]))
        print(f"{name + '/relay':20} p50 {ratio['p50']:.2f}  p99 {ratio['p99']:.2f}   rounds p50/p99: {rounds_text}")
    print("goal: daemon/relay p50 <= 1.15 (stretch 1.1), p99 <= 1.5; 'daemon queue' is the same daemon with "
          "receive = \"queue\" (every sample handed to the loop thread)")
    if internal is not None:
        print(f"daemon's own share (receipt -> published, its status over the last samples): "
              f"p50 {internal['p50']:.0f} us, p99 {internal['p99']:.0f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["relay"]:
        sys.exit(relay_main(sys.argv[2:]))
    sys.exit("usage: python -m intentd.tools.bench_zenoh relay --listen ENDPOINT --ready-file PATH")
