"""The fault suite's fast rows (``intentd bench faults``) as tests: each attack against a real
daemon in its own process over real Zenoh on loopback unix sockets, multicast scouting off.

A row's functional verdict is asserted here -- the daemon stayed up and answered, every delivered
input was counted exactly once, the attack's own check held. Its timing (watchdog gaps, recovery
time, a neighbour's latency) depends on the machine's load and is judged by the command only.
The 10,000-subject burst and the soak run in the command only (``--slow``); the loop's
time-slicing that keeps the watchdog fed under the burst is tested here in-process, on a clock
that advances by the reading, so the count is exact on any machine.
"""
from __future__ import annotations

import numpy as np
import pytest

from intentd.daemon.loop import Loop
from intentd.daemon.runtime import Runtime
from intentd.daemon.config import parse_config
from intentd.daemon.inbox import HAND, Inbox, InboxItem
from intentd.protocol import messages as m
from intentd.tools import bench_faults as bf
from intentd.tools.bench_zenoh import short_tempdir


@pytest.fixture(scope="module")
def suite():
    work = short_tempdir("intentd-faults-")
    suite = bf.Suite(work)
    try:
        yield suite
    finally:
        suite.close()
        for child in sorted(work.rglob("*"), reverse=True):
            child.unlink() if not child.is_dir() else child.rmdir()
        work.rmdir()


@pytest.mark.parametrize("attack", bf.FAST, ids=lambda a: a.__name__.removeprefix("attack_"))
def test_fault_row_survives_and_counts_every_input(suite, attack):
    rows = attack(suite)
    for row in rows if isinstance(rows, list) else [rows]:
        assert row.up, row.cells()
        assert row.counted is None or row.counted == row.delivered, row.cells()
        assert row.check, row.cells()


def test_crafted_models_are_refused_by_check_config_without_a_traceback(suite, tmp_path):
    """Defects 2 and 3 at the command line: each crafted model exits 2 with one message."""
    import subprocess
    import sys

    for name, path in bf.crafted_models(tmp_path, suite.model).items():
        config = bf.write_config(tmp_path, f"c-{name}", path)
        out = subprocess.run([sys.executable, "-m", "intentd.tools.cli", "run", "--config", str(config),
                              "--check-config"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and "Traceback" not in out.stderr and "invalid model" in out.stderr, (name, out.stderr)


class SteppedClock:
    """A clock that advances ``step`` seconds every time it is read: the loop's schedule then
    depends on the work done, not on the machine."""

    def __init__(self, step: float):
        self.now, self.step = 0.0, step

    def __call__(self) -> float:
        self.now += self.step
        return self.now


class TickLog:
    """A watchdog stand-in for the loop: records how many subjects existed at each tick."""

    def __init__(self, runtime):
        self.runtime, self.at = runtime, []

    def tick(self) -> bool:
        self.at.append(len(self.runtime.subjects))
        return True


def test_a_burst_of_new_subjects_cannot_hold_off_the_tick():
    """Defect 4: the loop time-slices input, so a burst of new subjects cannot push the tick (and
    with it the watchdog and the status) back by more than the inputs one tick period holds."""
    from test_runtime import Collect, random_model

    cfg = parse_config({"daemon": {"max_subjects": 10000},
                        "goal_sets": {"table": {"ids": ["a", "b"], "positions": [[0.4, 0.2, 0.0], [0.4, -0.2, 0.0]]}}})
    model = random_model()
    clock = SteppedClock(1e-3)  # 1 ms per reading: a new subject costs a few readings
    runtime = Runtime(cfg, model, Collect(), clock=clock)
    inbox = Inbox(100_000)
    burst = 1200
    for i in range(burst):
        inbox.put(HAND, f"intentd/b{i}/hand", m.encode_hand(m.HandSample(t=5.0, seq=0, p=(0.1, 0.0, 0.2))))
    loop = Loop(runtime, inbox, clock=clock)
    ticks = loop.watchdog = TickLog(runtime)
    runtime.outbox.publish_status = lambda payload: None
    original = runtime.tick

    def tick(now):
        original(now)
        if len(runtime.subjects) == burst:
            loop.stop_requested = True

    runtime.tick = tick
    loop.run()
    between = np.diff(ticks.at)
    assert len(runtime.subjects) == burst
    # a tick period (dt = 1/60 s) holds at most dt / 1 ms readings of work: far fewer than the
    # 512 inputs an untimed batch took before the tick could run again
    assert between.max() <= 20, between.max()


def test_the_tick_sweeps_idle_subjects_in_slices_and_still_forgets_them_all():
    """The tick checks active subjects every time and idle ones a slice at a time (so its cost
    does not grow with idle subjects); every idle subject is still forgotten."""
    from test_runtime import Collect, random_model

    from intentd.daemon import runtime as rt_module

    cfg = parse_config({"daemon": {"max_subjects": 10000}, "input": {"forget_subject_s": 1.0},
                        "goal_sets": {"table": {"ids": ["a", "b"], "positions": [[0.4, 0.2, 0.0], [0.4, -0.2, 0.0]]}}})
    now = [0.0]
    runtime = Runtime(cfg, random_model(), Collect(), clock=lambda: now[0])
    n = 3 * rt_module.FORGET_SWEEP + 10
    for i in range(n):
        runtime.handle(InboxItem(HAND, f"intentd/i{i}/hand", m.encode_hand(m.HandSample(t=5.0, seq=0, p=(0.1, 0.0, 0.2))), 0.0))
    now[0] = 10.0
    runtime.tick(now[0])
    assert len(runtime.subjects) == n - rt_module.FORGET_SWEEP  # one slice per tick
    for _ in range(3):
        runtime.tick(now[0])
    assert not runtime.subjects and runtime.extra["forgotten_subjects"] == n
