"""The daemon's only Zenoh code: session, subscribers, publishers, queryables, liveliness.

Receiving never blocks Zenoh and never runs daemon work on a Zenoh thread. Each subscriber and
queryable has a tiny callback that runs directly on the Zenoh receive thread (``indirect=False``:
no extra Python thread) and only appends ``(kind, key, payload, arrival time)`` to a bounded
:class:`Inbox`; the control loop drains the inbox in its own thread. Why a bounded deque rather
than ``handlers.RingChannel`` drained with ``try_recv``: a ring channel overwrites silently, so
drops could not be counted, and it cannot be waited on with a timeout, so the loop would have to
poll (adding up to a poll period to every sample's latency). The inbox counts every refused
item per kind, and its signal (a bare lock) wakes the loop the moment a sample arrives.

Outgoing: predictions go through one ``zenoh.ext`` advanced publisher per subject with a cache of
the last sample, so a late subscriber that asks for history (``declare_advanced_subscriber`` with
``HistoryConfig(detect_late_publishers=True)``) gets the last prediction; plain subscribers see
ordinary puts. The advanced publisher needs HLC timestamping, which the session configuration
built from ``[zenoh]`` enables; with a user's JSON5 file that leaves it off, the daemon falls back to
plain publishers (logged) and late joiners use the belief queryable (``session.get`` on
``{prefix}/{subject}/belief``), which answers the same question for anyone.

Congestion: predictions and error reports are latest-value streams (``CongestionControl.DROP``):
a slow subscriber must never stall the loop.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import zenoh
import zenoh.ext

from intentd.daemon.config import Config, zenoh_config_file, zenoh_config_json5
from intentd.protocol import keys

__all__ = ["DuplicateDaemon", "Inbox", "InboxItem", "ZenohIO", "open_session", "session_config"]

log = logging.getLogger("intentd.zenoh")

MSGPACK = "application/msgpack"

# input kinds of the inbox
DUPLICATE_QUERY_S = 1.0  # how long a starting daemon asks for another one's liveliness token
HAND, GAZE, GOALS, GOAL_SET, BELIEF_QUERY, STATUS_QUERY = "hand", "gaze", "goals", "goal_set", "belief_q", "status_q"
KINDS = (HAND, GAZE, GOALS, GOAL_SET, BELIEF_QUERY, STATUS_QUERY)


@dataclass(slots=True)
class InboxItem:
    kind: str
    key: str
    payload: object  # bytes for samples, a zenoh.Query for queries
    arrived: float  # time.perf_counter() at receipt


class Inbox:
    """Bounded multi-producer, single-consumer queue with a wake-up signal and drop counters.

    ``put`` is called from Zenoh threads; ``pop`` from the loop. ``deque.append`` and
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

    def put(self, kind: str, key: str, payload) -> bool:
        if len(self._items) >= self.capacity:
            self.dropped[kind] += 1
            if isinstance(payload, zenoh.Query):
                payload.drop()  # finalise it, or the querier waits for its timeout
            return False
        self._items.append(InboxItem(kind, key, payload, time.perf_counter()))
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


class DuplicateDaemon(RuntimeError):
    """Another daemon with this daemon's id already holds ``{prefix}/@daemon/{id}/alive``: two
    would answer every sample twice, so the second refuses to start."""


def is_wildcard(key: str) -> bool:
    """A key expression with wildcard chunks (``*``, ``**``, ``$*``): a put on one reaches every
    subscriber it intersects, i.e. several of the daemon's."""
    return "*" in key


class WildcardFilter:
    """Admits one delivery of each wildcard put: the same sample (same key, payload and HLC
    timestamp) reaching several of the daemon's subscribers is one input, counted once."""

    def __init__(self, size: int = 64):
        self._seen: deque = deque(maxlen=size)

    def first(self, sample: zenoh.Sample, payload: bytes) -> bool:
        stamp = sample.timestamp
        token = (str(sample.key_expr), payload, None if stamp is None else str(stamp))
        if token in self._seen:
            return False
        self._seen.append(token)
        return True


def session_config(cfg: Config) -> zenoh.Config:
    """The session's configuration: a JSON5 file when one is named, else ``[zenoh]``."""
    path = zenoh_config_file(cfg.zenoh)
    if path:
        return zenoh.Config.from_file(path)
    return zenoh.Config.from_json5(zenoh_config_json5(cfg.zenoh))


def open_session(cfg: Config) -> zenoh.Session:
    return zenoh.open(session_config(cfg))


class ZenohIO:
    """Declarations of one daemon on one session. ``close()`` undeclares everything (idempotent)."""

    def __init__(self, cfg: Config, inbox: Inbox):
        self.prefix = cfg.daemon.prefix
        self.daemon_id = cfg.daemon.id
        self.cfg = cfg
        self.inbox = inbox
        self.session: zenoh.Session | None = None
        self._declared: list = []
        self._predictions: dict[str, object] = {}
        self.publish_errors = 0
        self.advanced = True  # advanced publishers with a cache for predictions (see module doc)
        self.duplicates_seen = 0  # other daemons with this id that appeared after the start

    # -- life cycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Open the session, refuse to start beside a daemon with the same id and prefix
        (:class:`DuplicateDaemon`), then declare everything."""
        self.session = open_session(self.cfg)
        s, p = self.session, self.prefix
        inbox = self.inbox
        alive = keys.alive_key(p, self.daemon_id)
        others = [r.ok for r in s.liveliness().get(alive, timeout=DUPLICATE_QUERY_S) if r.ok is not None]
        if others:
            self.close()
            raise DuplicateDaemon(f"another daemon already serves as {alive} (same daemon.id and daemon.prefix)")
        wildcards = WildcardFilter()

        def subscriber(selector: str, kind: str):
            def on_sample(sample: zenoh.Sample, kind=kind):
                key, payload = str(sample.key_expr), sample.payload.to_bytes()
                if "*" in key and not wildcards.first(sample, payload):
                    return  # the same wildcard put, delivered to another of our subscribers
                inbox.put(kind, key, payload)

            return s.declare_subscriber(selector, zenoh.handlers.Callback(on_sample, indirect=False))

        def queryable(selector: str, kind: str):
            def on_query(query: zenoh.Query, kind=kind):
                inbox.put(kind, str(query.key_expr), query)

            return s.declare_queryable(selector, zenoh.handlers.Callback(on_query, indirect=False))

        self._status_pub = s.declare_publisher(keys.status_key(p, self.daemon_id), encoding=MSGPACK)
        self._errors_pub = s.declare_publisher(keys.errors_key(p, self.daemon_id), encoding=MSGPACK,
                                               congestion_control=zenoh.CongestionControl.DROP)
        self._declared += [
            subscriber(keys.hand_selector(p), HAND),
            subscriber(keys.gaze_selector(p), GAZE),
            subscriber(keys.goals_selector(p), GOALS),
            subscriber(keys.goal_set_selector(p), GOAL_SET),
            queryable(keys.belief_selector(p), BELIEF_QUERY),
            queryable(keys.status_key(p, self.daemon_id), STATUS_QUERY),
            s.liveliness().declare_token(alive),
            # a daemon with the same id that starts while this one's token had not reached it yet
            s.liveliness().declare_subscriber(alive, self._on_other_daemon),
            self._status_pub,
            self._errors_pub,
        ]
        log.info("zenoh session %s: subscribed under %s/*, liveliness %s", s.zid(), p,
                 keys.alive_key(p, self.daemon_id))

    def _on_other_daemon(self, sample: zenoh.Sample) -> None:
        # a subscriber on our own token key sees the other daemons' tokens only (not our own)
        if sample.kind == zenoh.SampleKind.PUT:
            self.duplicates_seen += 1
            log.error("another daemon declared %s: two daemons with the same id answer every sample "
                      "twice; stop one of them", sample.key_expr)

    def close(self) -> None:
        session, self.session = self.session, None
        if session is None:
            return
        # closing the session undeclares every entity and stops the callbacks
        try:
            session.close()
        except zenoh.ZError as exc:  # already closing: nothing else to do
            log.debug("session close: %s", exc)
        self._declared.clear()
        self._predictions.clear()

    # -- out ----------------------------------------------------------------------------------
    def _prediction_publisher(self, subject: str):
        pub = self._predictions.get(subject)
        if pub is None:
            key = keys.prediction_key(self.prefix, subject)
            if self.advanced:
                try:
                    pub = zenoh.ext.declare_advanced_publisher(
                        self.session, key, encoding=MSGPACK,
                        congestion_control=zenoh.CongestionControl.DROP,  # latest-value stream
                        cache=zenoh.ext.CacheConfig(max_samples=1), publisher_detection=True)
                except zenoh.ZError as exc:
                    # e.g. a user's JSON5 file without timestamping: late joiners still have the
                    # belief queryable
                    log.warning("advanced publisher unavailable (%s); plain publishers from now on", exc)
                    self.advanced = False
            if pub is None:
                pub = self.session.declare_publisher(key, encoding=MSGPACK,
                                                     congestion_control=zenoh.CongestionControl.DROP)
            self._predictions[subject] = pub
        return pub

    def forget_subject(self, subject: str) -> None:
        pub = self._predictions.pop(subject, None)
        if pub is not None:
            pub.undeclare()

    def _put(self, pub, payload: bytes) -> None:
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            self.publish_errors += 1
            log.warning("put on %s failed: %s", pub.key_expr, exc)

    def publish_prediction(self, subject: str, payload: bytes) -> None:
        self._put(self._prediction_publisher(subject), payload)

    def publish_status(self, payload: bytes) -> None:
        self._put(self._status_pub, payload)

    def publish_error(self, payload: bytes) -> None:
        self._put(self._errors_pub, payload)

    def reply(self, query: zenoh.Query, key: str, payload: bytes | None, error: bytes | None = None) -> None:
        """Answer and finalise a query (``error`` sends a reply error instead)."""
        try:
            if error is not None:
                query.reply_err(error)
            else:
                query.reply(key, payload, encoding=MSGPACK)
        except zenoh.ZError as exc:
            log.warning("reply on %s failed: %s", key, exc)
        finally:
            query.drop()
