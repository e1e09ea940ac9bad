"""``intentd record``: every key under a prefix into one MCAP file, a channel per key.

    intentd record --out session.mcap --connect tcp/127.0.0.1:7447
    intentd record --out session.mcap --prefix intentd --duration 60 --ros2

Subscribes to ``{prefix}/**`` (hand, gaze, goal sets, predictions, robot state and events) and to
``{prefix}/@daemon/*/status`` and ``.../errors`` (``**`` never matches the verbatim ``@daemon``
chunk), and writes each sample's payload as it arrived, stamped with its receive time (layout:
:mod:`intentd.tools.mcap_log`). ``--ros2`` adds a ROS 2 (CDR) channel per subject's predictions.

Receiving: a Zenoh callback only appends to a queue; this thread writes, so the file is written from
one thread. Progress (messages, channels, MiB) goes to stderr every ``--progress`` seconds. SIGINT
and SIGTERM stop cleanly: what is queued is written, then the summary; the exit status is 0. A
killed recorder leaves a readable file without summary (at most ``mcap_log.FLUSH_S`` of data lost).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections import deque

import zenoh

from intentd.protocol import keys
from intentd.sim_bridge.session import add_zenoh_arguments, config_from_args, names_error
from intentd.tools.mcap_log import SessionWriter


class SessionRecorder:
    """Subscriptions on ``session`` that feed a :class:`SessionWriter`: drain with :meth:`poll` from
    one thread, or :meth:`start` a writer thread of its own (``intentd demo --record``)."""

    def __init__(self, session: zenoh.Session, writer: SessionWriter):
        self.writer = writer
        self._queue: deque[tuple[str, bytes, int]] = deque()
        self._wake = threading.Event()
        prefix = writer.prefix

        def on_sample(sample: zenoh.Sample) -> None:
            self._queue.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
            self._wake.set()

        handler = lambda: zenoh.handlers.Callback(on_sample, indirect=False)  # noqa: E731
        self._subscribers = [session.declare_subscriber(selector, handler()) for selector in
                             (f"{prefix}/**", keys.status_selector(prefix), keys.errors_selector(prefix))]
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> "SessionRecorder":
        """Write from a thread of its own until :meth:`close`."""
        def loop() -> None:
            while not self._stop.is_set():
                self.poll(timeout=0.05)

        self._thread = threading.Thread(target=loop, name="mcap-recorder", daemon=True)
        self._thread.start()
        return self

    def poll(self, timeout: float = 0.0) -> int:
        """Write what has arrived (waiting up to ``timeout`` for something); returns the count."""
        if not self._queue and timeout > 0:
            self._wake.wait(timeout)
        self._wake.clear()
        n = 0
        while self._queue:
            key, payload, t_ns = self._queue.popleft()
            self.writer.add(key, payload, t_ns)
            n += 1
        return n

    def close(self) -> None:
        """Undeclare, then write what is still queued (the writer stays open: the caller closes it)."""
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        if self._thread is not None:
            self._stop.set()
            self._wake.set()
            self._thread.join()
            self._thread = None
        self.poll()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="the MCAP file to write")
    parser.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix to record (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=0.0, metavar="SECONDS",
                        help="stop after this long (default: until SIGINT or SIGTERM)")
    parser.add_argument("--ros2", action="store_true",
                        help="also write each prediction as intentd_msgs/msg/Prediction (CDR) for ROS tooling")
    parser.add_argument("--ros2-namespace", default="/intentd",
                        help="namespace of the ROS 2 prediction channels (default: %(default)s)")
    parser.add_argument("--progress", type=float, default=5.0, metavar="SECONDS",
                        help="progress line period on stderr (default: %(default)s; 0: none)")
    add_zenoh_arguments(parser)


def _line(writer: SessionWriter, elapsed: float) -> str:
    extra = f", {writer.ros2_messages} ROS 2" if writer.ros2 else ""
    return (f"intentd record: {elapsed:.0f} s, {writer.messages} messages{extra} on {writer.channels} channels, "
            f"{writer.bytes / 2**20:.2f} MiB -> {writer.path}")


def run(args: argparse.Namespace) -> int:
    bad = names_error(args, "record")
    if bad is not None:
        return bad
    if args.ros2:
        from intentd.protocol.ros2_msgs import topic_name_problem

        problem = topic_name_problem(args.ros2_namespace)
        if problem is not None:
            print(f"intentd record: --ros2-namespace: {problem}", file=sys.stderr)
            return 2
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        writer = SessionWriter(args.out, args.prefix, ros2=args.ros2, ros2_namespace=args.ros2_namespace)
    except OSError as exc:
        print(f"intentd record: cannot write {args.out}: {exc}", file=sys.stderr)
        return 2
    start = time.monotonic()
    try:
        with zenoh.open(config_from_args(args)) as session:
            recorder = SessionRecorder(session, writer)
            print(f"intentd record: recording {args.prefix}/** into {args.out} (Ctrl-C stops)", file=sys.stderr,
                  flush=True)
            next_line = start + args.progress
            while not stop.is_set():
                recorder.poll(timeout=0.05)
                now = time.monotonic()
                if args.duration and now - start >= args.duration:
                    break
                if args.progress and now >= next_line:
                    print(_line(writer, now - start), file=sys.stderr, flush=True)
                    next_line = now + args.progress
            recorder.close()
    finally:
        writer.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(_line(writer, time.monotonic() - start) + " (closed)", file=sys.stderr)
    return 0
