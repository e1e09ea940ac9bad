"""systemd integration: service notification, watchdog and journald-friendly logging.

The service manager protocol is small enough to speak directly (sd_notify(3)): a notification
is one datagram of newline-separated ``KEY=VALUE`` lines sent to the AF_UNIX socket named by
``NOTIFY_SOCKET`` -- a filesystem path, or ``@name`` for the Linux abstract namespace (the ``@``
stands for a leading NUL byte). Without ``NOTIFY_SOCKET`` every call is a no-op, so the daemon
runs the same from a terminal, a container or a unit.

Watchdog (sd_watchdog_enabled(3)): ``WATCHDOG_USEC`` is the period after which the manager
kills a silent service; ``WATCHDOG_PID``, when present, names the one process it is meant for
(a child must not inherit the duty). The daemon pings at half the period *from its control
loop*, so a stalled loop stops the pings and trips the watchdog.

Logging: under systemd, stderr is connected to the journal and ``JOURNAL_STREAM`` is set;
prefixing each line with ``<N>`` (syslog priority, sd-daemon(3)) gives the journal the level.
"""
from __future__ import annotations

import logging
import os
import socket
import sys
import time
from collections.abc import Mapping

__all__ = [
    "Notifier",
    "Watchdog",
    "watchdog_period",
    "JournalFormatter",
    "configure_logging",
    "SYSLOG_PRIORITY",
]

# logging level -> syslog priority of sd-daemon(3): <3> err, <4> warning, <6> info, <7> debug
SYSLOG_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


def _socket_address(name: str) -> str | bytes:
    """The AF_UNIX address of ``NOTIFY_SOCKET``: ``@x`` is the abstract name ``\\0x``."""
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    return name


class Notifier:
    """Sends sd_notify datagrams to the service manager (no-op without ``NOTIFY_SOCKET``).

    Failures to send are counted in ``errors`` and never raised: a missing or full manager
    socket must not stop the daemon serving predictions.
    """

    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        name = env.get("NOTIFY_SOCKET", "")
        self.address = _socket_address(name) if name else None
        self.errors = 0
        self._sock: socket.socket | None = None
        if self.address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *lines: str) -> bool:
        """Send ``lines`` (each ``KEY=VALUE``, no newline inside) as one datagram."""
        if self._sock is None:
            return False
        for line in lines:
            if "\n" in line or "=" not in line:
                raise ValueError(f"sd_notify line must be KEY=VALUE without newline: {line!r}")
        try:
            self._sock.sendto("\n".join(lines).encode(), self.address)
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def reloading(self) -> bool:
        # MONOTONIC_USEC lets newer managers (systemd >= 253) pair RELOADING with READY
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000}")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def watchdog_period(environ: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog period in seconds meant for this process, or None when there is none.

    None when ``WATCHDOG_USEC`` is absent, not a positive integer, or when ``WATCHDOG_PID`` names
    another process (sd_watchdog_enabled(3)).
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    try:
        usec_value = int(usec)
    except ValueError:
        return None
    if usec_value <= 0:
        return None
    owner = env.get("WATCHDOG_PID", "")
    if owner:
        try:
            if int(owner) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    return usec_value / 1e6


class Watchdog:
    """Pings ``WATCHDOG=1`` at half the period when :meth:`tick` is called from the loop."""

    def __init__(self, notifier: Notifier, period_s: float | None):
        self.notifier = notifier
        self.interval_s = None if period_s is None else period_s / 2.0
        self.pings = 0
        self._next = 0.0

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None and self.notifier.enabled

    def tick(self, now: float | None = None) -> bool:
        """Ping if due (``now`` is monotonic seconds); returns whether a ping was sent."""
        if not self.enabled:
            return False
        now = time.monotonic() if now is None else now
        if now < self._next:
            return False
        self._next = now + self.interval_s
        sent = self.notifier.watchdog()
        self.pings += int(sent)
        return sent


class JournalFormatter(logging.Formatter):
    """``<priority>message`` lines for the journal; plain ``time level name: message`` otherwise."""

    def __init__(self, journal: bool):
        super().__init__("%(name)s: %(message)s" if journal else "%(asctime)s %(levelname)s %(name)s: %(message)s")
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if not self.journal:
            return text
        priority = SYSLOG_PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        # every line of a multi-line message (tracebacks) keeps the priority
        return "\n".join(f"<{priority}>{line}" for line in text.splitlines() or [""])


def configure_logging(level: str = "info", environ: Mapping[str, str] | None = None,
                      stream=None) -> logging.Logger:
    """Log records of ``intentd`` to stderr, journald-prefixed when ``JOURNAL_STREAM`` is set."""
    env = os.environ if environ is None else environ
    logger = logging.getLogger("intentd")
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr if stream is None else stream)
    handler.setFormatter(JournalFormatter(journal=bool(env.get("JOURNAL_STREAM"))))
    logger.addHandler(handler)
    logger.setLevel(getattr(logging, level.upper()))
    logger.propagate = False
    return logger
