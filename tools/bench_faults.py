"""``intentd bench faults``: the daemon under attack, one row per attack.

Each attack runs against a real daemon (``intentd run`` in its own process, with its own sd_notify
socket and ``WATCHDOG_USEC``) over real Zenoh on loopback unix sockets, multicast scouting off.
Printed per row: what was sent; whether the daemon stayed up (and answered a status query
afterwards); the longest gap between its ``WATCHDOG=1`` pings during the attack against the
watchdog period ``W``; the recovery time where the attack interrupts service (SIGKILL and
restart, a router restart, a router that comes up late); and the inputs the daemon counted
(``samples + drops`` of its status) against the inputs delivered.

A row passes when the daemon is up, every delivered input is counted exactly once, the
watchdog's pings (due every ``W/2``) were never late by more than ``W/4`` (so the longest gap stays
under ``3W/4``, well inside systemd's ``W``), recovery took under 2 s, and the attack's own check
holds (e.g. the status still answers after a 2^64 sequence number; the end-of-reach answer carries
the posterior). SIGSTOP necessarily stops the pings for the time stopped: that row's gap is
reported, and judged against the time stopped.

Fast rows take seconds each (the test suite runs them: tests/test_faults.py); ``--slow`` adds
the soak and the 10,000-subject burst.

    intentd bench faults            # the fast rows
    intentd bench faults --slow     # and the soak and the burst
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir, write_random_model

PREFIX = "faults"
DAEMON_ID = "fd"
WATCHDOG_S = 2.0
GOALS = np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05], [0.3, 0.3, 0.05]])
RECOVERY_GOAL_S = 2.0


@dataclass
class Row:
    attack: str
    sent: str
    up: bool = False
    watchdog_gap_s: float = math.nan
    recovery_s: float | None = None
    counted: int | None = None
    delivered: int | None = None
    check: bool = True  # the attack's own functional check
    timing_ok: bool = True  # the attack's own timing goal (judged by the command, not by tests)
    detail: str = ""
    gap_allowance_s: float = 0.75 * WATCHDOG_S

    @property
    def ok(self) -> bool:
        recovery_ok = self.recovery_s is None or self.recovery_s < RECOVERY_GOAL_S
        gap_ok = math.isnan(self.watchdog_gap_s) or self.watchdog_gap_s < self.gap_allowance_s
        return self.functional_ok and recovery_ok and gap_ok and self.timing_ok

    @property
    def functional_ok(self) -> bool:
        """What does not depend on the machine's speed: up, every input counted once, the check."""
        return self.up and (self.counted is None or self.counted == self.delivered) and self.check

    def cells(self) -> list[str]:
        gap = "-" if math.isnan(self.watchdog_gap_s) else f"{self.watchdog_gap_s:.2f}"
        rec = "-" if self.recovery_s is None else f"{self.recovery_s:.2f}"
        counted = "-" if self.counted is None else f"{self.counted}/{self.delivered}"
        return [self.attack, self.sent, "yes" if self.up else "NO", gap, rec, counted,
                "ok" if self.ok else "FAIL", self.detail]


HEADER = ["attack", "sent", "up", "wd gap s", "recovery s", "counted/sent", "result", "detail"]


# -- the daemon and a client -------------------------------------------------------------------
def write_config(work: Path, name: str, model: Path, extra_daemon: str = "", goals=GOALS) -> Path:
    ids = ", ".join(f'"g{i}"' for i in range(len(goals)))
    rows = ", ".join("[" + ", ".join(repr(float(c)) for c in g) + "]" for g in goals)
    path = work / f"{name}.toml"
    path.write_text(f'[daemon]\nmodel = "{model}"\nid = "{DAEMON_ID}"\nprefix = "{PREFIX}"\nstatus_period_s = 0.5\n'
                    f'{extra_daemon}[goal_sets.table]\nids = [{ids}]\npositions = [{rows}]\n')
    return path


class Client:
    """One client session: puts with blocking congestion control, predictions kept per subject."""

    def __init__(self, endpoint: str, mode: str = "peer"):
        import zenoh

        self.zenoh = zenoh
        self.session = zenoh.open(client_config([endpoint], mode=mode))
        self.pubs: dict[str, object] = {}
        self.sent = 0
        self.predictions: dict[str, list] = {}
        self._sub = self.session.declare_subscriber(f"{PREFIX}/*/prediction", self._on_prediction)

    def _on_prediction(self, sample) -> None:
        from intentd.protocol import messages as m

        msg = m.decode_prediction(sample.payload.to_bytes())
        if isinstance(msg, m.Prediction):
            self.predictions.setdefault(msg.subject, []).append((time.monotonic(), msg))

    def put_once(self, key: str, payload: bytes) -> None:
        """A put with no publisher declared: a client's own declarations cost more the more it
        holds, which would be measured as the daemon's (the burst row)."""
        self.session.put(key, payload, congestion_control=self.zenoh.CongestionControl.BLOCK)
        self.sent += 1

    def put(self, key: str, payload: bytes, wait_match: bool = True) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                key, congestion_control=self.zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10
            while wait_match and not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.005)
        pub.put(payload)
        self.sent += 1

    def status(self, timeout: float = 3.0):
        from intentd.protocol import keys
        from intentd.protocol import messages as m

        try:
            replies = list(self.session.get(keys.status_key(PREFIX, DAEMON_ID), timeout=timeout))
        except self.zenoh.ZError:
            return None
        for reply in replies:
            if reply.ok is not None:
                status = m.decode_status(reply.ok.payload.to_bytes())
                if isinstance(status, m.Status):
                    return status
        return None

    def belief(self, subject: str):
        """The subject's belief (its ``steps``: hand samples absorbed in the reach), or None.
        Predictions are a latest-value stream (congestion DROP): a loaded machine may drop some on
        the way, so counts of what the daemon absorbed are asked of the daemon itself."""
        from intentd.protocol import keys
        from intentd.protocol import messages as m

        for reply in self.session.get(keys.belief_key(PREFIX, subject), timeout=3.0):
            if reply.ok is not None:
                belief = m.decode_belief(reply.ok.payload.to_bytes())
                if isinstance(belief, m.Belief):
                    return belief
        return None

    def settled(self, sent_before: int, counted_before: int, timeout: float = 20.0):
        """(status, counted since) once every input sent since ``sent_before`` is counted."""
        deadline = time.monotonic() + timeout
        while True:
            status = self.status()
            counted = None if status is None else status.samples + status.drops - counted_before
            if counted is not None and counted >= self.sent - sent_before or time.monotonic() > deadline:
                return status, counted
            time.sleep(0.05)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 -- closing after the peer died
            pass


def hand(t: float, seq: int, p=(0.1, 0.0, 0.2), reach: str | None = None) -> bytes:
    from intentd.protocol import messages as m

    return m.encode_hand(m.HandSample(t=t, seq=seq, p=tuple(float(x) for x in p), reach=reach))


def reach_path(n: int, goal, t0: float, rate: float = 120.0):
    t = t0 + np.arange(n) / rate
    s = np.clip(np.arange(n) / max(n - 1, 1), 0, 1)[:, None]
    start = np.array([0.1, 0.0, 0.2])
    return t, start + (np.asarray(goal) - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def watchdog_gap(proc: DaemonProcess, since: float, until: float | None = None) -> float:
    """The longest gap between WATCHDOG=1 pings in [since, until], the window's ends included."""
    until = time.monotonic() if until is None else until
    with proc.notify._cond:
        pings = [t for t, line in proc.notify.messages if line == "WATCHDOG=1" and since <= t <= until]
    points = [since, *pings, until]
    return max(b - a for a, b in zip(points, points[1:]))


class Suite:
    """A work directory, a model, the shared daemon for the input attacks, and the rows."""

    def __init__(self, work: Path | None = None, progress=None):
        self.work = Path(work) if work is not None else short_tempdir("intentd-faults-")
        self.model = write_random_model(self.work / "model.json", dt=1 / 60)
        self.progress = progress or (lambda text: None)
        self.rows: list[Row] = []
        self._shared: tuple | None = None
        self._t = 1000.0  # sender clock, moved on per attack so attacks never share a clock

    def next_t(self, span: float = 100.0) -> float:
        self._t += span
        return self._t

    def start(self, name: str, extra_args=(), extra_daemon: str = "", watchdog: bool = True, ready: bool = True,
              goals=GOALS):
        endpoint = f"unixsock-stream/{self.work}/{name}.sock"
        config = write_config(self.work, name, self.model, extra_daemon, goals)
        args = ["--config", str(config), *(extra_args or ["--listen", endpoint])]
        proc = DaemonProcess(args, self.work, watchdog_usec=int(WATCHDOG_S * 1e6) if watchdog else None)
        if ready:
            proc.wait_ready()
        return proc, endpoint, config

    def shared(self):
        """(daemon, endpoint, client) shared by the input attacks (each uses its own subjects)."""
        if self._shared is None:
            # beliefs outlive the attacks (no staleness reset), so the checks can read them after
            proc, endpoint, _ = self.start("shared", extra_daemon="max_subjects = 10000\n[input]\nstale_hand_s = 60.0\n"
                                           "forget_subject_s = 600.0\n")
            self._shared = (proc, endpoint, Client(endpoint))
        return self._shared

    def close(self) -> None:
        if self._shared is not None:
            proc, _, client = self._shared
            client.close()
            proc.stop()
            self._shared = None

    # -- running attacks on the shared daemon --------------------------------------------------
    def input_attack(self, name: str, sent: str, send, check=None) -> Row:
        """Run ``send(client)`` against the shared daemon; the row holds its accounting, the
        watchdog's longest gap and ``check(client, status_before, status_after) -> (ok, detail)``."""
        proc, _, client = self.shared()
        before = client.status()
        sent0, counted0 = client.sent, before.samples + before.drops
        start = time.monotonic()
        send(client)
        status, counted = client.settled(sent0, counted0)
        row = Row(name, sent, up=proc.proc.poll() is None and status is not None,
                  watchdog_gap_s=watchdog_gap(proc, start), counted=counted, delivered=client.sent - sent0)
        if check is not None and status is not None:
            row.check, row.detail = check(client, before, status)
        return self._done(row)

    def _done(self, row: Row) -> Row:
        self.rows.append(row)
        self.progress(" | ".join(row.cells()))
        return row


# -- the attacks -----------------------------------------------------------------------------------
def attack_seq_overflow(suite: Suite) -> Row:
    """Defect 1: seq 0, 2^64-1, 0, 2^64-1 pushed gaps past 2^64-1 and status stopped."""
    key = f"{PREFIX}/ovf/hand"
    t0 = suite.next_t()

    def send(c):
        for i, seq in enumerate([0, 2**64 - 1, 0, 2**64 - 1, 0, 2**64 - 1]):
            c.put(key, hand(t0 + i / 120, seq))

    def check(c, before, after):
        later = [c.status() for _ in range(3)]
        ok = all(s is not None for s in later) and after.gaps == 2**64 - 1
        return ok, f"gaps {after.gaps} (saturated), status answers"

    return suite.input_attack("seq near 2^64", "6 hand samples, seq 0 / 2^64-1 alternating", send, check)


def attack_flood(suite: Suite, seconds: float = 2.0, factor: int = 50) -> Row:
    """A 50x flood (6000 samples/s for one subject) while another subject is served."""
    key, other = f"{PREFIX}/flood/hand", "flood-probe"
    t0 = suite.next_t()
    n = int(seconds * 120 * factor)

    def send(c):
        tp, pp = reach_path(60, GOALS[1], suite.next_t())
        for i in range(n):
            c.put(key, hand(t0 + i / (120 * factor), i))
            if i % factor == 0 and i // factor < 60:
                j = i // factor
                c.put(f"{PREFIX}/{other}/hand", hand(tp[j], j, pp[j], "start" if j == 0 else None))

    def check(c, before, after):
        belief = c.belief(other)
        got = belief.steps if belief is not None else 0
        return got == 60, f"probe subject absorbed {got}/60 in its reach; drops {after.drops - before.drops}"

    return suite.input_attack("flood 50x", f"{n} hand samples in ~{seconds:.0f} s + a 60-sample probe", send, check)


def attack_goal_set_churn(suite: Suite, seconds: float = 3.0) -> Row:
    """Defect 6: a 100-goal set alternated before every 120 Hz sample."""
    from intentd.protocol import messages as m
    from intentd.tools.bench_zenoh import goal_ring

    name, probe = "churn", "churn-probe"
    sets = [m.encode_goal_set(m.GoalSetMsg(t=1.0, seq=k, name="churn", ids=tuple(f"g{i}" for i in range(100)),
                                           positions=goal_ring(100, radius=0.2 + 0.1 * k)))
            for k in range(2)]
    n = int(seconds * 120)
    t, p = reach_path(n, GOALS[0], suite.next_t())
    tq, pq = reach_path(n, GOALS[2], suite.next_t())

    def send(c):
        step = 1 / 120
        next_at = time.monotonic()
        for i in range(n):
            c.put(f"{PREFIX}/{name}/goals", sets[i % 2])
            c.put(f"{PREFIX}/{name}/hand", hand(t[i], i, p[i], "start" if i == 0 else None))
            c.put(f"{PREFIX}/{probe}/hand", hand(tq[i], i, pq[i], "start" if i == 0 else None))
            next_at += step
            time.sleep(max(0.0, next_at - time.monotonic()))

    def check(c, before, after):
        answers = [msg for _, msg in c.predictions.get(probe, []) if msg.state == "reaching"]
        belief = c.belief(probe)
        absorbed = belief.steps if belief is not None else 0
        lat = [msg.proc_us for msg in answers[-n // 2:]]
        p99 = float(np.percentile(lat, 99)) / 1e3 if lat else math.inf
        restarts = after.model["runtime.goal_set_restarts"] - before.model["runtime.goal_set_restarts"]
        checks["timing"] = p99 < 50.0  # the probe's answers stay within tens of ms beside the churn
        return (absorbed == n and restarts > 0,
                f"probe absorbed {absorbed}/{n}, p99 {p99:.1f} ms (last {len(lat)}); {restarts} replays skipped")

    checks = {}
    row = suite.input_attack("goal-set churn", f"{n} x (100-goal set + sample) at 120 Hz, {seconds:.0f} s", send, check)
    row.timing_ok = checks.get("timing", False)
    return row


def attack_stray_sample(suite: Suite) -> Row:
    """Defect 7: one sample 2 s in the past ended a marked reach."""
    subject = "stray"
    t, p = reach_path(40, GOALS[3], suite.next_t())

    def send(c):
        for i in range(20):
            c.put(f"{PREFIX}/{subject}/hand", hand(t[i], i, p[i], "start" if i == 0 else None))
        c.put(f"{PREFIX}/{subject}/hand", hand(t[19] - 2.0, 10, p[10]))
        for i in range(20, 40):
            c.put(f"{PREFIX}/{subject}/hand", hand(t[i], i, p[i]))

    def check(c, before, after):
        belief = c.belief(subject)
        steps = belief.steps if belief is not None and belief.state == "reaching" else 0
        jumps = after.errors.get("clock-jump", 0) - before.errors.get("clock-jump", 0)
        return steps == 40 and jumps == 0, f"reach goes on: {steps}/40 absorbed, {jumps} clock jumps"

    return suite.input_attack("stray late sample", "a 40-sample marked reach, one sample 2 s late", send, check)


def attack_outage_gaps(suite: Suite) -> Row:
    """Defect 8: seq 0-19 then 260-279 at 120 Hz counted no gaps."""
    subject = "outage"
    t0 = suite.next_t()

    def send(c):
        for i in [*range(20), *range(260, 280)]:
            c.put(f"{PREFIX}/{subject}/hand", hand(t0 + i / 120, i))

    def check(c, before, after):
        gaps = after.gaps - before.gaps
        return gaps == 240, f"gaps +{gaps} (240 lost)"

    return suite.input_attack("2 s outage", "seq 0-19, then 260-279 at 120 Hz timing", send, check)


def attack_swapped_pair(suite: Suite) -> Row:
    """Defect 12: a swapped pair counted a gap and an out-of-order with nothing lost."""
    subject = "swap"
    t0 = suite.next_t()

    def send(c):
        for i in (0, 1, 3, 2, 4, 5):
            c.put(f"{PREFIX}/{subject}/hand", hand(t0 + i / 120, i))

    def check(c, before, after):
        gaps, ooo = after.gaps - before.gaps, after.out_of_order - before.out_of_order
        return gaps == 0 and ooo == 1, f"gaps +{gaps}, out-of-order +{ooo}"

    return suite.input_attack("swapped pair", "seq 0 1 3 2 4 5", send, check)


def attack_reach_end(suite: Suite) -> Row:
    """Defect 11: the answer to reach "end" carried the prior."""
    subject = "ender"
    t, p = reach_path(45, GOALS[0], suite.next_t())

    def send(c):
        for i in range(45):
            c.put(f"{PREFIX}/{subject}/hand", hand(t[i], i, p[i], "start" if i == 0 else ("end" if i == 44 else None)))

    def check(c, before, after):
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any(msg.seq == 44 for _, msg in c.predictions.get(subject, [])):
            time.sleep(0.02)
        answers = [msg for _, msg in c.predictions.get(subject, []) if msg.seq == 44]
        last = answers[-1] if answers else None
        ok = last is not None and last.state == "reaching" and float(np.max(last.prob)) > 1 / len(GOALS) + 1e-6
        return ok, "end answer " + ("missing" if last is None else f"{last.state}, max p {float(np.max(last.prob)):.3f}")

    return suite.input_attack("reach end answer", "a 45-sample marked reach ending with reach=end", send, check)


def attack_wildcard_put(suite: Suite) -> Row:
    """Defect 12: a wildcard put was counted 2-4 times."""
    def send(c):
        for k in range(5):
            c.put(f"{PREFIX}/**", b"\x01", wait_match=False)

    return suite.input_attack("wildcard put", f"5 puts on {PREFIX}/**", send)


def attack_lookalike_names(suite: Suite) -> Row:
    """Defect 12: look-alike subject names were distinct subjects."""
    names = ["e\u0301", "\u00e9", "a\u200bb", "x\u202ey"]
    t0 = suite.next_t()

    def send(c):
        for i, name in enumerate(names):
            c.put(f"{PREFIX}/{name}/hand", hand(t0 + i, 0))

    def check(c, before, after):
        new = set(after.subjects) - set(before.subjects)
        refused = after.errors.get("invalid-key", 0) - before.errors.get("invalid-key", 0)
        return new == {"\u00e9"} and refused == 3, f"new subjects {sorted(new)}, {refused} refused"

    return suite.input_attack("look-alike names", "hand on e+U+0301, U+00E9, U+200B, U+202E names", send, check)


def attack_burst(suite: Suite, subjects: int = 10_000) -> Row:
    """Defects 4 and 5: 10,000 new subjects at once starved the watchdog, and each new subject cost
    more the more had existed. Sent in four bursts; each burst's time until counted, per subject,
    shows whether a subject's cost grows with those before it."""
    t0 = suite.next_t()
    per_subject_ms = []

    def send(c):
        quarter = subjects // 4
        for q in range(4):
            before = c.status()
            sent0, start = c.sent, time.monotonic()
            for i in range(q * quarter, (q + 1) * quarter):
                c.put_once(f"{PREFIX}/burst{i}/hand", hand(t0, 0))
            c.settled(sent0, before.samples + before.drops, timeout=120)
            per_subject_ms.append((time.monotonic() - start) / quarter * 1e3)

    def check(c, before, after):
        tracked = len([s for s in after.subjects if s.startswith("burst")])
        room = 10_000 - len([s for s in before.subjects if not s.startswith("burst")])  # max_subjects
        growth = per_subject_ms[-1] / per_subject_ms[0] if per_subject_ms and per_subject_ms[0] > 0 else math.nan
        checks["timing"] = growth < 2.0
        return tracked == min(subjects, room), (f"{tracked} tracked (room for {room}); ms per new subject by quarter "
                                     + " / ".join(f"{x:.2f}" for x in per_subject_ms) + f" (last/first {growth:.2f})")

    checks = {}
    row = suite.input_attack(f"{subjects}-subject burst", f"one hand sample each from {subjects} new subjects, 4 bursts",
                             send, check)
    row.timing_ok = checks.get("timing", False)
    return row


def attack_soak(suite: Suite, seconds: float = 60.0, subjects: int = 4) -> Row:
    """A soak: subjects reaching at 120 Hz; the daemon's resident memory at start and end."""
    proc, _, _ = suite.shared()
    rss = lambda: _rss_kb(proc.pid)  # noqa: E731
    start_rss = rss()

    def send(c):
        end = time.monotonic() + seconds
        k, next_at = 0, time.monotonic()
        while time.monotonic() < end:
            t, p = reach_path(60, GOALS[k % 4], suite.next_t())
            for i in range(60):
                for s in range(subjects):
                    c.put(f"{PREFIX}/soak{s}/hand", hand(t[i], 60 * k + i, p[i], "start" if i == 0 else None))
                next_at += 1 / 120
                time.sleep(max(0.0, next_at - time.monotonic()))
            k += 1

    def check(c, before, after):
        grown = rss() - start_rss
        return grown < 50_000, f"RSS {start_rss} -> {start_rss + grown} kB"

    return suite.input_attack(f"soak {seconds:.0f} s", f"{subjects} subjects reaching at 120 Hz", send, check)


# -- attacks on the process --------------------------------------------------------------------------
def _first_answer_after(endpoint: str, subject: str, t0: float, timeout: float = 15.0, mode: str = "peer"):
    """Seconds until a fresh client's marked reach gets its first answer (None: none came)."""
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        try:
            client = Client(endpoint, mode=mode)
        except Exception:  # noqa: BLE001 -- the daemon or router is not listening yet
            time.sleep(0.02)
            continue
        try:
            t, p = reach_path(400, GOALS[1], t0)
            for i in range(400):
                client.put(f"{PREFIX}/{subject}/hand", hand(t[i], i, p[i], "start" if i == 0 else None), wait_match=False)
                if client.predictions.get(subject):
                    return time.monotonic() - start
                time.sleep(0.005)
        finally:
            client.close()
    return None


def attack_sigkill_restart(suite: Suite) -> Row:
    proc, endpoint, config = suite.start("kill")
    proc.signal(signal.SIGKILL)
    proc.proc.wait(5)
    killed = time.monotonic()
    again = DaemonProcess(["--config", str(config), "--listen", endpoint], suite.work,
                          watchdog_usec=int(WATCHDOG_S * 1e6))
    try:
        recovery = _first_answer_after(endpoint, "revived", suite.next_t())
        ready = [t for t, line in again.notify.messages if line == "READY=1"]
        start_s = ready[0] - killed if ready else math.nan
        up = again.proc.poll() is None
        row = Row("SIGKILL + restart", "kill -9, start again (as Restart= does)", up=up,
                  watchdog_gap_s=watchdog_gap(again, again.notify.messages[0][0] if again.notify.messages else killed)
                  if up else math.nan,
                  recovery_s=recovery if recovery is not None else math.inf,
                  detail=f"recovery: kill to the first answer of a new client; of it, process start to READY {start_s:.2f} s")
    finally:
        again.stop()
    return suite._done(row)


class RouterProcess:
    """A Zenoh router in its own process (``python -m intentd.tools.bench_faults router``)."""

    def __init__(self, endpoint: str, workdir: Path):
        ready = Path(workdir) / f"router-{time.monotonic_ns()}.ready"
        self.proc = subprocess.Popen([sys.executable, "-m", "intentd.tools.bench_faults", "router", "--listen",
                                      endpoint, "--ready-file", str(ready)], start_new_session=True,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20
        while not ready.exists() and time.monotonic() < deadline and self.proc.poll() is None:
            time.sleep(0.01)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)


def attack_router_restart(suite: Suite) -> Row:
    router_ep = f"unixsock-stream/{suite.work}/router-r.sock"
    router = RouterProcess(router_ep, suite.work)
    proc, _, _ = suite.start("router-r", ["--mode", "client", "--connect", router_ep])
    try:
        start = time.monotonic()
        router.kill()
        time.sleep(1.0)
        sock = router_ep.split("/", 1)[1]
        if os.path.exists(sock):  # a killed router leaves its socket file behind
            os.unlink(sock)
        router = RouterProcess(router_ep, suite.work)
        recovery = _first_answer_after(router_ep, "after-router", suite.next_t(), mode="client")
        up = proc.proc.poll() is None
        row = Row("router restart", "router killed, back after 1 s", up=up, watchdog_gap_s=watchdog_gap(proc, start),
                  recovery_s=recovery if recovery is not None else math.inf,
                  detail="recovery: router back to the first answer of a new client")
    finally:
        proc.stop()
        router.kill()
    return suite._done(row)


def attack_router_late(suite: Suite) -> Row:
    """Defect 10: client mode exited at once when the router was not up yet."""
    router_ep = f"unixsock-stream/{suite.work}/router-late.sock"
    proc, _, _ = suite.start("router-late", ["--mode", "client", "--connect", router_ep], ready=False)
    router = None
    try:
        waiting = proc.notify.wait_for("STATUS=waiting for the router", timeout=30)
        time.sleep(2.0)
        alive_before = proc.proc.poll() is None
        start = time.monotonic()
        router = RouterProcess(router_ep, suite.work)
        came_up = time.monotonic()
        ok = proc.notify.wait_for("READY=1", timeout=15)
        ready_s = time.monotonic() - came_up
        row = Row("router late (client mode)", "daemon first, router 2 s later", up=alive_before and ok,
                  watchdog_gap_s=watchdog_gap(proc, start), recovery_s=ready_s, check=waiting,
                  detail="recovery: router up to READY=1; STATUS= said it was waiting" if waiting else "no STATUS=")
    finally:
        proc.stop()
        if router is not None:
            router.kill()
    return suite._done(row)


def attack_sigstop(suite: Suite, stopped_s: float = 1.0) -> Row:
    proc, endpoint, _ = suite.start("stop")
    client = Client(endpoint)
    try:
        start = time.monotonic()
        proc.signal(signal.SIGSTOP)
        time.sleep(stopped_s)
        proc.signal(signal.SIGCONT)
        continued = time.monotonic()
        recovery = _first_answer_after(endpoint, "after-stop", suite.next_t())
        time.sleep(WATCHDOG_S)
        gap = watchdog_gap(proc, start)
        after_gap = watchdog_gap(proc, continued + 0.2)
        row = Row("SIGSTOP / SIGCONT", f"stopped {stopped_s:.0f} s", up=proc.proc.poll() is None and client.status() is not None,
                  watchdog_gap_s=gap, recovery_s=recovery if recovery is not None else math.inf,
                  gap_allowance_s=stopped_s + 0.75 * WATCHDOG_S,
                  detail=f"gap includes the {stopped_s:.0f} s stopped; after SIGCONT {after_gap:.2f} s")
    finally:
        client.close()
        proc.stop()
    return suite._done(row)


def crafted_models(work: Path, model: Path) -> dict[str, Path]:
    """Model files that pass as JSON but must be refused: deep nesting, absurd sizes and rates."""
    base = json.loads(model.read_text())
    out = {}

    def variant(name: str, change) -> None:
        d = json.loads(json.dumps(base))
        change(d)
        path = work / f"crafted-{name}.json"
        path.write_text(json.dumps(d) if name != "deep-training" else _deep(d))
        out[name] = path

    variant("deep-training", lambda d: None)
    variant("horizon-1e12", lambda d: d["horizon"].update(lengths=[15, 1e12, 60]))
    variant("horizon-3e6", lambda d: d["horizon"].update(lengths=[15, 3e6, 60]))
    variant("dt-1e-5", lambda d: _with_dt(d, 1e-5))
    variant("dt-100", lambda d: _with_dt(d, 100.0))
    return out


def _deep(d: dict, depth: int = 5000) -> str:
    text = json.dumps(d)
    nested = "[" * depth + "]" * depth
    return text[:-1] + ', "training": {"deep": ' + nested + "}}"


def _with_dt(d: dict, dt: float) -> None:
    from intentd.daemon.model.lqr import dynamics

    A, B = dynamics(dt)
    d["dt"], d["A"], d["B"] = dt, A.tolist(), B.tolist()


def attack_sighup_models(suite: Suite) -> list[Row]:
    """Defects 2 and 3: SIGHUP onto crafted models (one daemon, each model in turn), then
    ``--check-config`` on each (must exit 2, no traceback)."""
    rows = []
    target = suite.work / "served-model.json"
    target.write_bytes(suite.model.read_bytes())
    endpoint = f"unixsock-stream/{suite.work}/hup.sock"
    config = write_config(suite.work, "hup", target)
    proc = DaemonProcess(["--config", str(config), "--listen", endpoint], suite.work, watchdog_usec=int(WATCHDOG_S * 1e6))
    proc.wait_ready()
    client = Client(endpoint)
    try:
        for name, path in crafted_models(suite.work, suite.model).items():
            start = time.monotonic()
            target.write_bytes(path.read_bytes())
            refusals = len(proc.notify.lines("STATUS=reload refused"))
            proc.signal(signal.SIGHUP)
            refused = False
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and not refused:
                refused = len(proc.notify.lines("STATUS=reload refused")) > refusals
                time.sleep(0.02)
            answer_s = _first_answer_after(endpoint, f"hup-{name}", suite.next_t(), timeout=5)
            check = subprocess.run([sys.executable, "-m", "intentd.tools.cli", "run", "--config", str(config),
                                    "--check-config"], capture_output=True, text=True, timeout=60)
            clean = check.returncode == 2 and "Traceback" not in check.stderr
            up = proc.proc.poll() is None and client.status() is not None
            rows.append(suite._done(Row(f"SIGHUP {name}", f"reload onto {path.name}; --check-config", up=up,
                                        watchdog_gap_s=watchdog_gap(proc, start), check=refused and clean and answer_s is not None,
                                        detail=f"reload {'refused' if refused else 'NOT refused'}, check-config rc "
                                               f"{check.returncode}, serving {'yes' if answer_s is not None else 'NO'}")))
        target.write_bytes(suite.model.read_bytes())
    finally:
        client.close()
        proc.stop()
    return rows


def attack_duplicate_daemon(suite: Suite) -> Row:
    """Defect 9: a second daemon with the same id and prefix went unnoticed."""
    proc, endpoint, config = suite.start("dup")
    try:
        second = DaemonProcess(["--config", str(config), "--listen", f"unixsock-stream/{suite.work}/dup2.sock",
                                "--connect", endpoint], suite.work, watchdog_usec=None)
        try:
            rc = second.proc.wait(20)
        except subprocess.TimeoutExpired:
            rc = None
        refused = rc == 2 and "another daemon" in second.log()
        second.stop()
        row = Row("duplicate daemon id", "a second daemon, same id and prefix", up=proc.proc.poll() is None,
                  check=refused, detail=f"second daemon rc {rc}" + (", refused loudly" if refused else ""))
    finally:
        proc.stop()
    return suite._done(row)


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


# the sequence-number attack saturates the shared daemon's gap counter: it runs after the others
FAST = [attack_stray_sample, attack_outage_gaps, attack_swapped_pair, attack_reach_end, attack_wildcard_put,
        attack_lookalike_names, attack_flood, attack_goal_set_churn, attack_seq_overflow, attack_sigkill_restart,
        attack_router_restart, attack_router_late, attack_sigstop, attack_sighup_models, attack_duplicate_daemon]
def attack_flood_long(suite: Suite) -> Row:
    """The 50x flood for 20 s, as the black-box attack ran it."""
    return attack_flood(suite, seconds=20.0)


SLOW = [attack_flood_long, attack_burst, attack_soak]


def table(rows: list[Row]) -> str:
    cells = [HEADER, *[r.cells() for r in rows]]
    widths = [max(len(c[i]) for c in cells) for i in range(len(HEADER))]
    lines = ["| " + " | ".join(c[i].ljust(widths[i]) for i in range(len(HEADER))) + " |" for c in cells]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def router_main(argv: list[str]) -> int:
    import zenoh

    parser = argparse.ArgumentParser(prog="bench_faults router")
    parser.add_argument("--listen", required=True)
    parser.add_argument("--ready-file", required=True)
    args = parser.parse_args(argv)
    with zenoh.open(client_config([], [args.listen], mode="router")):
        Path(args.ready_file).write_text("ready")
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--slow", action="store_true", help="also the soak and the 10,000-subject burst")
    parser.add_argument("--soak-s", type=float, default=60.0, help="soak duration in seconds (with --slow)")
    parser.add_argument("--only", metavar="NAME", action="append",
                        help="run only attacks whose function name contains NAME (repeatable)")


def run(args: argparse.Namespace) -> int:
    attacks = list(FAST) + (list(SLOW) if args.slow else [])
    if args.only:
        attacks = [a for a in attacks if any(n in a.__name__ for n in args.only)]
    suite = Suite(progress=lambda text: print("  " + text, file=sys.stderr, flush=True))
    print(f"intentd bench faults: {len(attacks)} attacks, WatchdogSec {WATCHDOG_S:g} s, "
          f"{os.cpu_count()} cores", file=sys.stderr)
    try:
        for attack in attacks:
            if attack is attack_soak:
                attack(suite, seconds=args.soak_s)
            else:
                attack(suite)
    finally:
        suite.close()
    print(table(suite.rows))
    failed = [r.attack for r in suite.rows if not r.ok]
    print(f"\n{len(suite.rows) - len(failed)}/{len(suite.rows)} rows pass"
          + (f"; failing: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "router":
        sys.exit(router_main(sys.argv[2:]))
    sys.exit(run(argparse.ArgumentParser().parse_args(sys.argv[1:])))
