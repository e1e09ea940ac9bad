"""The loop's threading model (``daemon.loop``) and the typed served-model seam (``daemon.model.served``).

The dispatcher handles an input on the calling thread when the runtime is free and queues it
otherwise; nothing is handled twice or lost uncounted, order is kept, and the loop is never
starved. The tick's rate is the daemon's own (``[daemon] tick_hz``), whatever the model's step.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from intentd.daemon.config import parse_config
from intentd.daemon.inbox import HAND, Inbox
from intentd.daemon.limits import check_model_sizes
from intentd.daemon.loop import Loop
from intentd.daemon.runtime import Dispatcher
from intentd.daemon.model.served import ServedInverseLQR, ServedModel, served_model
from intentd.daemon.runtime import Runtime
from tests.test_faults import SteppedClock
from tests.test_runtime import GOALS3, Collect, hand, random_model, reach_episode

CFG = {"goal_sets": {"table": {"ids": ["a", "b", "c"], "positions": GOALS3.tolist()}}}


def setup(**daemon):
    cfg = parse_config({**CFG, "daemon": {"budget_ms": 1000.0, **daemon}})
    out = Collect()
    rt = Runtime(cfg, random_model(), out)
    inbox = Inbox(cfg.daemon.queue_capacity)
    return rt, out, inbox, Dispatcher(rt, inbox, direct=True)


def samples(subject="s", n=40):
    t, p = reach_episode(GOALS3[0])
    return [hand(t[i], p[i], i, "start" if i == 0 else None) for i in range(n)]


def test_a_free_runtime_handles_the_input_on_the_calling_thread():
    rt, out, inbox, dispatch = setup()
    for payload in samples():
        assert dispatch.put(HAND, "intentd/s/hand", payload)
    assert len(inbox) == 0 and rt.extra["direct"] == 40 and rt.extra["queued"] == 0
    assert [p.seq for _, p in out.predictions] == list(range(40))


def test_a_busy_runtime_queues_and_the_loop_handles_in_order_exactly_once():
    """While another thread holds the runtime, inputs queue; once they are queued, later inputs
    queue behind them (order kept) until the loop has drained them; each is handled once."""
    rt, out, inbox, dispatch = setup()
    payloads = samples()
    for payload in payloads[:10]:
        dispatch.put(HAND, "intentd/s/hand", payload)
    dispatch.lock.acquire()  # the runtime busy with another input
    for payload in payloads[10:25]:
        dispatch.put(HAND, "intentd/s/hand", payload)
    dispatch.lock.release()
    for payload in payloads[25:]:  # the inbox is not empty: these queue behind
        dispatch.put(HAND, "intentd/s/hand", payload)
    assert len(inbox) == 30 and rt.extra["queued"] == 30
    loop = Loop(rt, inbox, dispatcher=dispatch)
    loop._drain(next_tick=float("inf"))
    assert len(inbox) == 0
    assert [p.seq for _, p in out.predictions] == list(range(40))  # in order, none twice, none lost
    assert rt.counters.samples == 40


def test_inputs_queue_while_the_loop_waits_for_the_runtime():
    """The loop cannot be starved: once it asks for the lock, new inputs are queued, not handled."""
    rt, out, inbox, dispatch = setup()
    dispatch.lock.acquire()  # an input in hand on a Zenoh thread
    waiting = threading.Thread(target=dispatch.acquire_for_loop)
    waiting.start()
    while not dispatch.loop_waiting:
        pass
    dispatch.put(HAND, "intentd/s/hand", samples(n=1)[0])
    assert len(inbox) == 1 and rt.extra["direct"] == 0
    dispatch.lock.release()
    waiting.join(timeout=10)
    assert not waiting.is_alive() and not dispatch.loop_waiting and dispatch.lock.locked()
    dispatch.lock.release()


def test_a_full_inbox_drops_and_counts():
    rt, out, inbox, dispatch = setup(queue_capacity=5)
    Loop(rt, inbox, dispatcher=dispatch)  # wires the drop counters into the status
    dispatch.lock.acquire()
    for payload in samples(n=8):
        dispatch.put(HAND, "intentd/s/hand", payload)
    dispatch.lock.release()
    assert len(inbox) == 5 and rt.inbox_drops() == 3 and rt.status().drops == 3


def test_a_bug_in_handling_is_counted_not_raised_into_zenoh():
    rt, out, inbox, dispatch = setup()

    def broken(*args):
        raise RuntimeError("a bug")

    rt.handle_input = broken
    assert dispatch.put(HAND, "intentd/s/hand", samples(n=1)[0])
    assert rt.errors["internal-error"] == 1 and not dispatch.lock.locked()


@pytest.mark.parametrize("tick_hz", [20.0, 100.0])
def test_the_tick_rate_is_the_configured_one_not_the_models_step(tick_hz):
    cfg = parse_config({**CFG, "daemon": {"tick_hz": tick_hz, "status_period_s": 1e9}})
    clock = SteppedClock(1e-4)
    rt = Runtime(cfg, random_model(dt=1 / 60), Collect(), clock=clock)
    loop = Loop(rt, Inbox(8), clock=clock)
    loop.inbox.wait = lambda timeout: None  # the stepped clock, not the wall clock, paces the loop
    original = rt.tick

    def tick(now):
        original(now)
        if now >= 2.0:
            loop.stop_requested = True

    rt.tick = tick
    loop.run()
    assert rt.tick_s == pytest.approx(1 / tick_hz)
    assert rt.extra["ticks"] == pytest.approx(2.0 * tick_hz, abs=2)


def test_every_served_kind_implements_the_interface():
    lqr = served_model(random_model())
    assert isinstance(lqr, ServedInverseLQR) and isinstance(lqr, ServedModel)
    assert lqr.forecast_step_s == lqr.state_step_s == pytest.approx(1 / 60)
    assert lqr.adapts and lqr.horizon_lengths == (40, 80, 120) and lqr.grid_cells == 0
    assert served_model(lqr) is lqr
    check_model_sizes(lqr)
    post = lqr.new_posterior(GOALS3)
    assert np.isclose(post.probabilities.sum(), 1.0)
    with pytest.raises(ValueError, match="cannot be served"):
        served_model(object())


def test_a_grid_model_is_served_without_a_time_step_of_its_own(small_medirl):
    from intentd.daemon.model.grid_predictor import ServedGridModel

    _, goal_set, grid = small_medirl
    served = served_model(grid, forecast_step_s=0.05)
    assert isinstance(served, ServedGridModel) and isinstance(served, ServedModel)
    assert served.state_step_s is None and served.forecast_step_s == 0.05 and not served.adapts
    assert served.grid_cells == grid.spec.n_cells
    check_model_sizes(served)  # no dt to check: every sample is a state
    assert served.expected_duration(np.zeros(3), np.ones(3)) is None
