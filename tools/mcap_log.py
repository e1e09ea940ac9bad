"""MCAP recordings of intentd sessions: the file layout, a crash-tolerant writer and a reader.

Layout (what ``intentd record`` and ``intentd demo --record`` write):

- header: profile ``""`` (no ROS-only profile: the file mixes encodings), library ``intentd ...``;
- one metadata record ``intentd``: ``protocol_version`` (``"1"``), ``prefix`` (the recorded key
  prefix), ``recorder`` and ``started`` (ISO 8601, UTC);
- one schema per message kind, named ``intentd.v1.<kind>`` (``hand``, ``gaze``, ``goals``,
  ``prediction``, ``status``, ``error``, ``robot-state``, ``robot-event``), encoding ``jsonschema``:
  a JSON Schema whose title names the kind and the protocol version and whose description points to
  PROTOCOL.md; the payloads are msgpack maps of that shape;
- one channel per Zenoh key (the topic is the key, e.g. ``intentd/alice/hand``), message encoding
  ``msgpack``, metadata ``kind`` and ``protocol_version``;
- one message per Zenoh sample: the payload bytes exactly as they arrived, ``log_time`` and
  ``publish_time`` the receive time (ns since the epoch), ``sequence`` a per-channel counter;
- with ``ros2=True`` also, per subject, a channel ``/{namespace}/{subject}/prediction`` of
  ``intentd_msgs/msg/Prediction`` (schema encoding ``ros2msg``, message encoding ``cdr``, the same
  bytes the daemon's ``[ros2]`` output puts), for ROS tooling that reads MCAP.

Crash safety: messages go into zstd-compressed chunks of at most ``chunk_size`` bytes, and the writer
closes the open chunk at least every ``flush_s`` seconds (``Writer.flush``), so a killed recorder
loses at most that much; :meth:`SessionWriter.close` writes the summary (indexes, statistics). A
file without its summary is still read by :func:`read_recording`, which stops at the first
incomplete record and says so (``Recording.truncated``).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import msgpack
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from intentd.protocol import keys
from intentd.protocol import ros2_msgs

__all__ = ["SessionWriter", "Recording", "RecordedMessage", "read_recording", "key_kind", "INPUT_KINDS",
           "PROTOCOL_VERSION", "MESSAGE_ENCODING"]

PROTOCOL_VERSION = "1"
MESSAGE_ENCODING = "msgpack"
METADATA_NAME = "intentd"
CHUNK_SIZE = 256 * 1024
FLUSH_S = 0.5
# the kinds a replay republishes: what a session's trackers and scene manager sent the daemon
INPUT_KINDS = ("hand", "gaze", "goals", "goal_set", "label")
# channel kind -> (schema kind, PROTOCOL.md section)
_SCHEMAS = {
    "hand": ("hand", "4.1"), "gaze": ("gaze", "4.2"), "goals": ("goals", "4.3"), "goal_set": ("goals", "4.3"),
    "prediction": ("prediction", "4.4"), "status": ("status", "4.6"), "errors": ("error", "4.7"),
    "robot/state": ("robot-state", "4.8"), "robot/event": ("robot-event", "4.9"), "label": ("label", "4.10"),
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("intentd")
    except PackageNotFoundError:  # running from a source tree
        return "unknown"


def _mcap_version() -> str:
    import mcap

    return getattr(mcap, "__version__", "?")


def key_kind(prefix: str, key: str) -> tuple[str, str | None]:
    """``(kind, subject or None)`` of a key under ``prefix``: a subject kind of PROTOCOL.md
    section 2 (``hand``, ``robot/state``, ...), ``goal_set``, ``status``, ``errors``, or
    ``other`` for a key of no known shape."""
    for kind in keys.SUBJECT_KINDS:
        subject = keys.parse_subject(prefix, key, kind)
        if subject is not None:
            return kind, subject
    if keys.parse_goal_set(prefix, key) is not None:
        return "goal_set", None
    for kind in ("status", "errors"):
        if keys.parse_daemon_id(prefix, key, kind) is not None:
            return kind, None
    return "other", None


def _json_schema(kind: str, section: str) -> bytes:
    return json.dumps({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"intentd protocol v{PROTOCOL_VERSION} {kind}",
        "description": (f"An intentd wire-protocol version {PROTOCOL_VERSION} '{kind}' message "
                        f"(PROTOCOL.md section {section}), encoded as a msgpack map."),
        "type": "object",
        "properties": {"v": {"const": int(PROTOCOL_VERSION)}, "kind": {"const": kind},
                       "t": {"type": "number"}, "seq": {"type": "integer", "minimum": 0}},
        "required": ["v", "kind", "t", "seq"],
    }, indent=1).encode()


class SessionWriter:
    """Writes one session's Zenoh samples into an MCAP file (see the module docstring).

    ``add(key, payload, log_time_ns)`` from one thread; ``close()`` finishes the file (idempotent).
    """

    def __init__(self, path: str | Path, prefix: str, *, recorder: str = "intentd record", ros2: bool = False,
                 ros2_namespace: str = "/intentd", frame_id: str = "workspace", chunk_size: int = CHUNK_SIZE,
                 flush_s: float = FLUSH_S):
        self.path = Path(path)
        self.prefix = keys.validate_prefix(prefix)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"intentd {_version()}; mcap {_mcap_version()}")
        self._writer.add_metadata(METADATA_NAME, {
            "protocol_version": PROTOCOL_VERSION, "prefix": prefix, "recorder": recorder,
            "started": datetime.now(timezone.utc).isoformat(timespec="milliseconds")})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.ros2 = ros2
        self.ros2_namespace = ros2_namespace.rstrip("/")
        self.frame_id = frame_id
        self.messages = 0
        self.bytes = 0
        self.ros2_messages = 0
        self.ros2_skipped = 0
        self.flush_s = flush_s
        self._closed = False
        self.flush()  # header and metadata on disk at once: even an immediate crash leaves a readable file

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name=name, encoding=encoding, data=data)
        return self._schemas[name]

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            kind, _ = key_kind(self.prefix, key)
            schema = _SCHEMAS.get(kind)
            schema_id = 0 if schema is None else self._schema(
                f"intentd.v{PROTOCOL_VERSION}.{schema[0]}", "jsonschema", _json_schema(*schema))
            channel = self._channels[key] = self._writer.register_channel(
                topic=key, message_encoding=MESSAGE_ENCODING, schema_id=schema_id,
                metadata={"kind": kind, "protocol_version": PROTOCOL_VERSION})
        return channel

    def _put(self, channel: int, data: bytes, log_time_ns: int) -> None:
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self._writer.add_message(channel_id=channel, log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns, sequence=sequence % 2**32)

    def add(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one sample that arrived on ``key`` (at ``log_time_ns``, default now)."""
        if self._closed:
            raise ValueError(f"{self.path} is closed")
        log_time_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        self._put(self._channel(key), payload, log_time_ns)
        self.messages += 1
        self.bytes += len(payload)
        if self.ros2:
            self._add_ros2(key, payload, log_time_ns)
        if time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def _add_ros2(self, key: str, payload: bytes, log_time_ns: int) -> None:
        kind, subject = key_kind(self.prefix, key)
        if kind != "prediction":
            return
        topic = f"{self.ros2_namespace}/{subject}/prediction"
        channel = self._channels.get(topic)
        if channel is None:
            if ros2_msgs.topic_name_problem(topic) is not None:
                self.ros2_skipped += 1
                return
            schema = self._schema(ros2_msgs.PREDICTION_TYPE, "ros2msg", ros2_msgs.msgdef_text().encode())
            channel = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=schema,
                metadata={"offered_qos_profiles": "", "type_hash": ros2_msgs.type_hash(ros2_msgs.PREDICTION_TYPE)})
        try:
            data = ros2_msgs.encode_prediction_cdr(ros2_msgs.prediction_from_wire(msgpack.unpackb(payload)),
                                                   self.frame_id)
        except (ValueError, KeyError, TypeError, msgpack.UnpackException):
            self.ros2_skipped += 1  # not a valid prediction: kept in its msgpack channel only
            return
        self._put(channel, data, log_time_ns)
        self.ros2_messages += 1

    def flush(self) -> None:
        """Close the open chunk and push everything to the file (what a crash would keep)."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    @property
    def channels(self) -> int:
        return len(self._channels)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class RecordedMessage:
    log_time_ns: int
    key: str
    kind: str  # key_kind of the key under the recorded prefix ("other" for ROS 2 channels)
    subject: str | None
    encoding: str  # "msgpack" or "cdr"
    data: bytes


@dataclass
class Recording:
    """What :func:`read_recording` found: the messages in file order and the file's metadata."""

    path: Path
    prefix: str
    protocol_version: str
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    truncated: str | None = None  # why reading stopped early (a crash mid-write), else None
    complete: bool = False  # the summary and the closing magic were read

    def of(self, *kinds: str, encoding: str = MESSAGE_ENCODING) -> list[RecordedMessage]:
        return [m for m in self.messages if m.kind in kinds and m.encoding == encoding]

    def decoded(self, kind: str) -> list[tuple[RecordedMessage, dict]]:
        """The messages of one kind with their msgpack maps (undecodable ones skipped)."""
        out = []
        for m in self.of(kind):
            try:
                value = msgpack.unpackb(m.data)
            except (ValueError, msgpack.UnpackException):
                continue
            if isinstance(value, dict):
                out.append((m, value))
        return out


def read_recording(path: str | Path) -> Recording:
    """Every message of an intentd MCAP file, in file order, tolerating a missing summary and a
    truncated tail (``Recording.truncated`` then says where reading stopped)."""
    path = Path(path)
    channels: dict[int, Channel] = {}
    pending: list[Message] = []
    meta: dict = {}
    truncated = None
    complete = False
    with open(path, "rb") as stream:
        reader = StreamReader(stream, skip_magic=False, emit_chunks=False)
        try:
            for record in reader.records:
                if isinstance(record, Metadata) and record.name == METADATA_NAME:
                    meta = dict(record.metadata)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    pending.append(record)
                elif isinstance(record, Schema):
                    pass
            complete = True
        except (McapError, ValueError, EOFError, OSError) as exc:  # a crash: the tail is incomplete
            truncated = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if not meta and not channels:
        raise ValueError(f"{path}: not an intentd MCAP recording ({truncated or 'no intentd metadata'})")
    prefix = meta.get("prefix", keys.DEFAULT_PREFIX)
    out = Recording(path=path, prefix=prefix, protocol_version=meta.get("protocol_version", "?"),
                    metadata=meta, truncated=truncated, complete=complete)
    for m in pending:
        ch = channels.get(m.channel_id)
        if ch is None:
            continue
        kind, subject = key_kind(prefix, ch.topic) if ch.message_encoding == MESSAGE_ENCODING else ("other", None)
        out.messages.append(RecordedMessage(m.log_time, ch.topic, kind, subject, ch.message_encoding, m.data))
    return out
