"""The input kinds and the bounded inbox between the Zenoh callbacks and the loop.

Why a bounded deque rather than ``zenoh.handlers.RingChannel`` drained with ``try_recv``: a ring
channel overwrites silently, so drops could not be counted, and it cannot be waited on with a
timeout, so the loop would have to poll (adding up to a poll period to every queued sample's
latency). The inbox counts every refused item per kind, and its signal (a bare lock) wakes the
loop the moment an item arrives.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

__all__ = ["HAND", "GAZE", "GOALS", "GOAL_SET", "LABEL", "BELIEF_QUERY", "STATUS_QUERY", "KINDS", "QUERY_KINDS",
           "Inbox", "InboxItem"]

# input kinds
HAND, GAZE, GOALS, GOAL_SET, LABEL, BELIEF_QUERY, STATUS_QUERY = (
    "hand", "gaze", "goals", "goal_set", "label", "belief_q", "status_q")
KINDS = (HAND, GAZE, GOALS, GOAL_SET, LABEL, BELIEF_QUERY, STATUS_QUERY)
QUERY_KINDS = (BELIEF_QUERY, STATUS_QUERY)  # dropped queries are not input samples: not in drops


@dataclass(slots=True)
class InboxItem:
    kind: str
    key: str
    payload: object  # bytes for samples, a zenoh.Query for queries
    arrived: float  # time.perf_counter() at receipt


class Inbox:
    """Bounded multi-producer, single-consumer queue with a wake-up signal and drop counters.

    ``put`` is called from Zenoh threads; ``pop`` from the loop (``daemon.loop``). ``deque.append`` and
    ``popleft`` are atomic in CPython, so the only lock is the wake-up signal: a bare lock used as
    a binary semaphore (held = nothing signalled; ``put`` releases it, the loop's ``wait``
    acquires it). Acquiring and releasing are single C calls, where ``threading.Event`` runs a
    condition variable in Python on both threads: that halves the wake-up latency of the loop.
    """

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self._items: deque[InboxItem] = deque()
        self._signal = threading.Lock()
        self._signal.acquire()
        self.dropped = {k: 0 for k in KINDS}

    def put(self, kind: str, key: str, payload, arrived: float | None = None) -> bool:
        """Queue an input (``arrived``: its receipt time, now by default); False when the inbox is
        full (the input is dropped and counted; a query is finalised unanswered)."""
        if len(self._items) >= self.capacity:
            self.dropped[kind] += 1
            if kind in QUERY_KINDS:
                payload.drop()  # finalise it, or the querier waits for its timeout
            return False
        self._items.append(InboxItem(kind, key, payload, time.perf_counter() if arrived is None else arrived))
        self.wake()
        return True

    def __len__(self) -> int:
        return len(self._items)

    def wait(self, timeout: float) -> None:
        """Sleep until an item arrives, ``wake()`` is called, or ``timeout`` seconds pass."""
        if not self._items and timeout > 0:
            self._signal.acquire(timeout=timeout)
        else:
            self._signal.acquire(blocking=False)  # consume a signal already given

    def wake(self) -> None:
        if not self._signal.locked():  # signalled already (the loop is busy): nothing to do
            return
        try:
            self._signal.release()
        except RuntimeError:  # another thread signalled between the test and the release
            pass

    def pop(self) -> InboxItem | None:
        try:
            return self._items.popleft()
        except IndexError:
            return None
