"""A Zenoh router in a process of its own, for tests, benchmarks and a one-host deployment.

    python -m intentd.tools.router --listen tcp/127.0.0.1:7447 [--ready-file PATH]

A router is the Zenoh node that relays between clients (and between peers that cannot reach each
other): daemons and their users in client mode connect to it and to nothing else, so no daemon
listens on a port of its own and any number of them share a host. This one is zenoh-python's
session in ``router`` mode -- the same routing code as the ``zenohd`` binary, without its plugins
-- with multicast scouting off, so it serves exactly the endpoints it is given. It runs until
SIGTERM or SIGINT. ``RouterProcess`` starts one and waits until it listens.
"""
from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

__all__ = ["RouterProcess", "free_tcp_endpoint", "router_config", "spawn_until_ready", "stop_process"]


def router_config(listen: list[str]):
    import zenoh

    return zenoh.Config.from_json5(json.dumps({
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
        "timestamping": {"enabled": {"router": True, "peer": True, "client": True}},
    }))


def free_tcp_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` with a port the kernel had free a moment ago (loopback only)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def main(argv: list[str] | None = None) -> int:
    import zenoh

    parser = argparse.ArgumentParser(prog="python -m intentd.tools.router",
                                     description="a Zenoh router (zenoh-python, router mode) on the given endpoints")
    parser.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--ready-file", metavar="PATH", help="written once the router listens")
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(router_config(args.listen)) as session:
        print(f"router {session.zid()} listening on {', '.join(args.listen)}", file=sys.stderr, flush=True)
        if args.ready_file:
            Path(args.ready_file).write_text(str(session.zid()))
        stop.wait()
    return 0


def spawn_until_ready(argv: list[str], ready: Path, what: str, timeout: float = 30.0, **popen) -> subprocess.Popen:
    """Start ``argv`` (its own session) and wait until it writes ``ready``; RuntimeError naming
    ``what`` when it exits or takes longer than ``timeout``."""
    proc = subprocess.Popen(argv, start_new_session=True, **popen)
    deadline = time.monotonic() + timeout
    while not Path(ready).exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_process(proc)
            raise RuntimeError(f"{what} did not start")
        time.sleep(0.02)
    return proc


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL if it has not ended within ``timeout``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class RouterProcess:
    """``python -m intentd.tools.router`` as a child process; ``stop()`` ends it (SIGTERM)."""

    def __init__(self, workdir: Path, endpoint: str, timeout: float = 30.0):
        self.endpoint = endpoint
        ready = Path(workdir) / f"router-{time.monotonic_ns()}.ready"
        self.log_path = Path(workdir) / f"router-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "wb")
        try:
            self.proc = spawn_until_ready([sys.executable, "-m", "intentd.tools.router", "--listen", endpoint,
                                           "--ready-file", str(ready)], ready, "router", timeout,
                                          stdout=self._log, stderr=subprocess.STDOUT)
        except RuntimeError:
            self._log.close()
            raise RuntimeError(f"router did not start:\n{self.log_path.read_text(errors='replace')}") from None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self) -> None:
        stop_process(self.proc)
        self._log.close()


if __name__ == "__main__":
    raise SystemExit(main())
