"""sd_notify over a real AF_UNIX datagram socket, watchdog pacing, journald log prefixes, unit file."""
from __future__ import annotations

import io
import logging
import os
import shutil
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from intentd.daemon.systemd import (
    JournalFormatter,
    Notifier,
    Watchdog,
    configure_logging,
    watchdog_period,
)

UNIT = Path(__file__).resolve().parents[1] / "daemon" / "intentd.service"


@pytest.fixture
def path_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    yield str(path), sock
    sock.close()


def test_notify_path_socket_ready_status_stopping(path_socket):
    name, sock = path_socket
    notifier = Notifier({"NOTIFY_SOCKET": name})
    assert notifier.enabled
    assert notifier.ready("serving 2 subjects")
    assert sock.recv(4096).decode().split("\n") == ["READY=1", "STATUS=serving 2 subjects"]
    assert notifier.status("multi\nline   status")
    assert sock.recv(4096) == b"STATUS=multi line status"
    assert notifier.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    assert notifier.reloading()
    lines = sock.recv(4096).decode().split("\n")
    assert lines[0] == "RELOADING=1" and lines[1].startswith("MONOTONIC_USEC=")
    notifier.close()


def test_notify_abstract_socket():
    name = f"intentd-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    try:
        notifier = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert notifier.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"
    finally:
        sock.close()


def test_notify_without_socket_is_a_no_op_and_bad_lines_are_refused(path_socket):
    assert not Notifier({}).enabled
    assert Notifier({}).ready() is False
    with pytest.raises(ValueError):
        Notifier({"NOTIFY_SOCKET": path_socket[0]}).notify("READY=1\nX=2")


def test_notify_to_vanished_socket_counts_error(tmp_path):
    notifier = Notifier({"NOTIFY_SOCKET": str(tmp_path / "absent.sock")})
    assert notifier.ready() is False
    assert notifier.errors == 1


def test_watchdog_period_honours_pid():
    assert watchdog_period({}) is None
    assert watchdog_period({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_period({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 2.0
    assert watchdog_period({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_period({"WATCHDOG_USEC": "zero"}) is None
    assert watchdog_period({"WATCHDOG_USEC": "0"}) is None


def test_watchdog_pings_at_half_period(path_socket):
    name, sock = path_socket
    dog = Watchdog(Notifier({"NOTIFY_SOCKET": name}), period_s=1.0)
    assert dog.interval_s == 0.5
    sent = [dog.tick(now) for now in (10.0, 10.2, 10.49, 10.5, 10.7, 11.01)]
    assert sent == [True, False, False, True, False, True]
    assert [sock.recv(64) for _ in range(3)] == [b"WATCHDOG=1"] * 3
    assert dog.pings == 3
    assert not Watchdog(Notifier({"NOTIFY_SOCKET": name}), None).tick(0.0)


def test_journal_formatter_prefixes_priorities():
    record = logging.LogRecord("intentd.daemon", logging.WARNING, __file__, 1, "slow %s", ("tick",), None)
    assert JournalFormatter(journal=True).format(record) == "<4>intentd.daemon: slow tick"
    assert not JournalFormatter(journal=False).format(record).startswith("<")
    err = logging.LogRecord("intentd", logging.ERROR, __file__, 1, "a\nb", (), None)
    assert JournalFormatter(journal=True).format(err) == "<3>intentd: a\n<3>b"


def test_configure_logging_uses_journal_stream_env():
    buf = io.StringIO()
    log = configure_logging("info", {"JOURNAL_STREAM": "8:1234"}, stream=buf)
    log.info("ready")
    log.debug("hidden")
    assert buf.getvalue() == "<6>intentd: ready\n"
    buf2 = io.StringIO()
    configure_logging("debug", {}, stream=buf2).debug("plain")
    assert buf2.getvalue().rstrip().endswith("DEBUG intentd: plain")


def test_unit_file_declares_notify_watchdog_and_sandbox():
    text = UNIT.read_text()
    for needle in ("Type=notify", "NotifyAccess=main", "WatchdogSec=", "Restart=on-failure",
                   "ProtectSystem=strict", "NoNewPrivileges=yes", "PrivateTmp=yes",
                   "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK", "ExecReload=/bin/kill -HUP $MAINPID"):
        assert needle in text, needle


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_unit_file_passes_systemd_analyze_verify(tmp_path):
    # verify resolves ExecStart's binary: point it at an executable that exists here
    unit = tmp_path / "intentd.service"
    python = shutil.which("python3") or "/usr/bin/python3"
    text = UNIT.read_text()
    exec_line = next(line for line in text.splitlines() if line.startswith("ExecStart="))
    unit.write_text(text.replace(exec_line, f"ExecStart={python} -m intentd.tools.cli run --config /etc/intentd/intentd.toml"))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    problems = [line for line in (result.stdout + result.stderr).splitlines()
                if "intentd.service" in line and "Failed to" not in line.split(":", 1)[0]]
    assert result.returncode == 0, result.stdout + result.stderr
    assert not [p for p in problems if "unknown" in p.lower() or "invalid" in p.lower()], problems


def test_install_service_writes_a_unit_for_this_environment(tmp_path):
    from intentd.tools.cli import main
    from intentd.tools.install_service import render_unit, shipped_unit

    unit, config = tmp_path / "intentd.service", tmp_path / "etc" / "intentd.toml"
    assert main(["install-service", "--out", str(unit), "--config", str(config), "--write-config"]) == 0
    text = unit.read_text()
    exec_line = next(line for line in text.splitlines() if line.startswith("ExecStart="))
    assert exec_line == f"ExecStart={os.path.abspath(sys.executable)} -m intentd.tools.cli run --config {config}"
    assert config.read_text().startswith("#") and "[daemon]" in config.read_text()  # the defaults, loadable
    assert main(["run", "--check-config", "--config", str(config)]) == 0
    # everything else is the shipped unit, and a venv in a home folder gets a readable home
    assert [line for line in text.splitlines()[1:] if not line.startswith(("ExecStart=", "ReadOnlyPaths="))] == \
        [line for line in shipped_unit().splitlines() if not line.startswith(("ExecStart=", "ReadOnlyPaths="))]
    home, notes = render_unit(shipped_unit(), "/home/ada/venv/bin/python", "/etc/intentd/intentd.toml")
    assert "ProtectHome=read-only" in home and "ProtectHome=yes" not in home and notes
    if shutil.which("systemd-analyze"):  # the command ran verify on what it wrote
        result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stdout + result.stderr


TEMPLATE = UNIT.with_name("intentd@.service")


def _directives(text: str) -> list[str]:
    return [line for line in text.splitlines() if line and not line.startswith("#")]


def test_template_unit_is_the_unit_with_one_instance_per_configuration():
    unit, template = _directives(UNIT.read_text()), _directives(TEMPLATE.read_text())
    exec_line = next(line for line in template if line.startswith("ExecStart="))
    assert exec_line.endswith(" run --config /etc/intentd/%i.toml --daemon-id %i")
    assert next(line for line in template if line.startswith("Description=")).endswith("instance %i")
    # everything else -- notify, watchdog, restart, the sandbox -- is the single unit's, line for line
    assert [line for line in template if not line.startswith(("ExecStart=", "Description="))] == \
        [line for line in unit if not line.startswith(("ExecStart=", "Description="))]


def _verify(path: Path) -> list[str]:
    result = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    # systemd-analyze exits 0 for directives it ignores: any line naming the unit is a finding
    return [line for line in (result.stdout + result.stderr).splitlines() if "intentd@" in line]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_template_unit_passes_systemd_analyze_verify_as_an_instance(tmp_path):
    python = shutil.which("python3") or "/usr/bin/python3"
    text = TEMPLATE.read_text().replace("/opt/intentd/venv/bin/python", python)
    (tmp_path / "intentd@.service").write_text(text)
    assert _verify(tmp_path / "intentd@cell-a.service") == []
    # and the check sees a broken directive: it is not passing everything
    (tmp_path / "intentd@.service").write_text(text.replace("Restart=on-failure", "Restart=sometimes"))
    assert _verify(tmp_path / "intentd@cell-a.service")


def test_install_service_writes_the_template_for_this_environment(tmp_path, capfd):
    from intentd.tools.cli import main

    unit = tmp_path / "intentd@.service"
    assert main(["install-service", "--template", "--out", str(unit)]) == 0
    text = unit.read_text()
    exec_line = next(line for line in text.splitlines() if line.startswith("ExecStart="))
    assert exec_line == (f"ExecStart={os.path.abspath(sys.executable)} -m intentd.tools.cli run "
                         "--config /etc/intentd/%i.toml --daemon-id %i")
    err = capfd.readouterr().err
    assert "/etc/intentd/NAME.toml as daemon id NAME" in err
    if shutil.which("systemd-analyze"):
        assert "systemd-analyze verify passed" in err
        assert _verify(tmp_path / "intentd@one.service") == []
