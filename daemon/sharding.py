"""Groups of daemons sharing subjects: membership, subject discovery and rendezvous ownership.

Every key is in PROTOCOL.md, section "Groups", with golden vectors.

Membership. A daemon of group ``g`` holds the liveliness token ``{prefix}/@daemon/{id}/alive/{g}``
(beside its own ``{prefix}/@daemon/{id}/alive``) and subscribes, with history, to
``{prefix}/@daemon/*/alive/{g}``: the members are the ids of the tokens alive. A member that
dies, even by SIGKILL, loses its token when the router drops its session (at once when its
sockets close; within the Zenoh lease, 10 s by default, when its host vanishes).

Ownership by rendezvous (highest-random-weight) hashing: the owner of subject ``s`` among members
``M`` is ``argmax_{m in M} w(m, s)`` with the weight ``w(m, s)`` the first 8 bytes, big-endian, of
BLAKE2b-64 of ``m + "\\n" + s`` (UTF-8), ties broken by the larger id. Every member computes the
same owner from the same member set, with no message between them, and a member joining or
leaving moves only the subjects it wins or held (1/|M| of them on average).

Discovery. A subject exists for the group while the liveliness token ``{prefix}/@subject/{s}`` is
alive. An intent-aware publisher declares it itself; for plain publishers, which declare nothing,
the group's *discovery leader* -- the owner of the reserved name ``@discovery``, so leadership
moves by the same rule -- holds one subscriber on ``{prefix}/{subjects}/hand`` and declares the
token of each subject it hears, undeclaring it after ``forget_s`` without a sample. That costs the
leader one more delivery of every hand sample of the group (a dictionary look-up in the callback;
measured by ``intentd bench load --daemons K``); the other members receive only their own
subjects. A subject whose token disappears (its publisher or the leader died) stays known for
``ABSENT_GRACE_S``, long enough for a new leader to announce it again, so ownership does not
flap when the leader fails.

Hand-over: break before make. A member that loses a subject stops publishing its predictions at
once (``Group.owned`` is read on every publication), undeclares its subscriptions, then drops the
subject from its queryable ``{prefix}/@daemon/{id}/owned``. A member that gains a subject first
asks every member's ``owned`` (one ``get``) and claims only subjects no other live member still
serves, asking again every ``RETRY_S`` for the others (after ``CLAIM_WAIT_S`` it claims anyway,
counted and logged: a member that never lets go must not leave a subject unanswered). A dead
member answers nothing, so failover claims at once. A joiner first gathers the members and
subjects alive for ``SETTLE_S``. A moved subject's belief restarts: the new owner starts it fresh from the next
sample (its reach detector finds the next reach onset); nothing of the old owner's belief is
handed over, so a reach in flight during a move loses its prior evidence.

Threading: Zenoh callbacks only put events on a queue; one thread of this module owns the member
and subject sets and makes every declaration, so decisions are serial and never run on a Zenoh
thread.
"""
from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable

from intentd.protocol import keys

__all__ = ["DISCOVERY", "Group", "announce_key", "announce_selector", "decode_owned", "encode_owned", "leader",
           "member_key", "member_selector", "owned_key", "owned_selector", "owner", "owners", "parse_announced",
           "parse_member", "rendezvous_weight"]

log = logging.getLogger("intentd.sharding")

DISCOVERY = "@discovery"  # the reserved name whose owner is the discovery leader (no subject starts with @)
SUBJECT_CHUNK = "@subject"
SETTLE_S = 0.2  # a joining member first gathers the members and subjects alive for this long
CLAIM_WAIT_S = 2.0  # longest wait for another member to let a subject go before claiming it anyway
RETRY_S = 0.05  # while a claim waits, the others' owned lists are asked again this often
ABSENT_GRACE_S = 2.0  # a subject without its token stays known this long (a new leader announces it again)
SWEEP_S = 0.5  # the thread's housekeeping period
MAX_DISCOVERED = 10_000  # distinct keys the leader tracks; more are counted and ignored


# --- pure rules ----------------------------------------------------------------------------------


def rendezvous_weight(member: str, subject: str) -> int:
    """``w(m, s)``: the first 8 bytes of BLAKE2b-64(``m "\\n" s``), big-endian, as an integer."""
    digest = hashlib.blake2b(f"{member}\n{subject}".encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(subject: str, members: Iterable[str]) -> str | None:
    """The member with the highest weight for ``subject`` (ties: the larger id); None without members."""
    best = None
    for member in members:
        key = (rendezvous_weight(member, subject), member)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def owners(subjects: Iterable[str], members: Iterable[str]) -> dict[str, str]:
    members = tuple(members)
    return {s: owner(s, members) for s in subjects}


def leader(members: Iterable[str]) -> str | None:
    """The member holding the discovery subscription."""
    return owner(DISCOVERY, members)


# --- keys --------------------------------------------------------------------------------------------


def member_key(prefix: str, daemon_id: str, group: str) -> str:
    """``{prefix}/@daemon/{id}/alive/{group}``: a member's liveliness token."""
    return f"{keys.alive_key(prefix, daemon_id)}/{keys.validate_daemon_id(group)}"


def member_selector(prefix: str, group: str) -> str:
    return f"{keys.alive_selector(prefix)}/{keys.validate_daemon_id(group)}"


def parse_member(prefix: str, group: str, key: str) -> str | None:
    tail = "/alive/" + group
    if not key.endswith(tail):
        return None
    return keys.parse_daemon_id(prefix, key[: -len("/" + group)], "alive")


def owned_key(prefix: str, daemon_id: str) -> str:
    """``{prefix}/@daemon/{id}/owned``: queryable, the subjects a member serves now."""
    return keys.alive_key(prefix, daemon_id)[: -len("alive")] + "owned"


def owned_selector(prefix: str) -> str:
    return keys.alive_selector(prefix)[: -len("alive")] + "owned"


def encode_owned(group: str, daemon_id: str, subjects: Iterable[str]) -> bytes:
    """The ``owned`` reply: msgpack ``{"group": str, "daemon": str, "subjects": [str, ...]}`` (sorted)."""
    import msgpack

    return msgpack.packb({"group": group, "daemon": daemon_id, "subjects": sorted(subjects)})


def decode_owned(payload: bytes) -> tuple[str, str, tuple[str, ...]] | None:
    """(group, daemon, subjects) of an ``owned`` reply, or None for anything else (never raises)."""
    import msgpack

    try:
        obj = msgpack.unpackb(payload, raw=False)
        group, daemon, subjects = obj["group"], obj["daemon"], obj["subjects"]
        if isinstance(group, str) and isinstance(daemon, str) and isinstance(subjects, list) \
                and all(isinstance(x, str) for x in subjects):
            return group, daemon, tuple(subjects)
    except Exception:  # noqa: BLE001 -- network input: anything malformed is no answer
        pass
    return None


def announce_key(prefix: str, subject: str) -> str:
    """``{prefix}/@subject/{subject}``: the liveliness token saying the subject exists."""
    return f"{keys.validate_prefix(prefix)}/{SUBJECT_CHUNK}/{keys.validate_subject(subject)}"


def announce_selector(prefix: str, subjects: str = keys.ALL_SUBJECTS) -> str:
    if subjects != keys.ALL_SUBJECTS:
        keys.validate_subjects_chunk(subjects)
    return f"{keys.validate_prefix(prefix)}/{SUBJECT_CHUNK}/{subjects}"


def parse_announced(prefix: str, key: str) -> str | None:
    head = f"{prefix}/{SUBJECT_CHUNK}/"
    if not key.startswith(head):
        return None
    name = key[len(head):]
    return name if keys.is_valid_name(name) and name not in keys.RESERVED_SUBJECTS else None


# --- the group on a session ----------------------------------------------------------------------------


class Group:
    """One daemon's membership of a group on an open session.

    ``on_gain(subject)`` and ``on_lose(subject)`` run on this module's thread when ownership
    moves; ``owned`` (a set read by the publishing thread) is updated before ``on_lose`` runs, so
    a subject lost is never published again by this member.
    """

    def __init__(self, session, prefix: str, daemon_id: str, group: str, subjects: str,
                 on_gain: Callable[[str], None], on_lose: Callable[[str], None], forget_s: float = 30.0,
                 settle_s: float = SETTLE_S, absent_grace_s: float = ABSENT_GRACE_S, clock=time.monotonic):
        self.session, self.prefix, self.me, self.group, self.subjects = session, prefix, daemon_id, group, subjects
        self.on_gain, self.on_lose = on_gain, on_lose
        self.forget_s, self.settle_s, self.absent_grace_s, self.clock = forget_s, settle_s, absent_grace_s, clock
        self.members: set[str] = {daemon_id}
        self.present: set[str] = set()  # subjects with a token alive
        self.absent_since: dict[str, float] = {}  # subject -> when its last token went
        self.owned: set[str] = set()
        self._owned_reply = encode_owned(group, daemon_id, ())  # replaced whole (read on Zenoh threads)
        self._waiting: dict[str, float] = {}  # subject -> since when its claim waits for another member
        self.counters = {"moves_in": 0, "moves_out": 0, "announced": 0, "discovery_refused": 0, "leader_changes": 0,
                         "claims_waited": 0, "claims_forced": 0}
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._heard: dict[str, float] = {}  # leader: hand key -> last arrival (written on the Zenoh thread)
        self._tokens: dict[str, object] = {}  # leader: subject -> its announcement token
        self._discovery = None
        self._declared: list = []
        self._started = clock()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="intentd-group", daemon=True)

    # -- life cycle --------------------------------------------------------------------------------
    def start(self) -> None:
        import zenoh

        s, ev, PUT = self.session, self._events, zenoh.SampleKind.PUT
        live = s.liveliness()

        def on_member(sample):
            ev.put(("member", str(sample.key_expr), sample.kind == PUT))

        def on_announced(sample):
            ev.put(("announced", str(sample.key_expr), sample.kind == PUT))

        def on_owned_query(query):
            try:
                query.reply(owned_key(self.prefix, self.me), self._owned_reply)
            except zenoh.ZError:
                pass
            finally:
                query.drop()

        self._declared += [
            s.declare_queryable(owned_key(self.prefix, self.me), zenoh.handlers.Callback(on_owned_query, indirect=False)),
            live.declare_token(member_key(self.prefix, self.me, self.group)),
            live.declare_subscriber(member_selector(self.prefix, self.group), on_member, history=True),
            live.declare_subscriber(announce_selector(self.prefix, self.subjects), on_announced, history=True),
        ]
        self._started = self.clock()
        self._thread.start()
        log.info("group %s: member %s, subjects %s", self.group, self.me, self.subjects)

    def close(self) -> None:
        self._stop = True
        self._events.put(("stop", "", False))
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5)
        for entity in self._declared + list(self._tokens.values()) + ([self._discovery] if self._discovery else []):
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already: nothing else to do
                pass
        self._declared.clear()
        self._tokens.clear()
        self._discovery = None

    # -- the thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        next_sweep = self.clock()
        while not self._stop:
            wait = (RETRY_S if self._waiting else SWEEP_S) if self._settled else \
                max(0.0, self._started + self.settle_s - self.clock())
            try:
                event = self._events.get(timeout=wait)
            except queue.Empty:
                event = None
            changed = False
            while event is not None:
                if event[0] == "stop":
                    return
                try:
                    changed |= self._apply(event)
                except Exception:  # never let the group thread die: log, go on with the next event
                    log.exception("group %s: event %s", self.group, event[:2])
                    changed = True
                try:
                    event = self._events.get_nowait()
                except queue.Empty:
                    event = None
            now = self.clock()
            try:
                if now >= next_sweep:
                    next_sweep = now + SWEEP_S
                    changed |= self._sweep(now)
                if changed or self._waiting or (self.clock() - self._started >= self.settle_s and not self._settled):
                    self._rebalance()
            except Exception:  # likewise: log, and the next event or sweep tries again
                log.exception("group %s: rebalance", self.group)

    _settled = False

    def _apply(self, event) -> bool:
        kind, key, put = event
        if kind == "member":
            member = parse_member(self.prefix, self.group, key)
            if member is None or member == self.me:
                return False
            before = set(self.members)
            (self.members.add if put else self.members.discard)(member)
            if self.members != before:
                log.info("group %s: member %s %s (%d members)", self.group, member, "joined" if put else "left",
                         len(self.members))
                return True
            return False
        if kind == "announced":
            subject = parse_announced(self.prefix, key)
            if subject is None:
                return False
            return self._presence(subject, put)
        if kind == "heard":
            return self._heard_new(key)
        return False

    def _presence(self, subject: str, alive: bool) -> bool:
        """A token of ``subject`` appeared or went; True when the subject is new to the group."""
        new = subject not in self.present and subject not in self.absent_since
        if alive:
            self.present.add(subject)
            self.absent_since.pop(subject, None)
        elif subject in self.present:
            self.present.discard(subject)
            self.absent_since[subject] = self.clock()
        return new

    def _still_announced(self, subject: str) -> bool:
        """Several tokens may announce one subject (its publisher's, the leader's) and a DELETE
        says only that one went: before a subject is retired, the others are asked for."""
        if subject in self._tokens:
            return True
        try:
            replies = list(self.session.liveliness().get(announce_key(self.prefix, subject), timeout=1.0))
        except Exception:  # noqa: BLE001 -- the session may be closing: treat it as gone
            return False
        return any(r.ok is not None for r in replies)

    def _heard_new(self, key: str) -> bool:
        """Leader: a hand key heard for the first time (or again after being forgotten)."""
        subject = keys.parse_subject(self.prefix, key, "hand")
        if subject is None or subject in self._tokens or self._discovery is None:
            return False
        try:
            self._tokens[subject] = self.session.liveliness().declare_token(announce_key(self.prefix, subject))
        except Exception as exc:  # noqa: BLE001 -- the session may be closing
            log.warning("group %s: cannot announce %s: %s", self.group, subject, exc)
            return False
        self.counters["announced"] += 1
        # our own liveliness subscriber may not report our own token: note it here
        return self._presence(subject, True)

    def _sweep(self, now: float) -> bool:
        changed = False
        for subject, since in list(self.absent_since.items()):
            if now - since > self.absent_grace_s:
                del self.absent_since[subject]
                if self._still_announced(subject):
                    self.present.add(subject)
                else:
                    changed = True  # retired: its owner lets it go
        if self._discovery is not None:  # retire announcements of subjects no longer heard
            for key, last in list(self._heard.items()):
                if now - last > self.forget_s:
                    self._heard.pop(key, None)
                    subject = keys.parse_subject(self.prefix, key, "hand")
                    token = self._tokens.pop(subject, None) if subject else None
                    if token is not None:
                        token.undeclare()
                        changed |= self._presence(subject, False)
        return changed

    def known(self) -> set[str]:
        return self.present | set(self.absent_since)

    def _held_by_others(self, subjects: set[str]) -> set[str]:
        """Which of ``subjects`` another live member of the group still serves (its ``owned`` reply)."""
        held: set[str] = set()
        try:
            replies = list(self.session.get(owned_selector(self.prefix), timeout=1.0))
        except Exception:  # noqa: BLE001 -- the session may be closing: nobody to wait for
            return held
        for reply in replies:
            if reply.ok is None:
                continue
            owned = decode_owned(reply.ok.payload.to_bytes())
            if owned is not None and owned[0] == self.group and owned[1] != self.me:
                held |= subjects & set(owned[2])
        return held

    def _rebalance(self) -> None:
        """Release what another member owns now, at once; claim what this one owns once no other
        live member still serves it (break before make), or after ``CLAIM_WAIT_S`` regardless."""
        if self.clock() - self._started < self.settle_s:
            return  # joining: the members and subjects alive are still arriving
        self._settled = True
        self._lead(leader(self.members) == self.me)
        mine = {s for s, o in owners(self.known(), self.members).items() if o == self.me}
        lost, gained = self.owned - mine, mine - self.owned
        for subject in list(self._waiting):
            if subject not in gained:
                del self._waiting[subject]
        for subject in sorted(lost):
            self.owned.discard(subject)  # first: no prediction of it is published from now on
            self.counters["moves_out"] += 1
            self.on_lose(subject)
        if lost:  # a joiner waiting for these sees them go, after their subscriptions went
            self._owned_reply = encode_owned(self.group, self.me, self.owned)
        if gained:
            now = self.clock()
            held = self._held_by_others(gained)
            for subject in held:
                if subject not in self._waiting:
                    self._waiting[subject] = now
                    self.counters["claims_waited"] += 1
            forced = {s for s in held if now - self._waiting[s] >= CLAIM_WAIT_S}
            self.counters["claims_forced"] += len(forced)
            for subject in forced:
                log.warning("group %s: %s still serves %s after %.1f s: claimed anyway", self.group,
                            "another member", subject, CLAIM_WAIT_S)
            claim = (gained - held) | forced
            for subject in sorted(claim):
                self._waiting.pop(subject, None)
                self.on_gain(subject)
                self.owned.add(subject)
                self.counters["moves_in"] += 1
        else:
            claim = set()
        if lost or claim:
            self._owned_reply = encode_owned(self.group, self.me, self.owned)
            log.info("group %s: %s owns %d of %d subjects (+%d -%d)", self.group, self.me, len(self.owned),
                     len(self.known()), len(claim), len(lost))

    def _lead(self, leading: bool) -> None:
        if leading and self._discovery is None:
            import zenoh

            heard, events, limit = self._heard, self._events, MAX_DISCOVERED
            counters = self.counters

            def on_hand(sample):
                # the Zenoh thread: one look-up per sample, an event only for a key not heard before
                key = str(sample.key_expr)
                known = key in heard
                if not known and len(heard) >= limit:
                    counters["discovery_refused"] += 1
                    return
                heard[key] = time.monotonic()
                if not known:
                    events.put(("heard", key, True))

            self._discovery = self.session.declare_subscriber(
                keys.hand_selector(self.prefix, self.subjects), zenoh.handlers.Callback(on_hand, indirect=False))
            self.counters["leader_changes"] += 1
            log.info("group %s: %s is the discovery leader", self.group, self.me)
        elif not leading and self._discovery is not None:
            self._discovery.undeclare()
            self._discovery = None
            tokens, self._tokens = self._tokens, {}
            for subject, token in tokens.items():
                token.undeclare()
                self._presence(subject, False)
            self._heard.clear()
            self.counters["leader_changes"] += 1
            log.info("group %s: %s is no longer the discovery leader", self.group, self.me)
