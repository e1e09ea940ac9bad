"""The loop and its timers, and the threading model of the daemon.

Threads: Zenoh's receive threads run the subscribers' and queryables' callbacks (``zenoh_io``);
the loop thread (:class:`Loop`, the main thread) runs the fixed-rate tick (staleness, forgetting,
status, the systemd watchdog), reloads and deferred calls; a reload reads its files on a thread of
its own and hands the result to the loop.

Who owns a subject's state: whoever holds :attr:`Dispatcher.lock`. Every call into the
:class:`~intentd.daemon.runtime.Runtime` is made with it held, so the runtime itself needs no
locks and sees one input at a time.

The way of an input (:meth:`Dispatcher.put`, on the Zenoh thread), with ``receive = "direct"``:

- when the inbox is empty, the loop is not waiting for the lock and the lock is free, the input is
  handled right there on the Zenoh thread (no hand-over to another thread: that hop costs a
  thread wake-up and a GIL hand-over per sample);
- otherwise it is appended to the bounded :class:`~intentd.daemon.inbox.Inbox` (a full inbox drops
  and counts it) and the loop handles it, in arrival order, at its next turn.

No input is handled twice or lost uncounted: each is either handled at once under the lock or
appended to the inbox, from which only the loop pops it, once, under the lock. Order within a
subject is kept: an input is handled directly only when nothing is queued before it. The work per
callback is bounded as everywhere (one input; the per-sample budget and overrun counting are the
runtime's), no callback blocks on I/O (predictions are non-blocking puts), and the loop cannot be
starved: while it waits for the lock, new inputs are queued rather than handled, so it gets the
lock after at most the input in hand. With ``receive = "queue"`` every input goes through the
inbox (the previous design; kept to measure the two side by side, ``intentd bench e2e``).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque

from intentd.daemon.inbox import QUERY_KINDS, Inbox
from intentd.daemon.runtime import Runtime

__all__ = ["Dispatcher", "Loop"]

log = logging.getLogger("intentd.runtime")


class Dispatcher:
    """Hands each input to the runtime: at once on the calling thread, or through the inbox."""

    def __init__(self, runtime: Runtime, inbox: Inbox, *, direct: bool = True, clock=time.perf_counter):
        self.runtime = runtime
        self.inbox = inbox
        self.direct = bool(direct)
        self.clock = clock
        self.lock = threading.Lock()  # held by whoever calls into the runtime
        self.loop_waiting = False  # the loop wants the lock: inputs queue until it has had it

    def put(self, kind: str, key: str, payload) -> bool:
        """An input from a Zenoh callback; never raises, never blocks on anything but the lock's
        current holder finishing its input (never: ``acquire(blocking=False)``)."""
        arrived = self.clock()
        inbox = self.inbox
        if self.direct and not self.loop_waiting and not len(inbox) and self.lock.acquire(blocking=False):
            try:
                self.runtime.extra["direct"] += 1
                self.handle(kind, key, payload, arrived)
            finally:
                self.lock.release()
            return True
        queued = inbox.put(kind, key, payload, arrived)
        if queued:
            self.runtime.extra["queued"] += 1
        return queued

    def handle(self, kind: str, key: str, payload, arrived: float) -> None:
        """One input, with the lock held; a bug is counted and logged, never raised."""
        runtime = self.runtime
        try:
            runtime.handle_input(kind, key, payload, arrived)
        except Exception:  # a bug must not kill the daemon: count it, log it, go on
            runtime.count_internal_error()
            log.exception("handling %s on %s", kind, key)
            if kind in QUERY_KINDS:
                try:
                    payload.drop()
                except Exception:
                    pass

    def acquire_for_loop(self) -> None:
        self.loop_waiting = True
        self.lock.acquire()
        self.loop_waiting = False


class Loop:
    """The fixed-rate loop: sleeps on the inbox until input or the next tick (``[daemon] tick_hz``),
    drains the inbox, runs ``Runtime.tick`` and pings the watchdog -- all in the calling thread."""

    MAX_BATCH = 512  # inputs handled at most between two turns of the loop

    def __init__(self, runtime: Runtime, inbox: Inbox, watchdog=None, notifier=None, clock=time.perf_counter,
                 dispatcher: Dispatcher | None = None):
        self.runtime = runtime
        self.notifier = notifier
        self._status_line_at = -math.inf
        self.inbox = inbox
        self.dispatcher = dispatcher if dispatcher is not None else Dispatcher(runtime, inbox, direct=False, clock=clock)
        self.watchdog = watchdog
        self.clock = clock
        self.stop_requested = False
        self.reload_requested = False
        self.on_reload = None  # callable run in the loop thread when reload_requested
        self._soon: deque = deque()  # callables other threads hand to the loop thread
        runtime.inbox_drops = lambda: sum(n for kind, n in inbox.dropped.items() if kind not in QUERY_KINDS)
        runtime.query_drops = lambda: sum(inbox.dropped[kind] for kind in QUERY_KINDS)

    def request_stop(self) -> None:
        self.stop_requested = True
        self.inbox.wake()

    def call_soon(self, fn) -> None:
        """Run ``fn`` in the loop thread, with the runtime's lock, at its next turn (from any thread)."""
        self._soon.append(fn)
        self.inbox.wake()

    def request_reload(self) -> None:
        self.reload_requested = True
        self.inbox.wake()

    def run(self) -> None:
        runtime, inbox, dispatcher = self.runtime, self.inbox, self.dispatcher
        next_tick = self.clock()
        while not self.stop_requested:
            now = self.clock()
            if now >= next_tick:
                dispatcher.acquire_for_loop()
                try:
                    runtime.tick(now)
                except Exception:  # as for inputs: a bug is counted and logged, the loop goes on
                    runtime.count_internal_error()
                    log.exception("tick")
                finally:
                    dispatcher.lock.release()
                if self.watchdog is not None:
                    self.watchdog.tick()
                if self.notifier is not None and now - self._status_line_at >= max(1.0, runtime.cfg.daemon.status_period_s):
                    self._status_line_at = now
                    self.notifier.status(runtime.status_line())
                tick_s = runtime.tick_s
                next_tick += tick_s
                if next_tick < now:  # fell behind by more than a tick: do not burst to catch up
                    runtime.extra["late_ticks"] += 1
                    next_tick = now + tick_s
            if self.reload_requested:
                self.reload_requested = False
                if self.on_reload is not None:
                    self.on_reload()
            if self._soon:
                dispatcher.acquire_for_loop()
                try:
                    while self._soon:
                        try:
                            self._soon.popleft()()
                        except Exception:  # as for inputs: counted and logged, the loop goes on
                            runtime.count_internal_error()
                            log.exception("deferred call")
                finally:
                    dispatcher.lock.release()
            inbox.wait(next_tick - self.clock())
            if len(inbox):
                self._drain(next_tick)

    def _drain(self, next_tick: float) -> None:
        """Handle queued inputs, in order, until the inbox is empty, ``MAX_BATCH`` are handled or
        the next tick is due: the tick (staleness, status, watchdog) runs before any further
        input, whatever a burst costs per item."""
        inbox, dispatcher, clock = self.inbox, self.dispatcher, self.clock
        dispatcher.acquire_for_loop()
        try:
            for _ in range(self.MAX_BATCH):
                if clock() >= next_tick:
                    break
                item = inbox.pop()
                if item is None:
                    break
                dispatcher.handle(item.kind, item.key, item.payload, item.arrived)
        finally:
            dispatcher.lock.release()
