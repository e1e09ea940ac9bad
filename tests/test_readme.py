"""The README's minimal client, run as a user would: against a real daemon with its defaults
(the shipped model, the default goal set), on a loopback endpoint of its own. It must print
the predictions it asked for, not close its session before they arrive."""
from __future__ import annotations

import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

from intentd.tools.bench_zenoh import DaemonProcess, short_tempdir

README = Path(__file__).resolve().parents[1] / "README.md"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_readme_minimal_client_prints_the_predictions() -> None:
    snippet = re.search(r"<!-- readme-client -->\s*```python\n(.*?)```", README.read_text(), re.S)[1]
    assert "tcp/127.0.0.1:7447" in snippet
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    workdir = short_tempdir("intentd-readme-")
    daemon = DaemonProcess(["--listen", endpoint], workdir, watchdog_usec=None)
    try:
        daemon.wait_ready()
        run = subprocess.run([sys.executable, "-c", snippet.replace("tcp/127.0.0.1:7447", endpoint)],
                             capture_output=True, text=True, timeout=60)
    finally:
        log = daemon.log()
        daemon.stop()
        shutil.rmtree(workdir, ignore_errors=True)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert len(lines) >= 10, (run.stdout, run.stderr, log)
    seq, goal, prob = lines[-1].split(" ", 2)
    assert int(seq) == 19 and goal  # the answer to the reach's last sample, with its MAP goal
    probs = [float(p) for p in prob.strip("[]").split(",")]
    assert abs(sum(probs) - 1.0) < 0.01
