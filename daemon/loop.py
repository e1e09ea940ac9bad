"""The loop and its timers: the fixed-rate tick (``[daemon] tick_hz``), reloads, deferred calls.

The loop thread (the main thread) runs the tick (staleness, forgetting, status, the systemd
watchdog), adopts reloads and drains the inputs the :class:`~intentd.daemon.runtime.Dispatcher`
queued, always holding the dispatcher's lock (the threading model is in ``daemon.runtime``). A
reload reads its files on a thread of its own and hands the result to the loop (``call_soon``).
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque

from intentd.daemon.inbox import QUERY_KINDS, Inbox
from intentd.daemon.runtime import Dispatcher, Runtime

__all__ = ["Loop"]

log = logging.getLogger("intentd.runtime")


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
