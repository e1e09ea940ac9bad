"""The daemon's Zenoh code: session, subscribers, publishers, queryables, liveliness (a group's
membership and ownership live in ``intentd.daemon.sharding``, on this module's session).

Receiving never blocks Zenoh. Each subscriber and queryable has a tiny callback that runs directly
on the Zenoh receive thread (``indirect=False``: no extra Python thread) and hands
``(kind, key, payload)`` to an :class:`InputSink` -- the runtime's ``Dispatcher`` in the daemon,
which queues it for the loop thread or, with ``receive = "direct"``, processes it right there
when the runtime is free (``daemon.runtime`` documents the threading model).

Outgoing: predictions are ``session.put`` on ``{prefix}/{subject}/prediction``, with no
per-subject declaration. A declared publisher per subject (and more so a ``zenoh.ext`` advanced
publisher, with its cache queryable and liveliness token) makes every further declaration cost
more the more are declared: measured in one session, a new advanced publisher cost 0.8 ms
among the first thousand and 15 ms past three thousand, a plain one 0.3 ms and 4.5 ms, while a put
on a new key stays at 0.01-0.03 ms. A late joiner asks instead: one queryable on
``{prefix}/*/prediction`` answers a ``get`` with the last prediction published for that subject
(the bytes kept per subject, answered on the Zenoh thread: a dictionary look-up and a reply, no
daemon work), and ``{prefix}/{subject}/belief`` answers the current belief.

Congestion: predictions and error reports are latest-value streams (``CongestionControl.DROP``):
a slow subscriber must never stall the loop.

Which subjects: ``daemon.subjects`` (a key-expression chunk, ``*`` by default) replaces the ``*``
of every per-subject selector, so a static shard receives its own subjects' samples only. In a
group (``daemon.group``) nothing per subject is declared at open: ``intentd.daemon.sharding``
calls ``_claim`` and ``_release`` from its thread as ownership moves, which declare and undeclare
the six per-subject entities (hand, gaze, goals and label subscribers, belief and prediction queryables)
of one subject; ``publish_prediction`` publishes nothing for a subject the group has moved away,
and ``on_release`` tells the daemon's owner to drop the subject's state.
"""
from __future__ import annotations

import logging
from collections import deque
from typing import Protocol

import zenoh

from intentd.daemon.config import Config, zenoh_config_file, zenoh_config_json5
from intentd.daemon.inbox import BELIEF_QUERY, GAZE, GOAL_SET, GOALS, HAND, LABEL, STATUS_QUERY
from intentd.protocol import keys

__all__ = ["DuplicateDaemon", "InputSink", "WildcardFilter", "ZenohIO", "open_session", "session_config"]

log = logging.getLogger("intentd.zenoh")

MSGPACK = "application/msgpack"

DUPLICATE_QUERY_S = 1.0  # how long a starting daemon asks for another one's liveliness token


class InputSink(Protocol):
    """Where the callbacks hand every input (``Inbox`` or the loop's ``Dispatcher``)."""

    def put(self, kind: str, key: str, payload) -> bool: ...


class DuplicateDaemon(RuntimeError):
    """Another daemon with this daemon's id already holds ``{prefix}/@daemon/{id}/alive``: two
    would answer every sample twice, so the second refuses to start."""


class WildcardFilter:
    """Admits one delivery of each wildcard put (a key with ``*``: it reaches every subscriber it
    intersects): the same sample (same key, payload and HLC timestamp) reaching several of the
    daemon's subscribers is one input, counted once. Without timestamps (a user's JSON5 that turns
    them off) identical payloads on one wildcard key within the last ``size`` count once."""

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

    def __init__(self, cfg: Config, inbox: InputSink):
        self.prefix = cfg.daemon.prefix
        self.daemon_id = cfg.daemon.id
        self.cfg = cfg
        self.inbox = inbox
        self.session: zenoh.Session | None = None
        self._declared: list = []
        self._last: dict[str, tuple[str, bytes]] = {}  # subject -> (prediction key, last payload)
        self.publish_errors = 0
        self.ros2 = None  # the optional [ros2] output (intentd.daemon.ros2_output), on open()
        self.duplicates_seen = 0  # other daemons with this id that appeared after the start
        self.unowned_suppressed = 0  # group: predictions of subjects moved away, not published
        self.group = None  # the daemon's group membership (intentd.daemon.sharding), on open()
        self._owned_entities: dict[str, list] = {}  # group: subject -> what serves it
        # group: called (on the group's thread) with a subject this daemon no longer owns, after
        # its subscriptions are gone; the daemon's owner drops the subject's state
        self.on_release = lambda subject: None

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

        def subject_entities(subjects: str) -> list:
            """What serves the subjects ``subjects`` (a chunk: ``*``, ``cell-a-$*`` or one name)."""
            return [
                subscriber(keys.hand_selector(p, subjects), HAND),
                subscriber(keys.gaze_selector(p, subjects), GAZE),
                subscriber(keys.goals_selector(p, subjects), GOALS),
                subscriber(keys.label_selector(p, subjects), LABEL),
                queryable(keys.belief_selector(p, subjects), BELIEF_QUERY),
                s.declare_queryable(keys.prediction_selector(p, subjects),
                                    zenoh.handlers.Callback(self._on_prediction_query, indirect=False)),
            ]

        self._subject_entities = subject_entities
        chunk = self.cfg.daemon.subjects
        self._status_pub = s.declare_publisher(keys.status_key(p, self.daemon_id), encoding=MSGPACK)
        self._errors_pub = s.declare_publisher(keys.errors_key(p, self.daemon_id), encoding=MSGPACK,
                                               congestion_control=zenoh.CongestionControl.DROP)
        # without a group, this daemon serves every subject of its chunk; in a group, the ones it owns
        self._declared += [] if self.cfg.daemon.group else subject_entities(chunk)
        self._declared += [
            subscriber(keys.goal_set_selector(p), GOAL_SET),
            queryable(keys.status_key(p, self.daemon_id), STATUS_QUERY),
            s.liveliness().declare_token(alive),
            # a daemon with the same id that starts while this one's token had not reached it yet
            s.liveliness().declare_subscriber(alive, self._on_other_daemon),
            self._status_pub,
            self._errors_pub,
        ]
        if self.cfg.daemon.group:
            from intentd.daemon.sharding import Group

            self.group = Group(s, p, self.daemon_id, self.cfg.daemon.group, chunk, self._claim, self._release,
                               forget_s=self.cfg.input.forget_subject_s)
            self.group.start()
        log.info("zenoh session %s: %s %s/%s, liveliness %s", s.zid(),
                 f"in group {self.cfg.daemon.group}, serving its share of" if self.group else "subscribed under",
                 p, chunk, keys.alive_key(p, self.daemon_id))
        if self.cfg.ros2.enabled:
            from intentd.daemon.ros2_output import Ros2Output

            self.ros2 = Ros2Output(s, self.cfg.ros2)

    def _on_other_daemon(self, sample: zenoh.Sample) -> None:
        # a subscriber on our own token key sees the other daemons' tokens only (not our own)
        if sample.kind == zenoh.SampleKind.PUT:
            self.duplicates_seen += 1
            log.error("another daemon declared %s: two daemons with the same id answer every sample "
                      "twice; stop one of them", sample.key_expr)

    # -- group ownership (called on the group's thread) ---------------------------------------------
    def _claim(self, subject: str) -> None:
        self._owned_entities[subject] = self._subject_entities(subject)

    def _release(self, subject: str) -> None:
        for entity in self._owned_entities.pop(subject, ()):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare for %s: %s", subject, exc)
        self.on_release(subject)

    def close(self) -> None:
        session, self.session = self.session, None
        if session is None:
            return
        group, self.group = self.group, None
        if group is not None:
            group.close()
        # closing the session undeclares every entity and stops the callbacks
        try:
            session.close()
        except zenoh.ZError as exc:  # already closing: nothing else to do
            log.debug("session close: %s", exc)
        self._declared.clear()
        self._owned_entities.clear()
        self._last.clear()
        self.ros2 = None

    # -- out ----------------------------------------------------------------------------------
    def forget_subject(self, subject: str) -> None:
        self._last.pop(subject, None)
        if self.ros2 is not None:
            self.ros2.forget(subject)

    def _on_prediction_query(self, query: zenoh.Query) -> None:
        """A late joiner's ``get`` on a subject's prediction key: the last prediction published."""
        try:
            subject = keys.parse_subject(self.prefix, str(query.key_expr), "prediction")
            last = self._last.get(subject) if subject is not None else None
            if last is None:
                query.reply_err(b"no prediction published for " + str(query.key_expr).encode()[:200])
            else:
                query.reply(last[0], last[1], encoding=MSGPACK)
        except zenoh.ZError as exc:
            log.debug("prediction query: %s", exc)
        finally:
            query.drop()

    def _put(self, pub, payload: bytes) -> None:
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            self.publish_errors += 1
            log.warning("put on %s failed: %s", pub.key_expr, exc)

    def serves(self, subject: str) -> bool:
        """Whether this daemon answers ``subject`` now (always, outside a group)."""
        group = self.group
        return group is None or subject in group.owned

    def publish_prediction(self, subject: str, payload: bytes) -> None:
        group = self.group
        if group is not None and subject not in group.owned:
            self.unowned_suppressed += 1  # moved to another member: it answers now
            return
        last = self._last.get(subject)
        key = last[0] if last is not None else keys.prediction_key(self.prefix, subject)
        self._last[subject] = (key, payload)
        try:
            self.session.put(key, payload, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError as exc:
            self.publish_errors += 1
            log.warning("put on %s failed: %s", key, exc)
        if self.ros2 is not None:
            self.ros2.publish(subject, payload)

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
