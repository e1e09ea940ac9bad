"""Zenoh key expressions of the intentd wire contract (see PROTOCOL.md, "Keys").

Every key lives under a configurable prefix (default ``intentd``); subjects are a key chunk, so
one daemon can serve many people and several daemons can split them::

    {prefix}/{subject}/hand              hand samples in
    {prefix}/{subject}/gaze              gaze samples in
    {prefix}/{subject}/goals             the subject's goal set in (latest wins)
    {prefix}/{subject}/prediction        predictions out
    {prefix}/{subject}/belief            queryable: the subject's current belief
    {prefix}/{subject}/robot/state       robot bridge state
    {prefix}/{subject}/robot/event       robot bridge events
    {prefix}/goals/{goal_set}            named goal sets in
    {prefix}/@daemon/{daemon_id}/status  status (queryable and periodic put)
    {prefix}/@daemon/{daemon_id}/errors  one error report per rejected input
    {prefix}/@daemon/{daemon_id}/alive   liveliness token

Names (subject, goal set, daemon id) are single key chunks: 1 to ``MAX_NAME_BYTES`` bytes of
UTF-8, none of ``* $ ? # /``, no whitespace or control character, not starting with ``@``.
Zenoh wildcards never match a chunk that starts with ``@``, so ``{prefix}/*/hand`` cannot see
the daemon's own keys. The subject ``goals`` is reserved: ``{prefix}/goals/hand`` is the named
goal set "hand", not subject "goals"'s hand stream, and ``parse_subject`` never returns it.

Builders validate and raise ``InvalidName`` (a ``ValueError``) with a clear message; parsers take
keys that arrived from the network and never raise: they return ``None`` for a key that is not
of the asked kind. This module holds no Zenoh session code and imports no Zenoh.
"""
from __future__ import annotations

import re
import unicodedata
from functools import lru_cache

DEFAULT_PREFIX = "intentd"
MAX_NAME_BYTES = 64  # subject, goal-set and daemon-id chunks, UTF-8 bytes
MAX_PREFIX_BYTES = 128  # the whole prefix, UTF-8 bytes
MAX_PREFIX_CHUNKS = 8
DAEMON_CHUNK = "@daemon"
GOAL_SETS_CHUNK = "goals"
RESERVED_SUBJECTS = frozenset({GOAL_SETS_CHUNK})

# Per-subject keys: kind -> suffix after {prefix}/{subject}/
SUBJECT_KINDS = ("hand", "gaze", "goals", "label", "prediction", "belief", "robot/state", "robot/event")
# Per-daemon keys: kind -> suffix after {prefix}/@daemon/{daemon_id}/
DAEMON_KINDS = ("status", "errors", "alive")

# One key chunk: no key-expression metacharacters, no '/', no whitespace or control characters,
# and no leading '@' (verbatim chunks are invisible to wildcards).
_CHUNK = re.compile(r"[^\s\x00-\x1f\x7f*$?#/@][^\s\x00-\x1f\x7f*$?#/]*")


class InvalidName(ValueError):
    """A prefix, subject, goal-set name or daemon id that cannot be a key chunk."""


def chunk_problem(name: object, what: str = "name") -> str | None:
    """Why ``name`` is not a valid single key chunk, or None when it is."""
    if not isinstance(name, str):
        return f"{what} must be a str, got {type(name).__name__}"
    if not name:
        return f"{what} must not be empty"
    if len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        return f"{what} {name[:20]!r}... is longer than {MAX_NAME_BYTES} bytes"
    if _CHUNK.fullmatch(name) is None:
        if name.startswith("@"):
            return f"{what} {name!r} must not start with '@' (reserved for verbatim chunks)"
        return (
            f"{what} {name!r} contains a forbidden character: one of '* $ ? # /', "
            "whitespace or a control character"
        )
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return f"{what} {name!r} is not valid UTF-8 (lone surrogate)"
    if not name.isascii():
        # look-alikes must not be distinct names: one spelling (NFC), no invisible or bidi
        # format characters (zero-width spaces and joiners, direction overrides, BOM)
        if any(unicodedata.category(c) == "Cf" for c in name):
            return f"{what} {name!r} contains an invisible or bidi control character"
        if unicodedata.normalize("NFC", name) != name:
            return f"{what} {name!r} is not in Unicode normal form C (send {unicodedata.normalize('NFC', name)!r})"
    return None


def is_valid_name(name: object) -> bool:
    """True when ``name`` can be a subject, goal-set name or daemon id."""
    return chunk_problem(name) is None


def _check(name: object, what: str) -> str:
    problem = chunk_problem(name, what)
    if problem is not None:
        raise InvalidName(problem)
    return name  # type: ignore[return-value]


def validate_subject(subject: object) -> str:
    """Return ``subject`` if it is a valid, unreserved subject name; raise ``InvalidName``."""
    _check(subject, "subject")
    if subject in RESERVED_SUBJECTS:
        raise InvalidName(f"subject {subject!r} is reserved (it names the goal-set space)")
    return subject  # type: ignore[return-value]


def validate_goal_set(name: object) -> str:
    """Return ``name`` if it is a valid goal-set name; raise ``InvalidName``."""
    return _check(name, "goal-set name")


def validate_daemon_id(daemon_id: object) -> str:
    """Return ``daemon_id`` if it is a valid daemon id; raise ``InvalidName``."""
    return _check(daemon_id, "daemon id")


def validate_prefix(prefix: str) -> str:
    """Return ``prefix`` if it is 1..MAX_PREFIX_CHUNKS valid chunks joined by '/'.

    Each chunk follows the name rules; the whole prefix is at most ``MAX_PREFIX_BYTES`` bytes.
    """
    if not isinstance(prefix, str):
        raise InvalidName(f"prefix must be a str, got {type(prefix).__name__}")
    return _validate_prefix(prefix)


@lru_cache(maxsize=64)  # parsers validate the caller's prefix on every received key
def _validate_prefix(prefix: str) -> str:
    if len(prefix.encode("utf-8", "surrogatepass")) > MAX_PREFIX_BYTES:
        raise InvalidName(f"prefix is longer than {MAX_PREFIX_BYTES} bytes")
    chunks = prefix.split("/")
    if len(chunks) > MAX_PREFIX_CHUNKS:
        raise InvalidName(f"prefix {prefix!r} has more than {MAX_PREFIX_CHUNKS} chunks")
    for chunk in chunks:
        problem = chunk_problem(chunk, f"prefix chunk of {prefix!r}")
        if problem is not None:
            raise InvalidName(problem)
    return prefix


def _subject_kind(kind: str) -> str:
    if kind not in SUBJECT_KINDS:
        raise ValueError(f"unknown subject key kind {kind!r}; expected one of {SUBJECT_KINDS}")
    return kind


def _daemon_kind(kind: str) -> str:
    if kind not in DAEMON_KINDS:
        raise ValueError(f"unknown daemon key kind {kind!r}; expected one of {DAEMON_KINDS}")
    return kind


# --- builders ---------------------------------------------------------------------------------


def subject_key(prefix: str, subject: str, kind: str) -> str:
    """``{prefix}/{subject}/{kind}`` for a kind of ``SUBJECT_KINDS``."""
    return f"{validate_prefix(prefix)}/{validate_subject(subject)}/{_subject_kind(kind)}"


def hand_key(prefix: str, subject: str) -> str:
    return subject_key(prefix, subject, "hand")


def gaze_key(prefix: str, subject: str) -> str:
    return subject_key(prefix, subject, "gaze")


def goals_key(prefix: str, subject: str) -> str:
    """The goal set of one subject (latest wins)."""
    return subject_key(prefix, subject, "goals")


def label_key(prefix: str, subject: str) -> str:
    """Where the goal of a subject's reach is told (``label`` messages)."""
    return subject_key(prefix, subject, "label")


def prediction_key(prefix: str, subject: str) -> str:
    return subject_key(prefix, subject, "prediction")


def belief_key(prefix: str, subject: str) -> str:
    """Queryable: the current belief of ``subject``."""
    return subject_key(prefix, subject, "belief")


def robot_state_key(prefix: str, subject: str) -> str:
    return subject_key(prefix, subject, "robot/state")


def robot_event_key(prefix: str, subject: str) -> str:
    return subject_key(prefix, subject, "robot/event")


def goal_set_key(prefix: str, goal_set: str) -> str:
    """``{prefix}/goals/{goal_set}``: a named goal set."""
    return f"{validate_prefix(prefix)}/{GOAL_SETS_CHUNK}/{validate_goal_set(goal_set)}"


def daemon_key(prefix: str, daemon_id: str, kind: str) -> str:
    """``{prefix}/@daemon/{daemon_id}/{kind}`` for a kind of ``DAEMON_KINDS``."""
    return f"{validate_prefix(prefix)}/{DAEMON_CHUNK}/{validate_daemon_id(daemon_id)}/{_daemon_kind(kind)}"


def status_key(prefix: str, daemon_id: str) -> str:
    return daemon_key(prefix, daemon_id, "status")


def errors_key(prefix: str, daemon_id: str) -> str:
    return daemon_key(prefix, daemon_id, "errors")


def alive_key(prefix: str, daemon_id: str) -> str:
    """The daemon's liveliness token."""
    return daemon_key(prefix, daemon_id, "alive")


# --- wildcard selectors for subscriptions and queries -----------------------------------------

ALL_SUBJECTS = "*"


def subjects_chunk_problem(chunk: object) -> str | None:
    """Why ``chunk`` cannot name a set of subjects, or None when it can.

    A set of subjects is one key-expression chunk: ``*`` (every subject), a subject name, or a
    name with ``$*`` sub-chunk wildcards (``cell-a-$*``: every subject starting with ``cell-a-``).
    It is in Zenoh's canonical form: no ``$*`` next to another, and ``*`` rather than ``$*``.
    """
    if chunk == ALL_SUBJECTS:
        return None
    if not isinstance(chunk, str) or not chunk:
        return "a set of subjects must be a non-empty string"
    if chunk == "$*":
        return "write '*' for every subject (Zenoh's canonical form of '$*')"
    if "$*$*" in chunk:
        return f"{chunk!r}: '$*$*' is not canonical, write '$*'"
    if chunk.startswith("@"):
        return f"{chunk!r} must not start with '@' (reserved for verbatim chunks)"
    for part in chunk.split("$*"):
        if part and _CHUNK.fullmatch(part) is None and _CHUNK.fullmatch("x" + part) is None:
            return (f"{chunk!r}: outside '$*' it may hold no '* $ ? # /', whitespace or control character "
                    "(one key chunk)")
    if len(chunk.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        return f"{chunk[:20]!r}... is longer than {MAX_NAME_BYTES} bytes"
    return None


def validate_subjects_chunk(chunk: object) -> str:
    """Return ``chunk`` if it can name a set of subjects (``subjects_chunk_problem``); raise ``InvalidName``."""
    problem = subjects_chunk_problem(chunk)
    if problem is not None:
        raise InvalidName(problem)
    return chunk  # type: ignore[return-value]


def subject_selector(prefix: str, kind: str, subjects: str = ALL_SUBJECTS) -> str:
    """``{prefix}/{subjects}/{kind}``: that kind for every subject of the set ``subjects`` (default
    ``*``: all; ``*`` also matches ``{prefix}/goals/{kind}`` when a goal set is named like a kind,
    ``parse_subject`` rejects those)."""
    if subjects != ALL_SUBJECTS:
        validate_subjects_chunk(subjects)
    return f"{validate_prefix(prefix)}/{subjects}/{_subject_kind(kind)}"


def hand_selector(prefix: str, subjects: str = ALL_SUBJECTS) -> str:
    return subject_selector(prefix, "hand", subjects)


def label_selector(prefix: str, subjects: str = ALL_SUBJECTS) -> str:
    return subject_selector(prefix, "label", subjects)


def gaze_selector(prefix: str, subjects: str = ALL_SUBJECTS) -> str:
    return subject_selector(prefix, "gaze", subjects)


def goals_selector(prefix: str, subjects: str = ALL_SUBJECTS) -> str:
    """Every subject's own goal set (of the set ``subjects``)."""
    return subject_selector(prefix, "goals", subjects)


def prediction_selector(prefix: str, subjects: str = ALL_SUBJECTS) -> str:
    return subject_selector(prefix, "prediction", subjects)


def belief_selector(prefix: str, subjects: str = ALL_SUBJECTS) -> str:
    return subject_selector(prefix, "belief", subjects)


def robot_state_selector(prefix: str) -> str:
    return subject_selector(prefix, "robot/state")


def robot_event_selector(prefix: str) -> str:
    return subject_selector(prefix, "robot/event")


def goal_set_selector(prefix: str) -> str:
    """Every named goal set: ``{prefix}/goals/*``."""
    return f"{validate_prefix(prefix)}/{GOAL_SETS_CHUNK}/*"


def daemon_selector(prefix: str, kind: str) -> str:
    """``{prefix}/@daemon/*/{kind}``: that kind for every daemon."""
    return f"{validate_prefix(prefix)}/{DAEMON_CHUNK}/*/{_daemon_kind(kind)}"


def status_selector(prefix: str) -> str:
    return daemon_selector(prefix, "status")


def errors_selector(prefix: str) -> str:
    return daemon_selector(prefix, "errors")


def alive_selector(prefix: str) -> str:
    return daemon_selector(prefix, "alive")


# --- parsers (never raise on network input) -----------------------------------------------------


def _middle(prefix: str, key: object, head: str, tail: str) -> str | None:
    """The single chunk between ``head`` and ``tail`` in ``key``, or None."""
    if not isinstance(key, str) or not key.startswith(head) or not key.endswith(tail):
        return None
    name = key[len(head) : len(key) - len(tail)]
    return name if is_valid_name(name) else None


def parse_subject(prefix: str, key: object, kind: str) -> str | None:
    """The subject of a ``{prefix}/{subject}/{kind}`` key, or None if ``key`` is not one.

    ``prefix`` and ``kind`` are the caller's own (invalid ones raise); ``key`` comes from the
    network and never makes this raise.
    """
    validate_prefix(prefix)
    _subject_kind(kind)
    subject = _middle(prefix, key, prefix + "/", "/" + kind)
    if subject is None or subject in RESERVED_SUBJECTS:
        return None
    return subject


def parse_goal_set(prefix: str, key: object) -> str | None:
    """The name of a ``{prefix}/goals/{goal_set}`` key, or None."""
    validate_prefix(prefix)
    head = f"{prefix}/{GOAL_SETS_CHUNK}/"
    if not isinstance(key, str) or not key.startswith(head):
        return None
    name = key[len(head) :]
    return name if is_valid_name(name) else None


def parse_daemon_id(prefix: str, key: object, kind: str) -> str | None:
    """The daemon id of a ``{prefix}/@daemon/{daemon_id}/{kind}`` key, or None."""
    validate_prefix(prefix)
    _daemon_kind(kind)
    return _middle(prefix, key, f"{prefix}/{DAEMON_CHUNK}/", "/" + kind)
