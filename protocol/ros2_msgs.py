"""Predictions as ROS 2 messages on the wire rmw_zenoh uses: CDR payload, key, attachment, type hash.

A ROS 2 node on rmw_zenoh receives a topic's messages from a Zenoh put on the key expression

    {domain_id}/{topic without its leading /}/{DDS type name}/{type hash}
    e.g. 0/intentd/alice/prediction/intentd_msgs::msg::dds_::Prediction_/RIHS01_<64 hex digits>

with the message serialised as CDR (little-endian XCDR1: the 4-byte encapsulation header
``00 01 00 00``, then every primitive aligned to its size, counted from the end of the header;
strings as a uint32 length including the terminating NUL, then the bytes and the NUL; sequences as
a uint32 count, then the elements) and an attachment of

    int64 LE sequence number | int64 LE source timestamp (ns since the epoch) | 0x10 | 16-byte GID

(rmw_zenoh's design document, "Publishers"; 0x10 is the GID's length as the Zenoh serializer writes
it). The graph (``ros2 topic list``, and ``ros2 topic echo`` finding the type) comes from liveliness
tokens ``@ros2_lv/{domain}/{zid}/{node id}/{entity id}/{NN|MP}/{enclave}/{namespace}/{node}[/{topic}/
{type}/{hash}/{qos}]`` with every ``/`` of a name replaced by ``%`` (design document, "Graph Cache").

The type hash is REP-2016's RIHS01: the SHA-256 of the JSON of the type description (the type's
fields, then every referenced type sorted by name; field types as rosidl's numeric ids, no default
values or comments), written with ``', '`` and ``': '`` separators. The message definitions are the
``.msg`` files shipped in ``protocol/ros2/intentd_msgs`` (a ROS 2 interface package: build it with
colcon so ``ros2 topic echo`` can decode). ``FIELDS`` below is the same definition as data; a test
parses the ``.msg`` files with an independent implementation and compares the fields, the hashes
and the CDR bytes.

Pure functions: no Zenoh, no I/O.
"""
from __future__ import annotations

import hashlib
import json
import re
import struct
from importlib import resources

import numpy as np

__all__ = [
    "PREDICTION_TYPE", "FORECAST_TYPE", "FIELDS", "MSG_DIR", "type_hash", "dds_type_name",
    "topic_name_problem", "topic_key", "attachment", "encode_prediction_cdr", "prediction_from_wire",
    "node_token", "publisher_token", "msgdef_text", "QOS_KEEP_LAST_1",
]

PREDICTION_TYPE = "intentd_msgs/msg/Prediction"
FORECAST_TYPE = "intentd_msgs/msg/Forecast"
MSG_DIR = "ros2/intentd_msgs/msg"  # inside the intentd.protocol package

# rosidl's field type ids (type_description_interfaces/msg/FieldType); an unbounded sequence of a
# type is its id + 144
_TYPE_ID = {"nested": 1, "int32": 6, "uint32": 7, "uint64": 9, "float64": 11, "bool": 15, "string": 17}
_SEQUENCE = 144

# type -> [(field, element type, is_sequence)]; element types are primitives or other types here
FIELDS: dict[str, list[tuple[str, str, bool]]] = {
    "builtin_interfaces/msg/Time": [("sec", "int32", False), ("nanosec", "uint32", False)],
    "std_msgs/msg/Header": [("stamp", "builtin_interfaces/msg/Time", False), ("frame_id", "string", False)],
    "geometry_msgs/msg/Point": [("x", "float64", False), ("y", "float64", False), ("z", "float64", False)],
    FORECAST_TYPE: [("dt", "float64", False), ("goals", "uint32", False), ("steps", "uint32", False),
                    ("mean", "float64", True), ("cov", "float64", True),
                    ("mixture", "geometry_msgs/msg/Point", True)],
    PREDICTION_TYPE: [("header", "std_msgs/msg/Header", False), ("subject", "string", False),
                      ("goal_set", "string", False), ("t", "float64", False), ("seq", "uint64", False),
                      ("ids", "string", True), ("prob", "float64", True), ("map", "string", False),
                      ("entropy", "float64", False), ("state", "string", False), ("proc_us", "float64", False),
                      ("overrun", "bool", False), ("has_forecast", "bool", False),
                      ("forecast", FORECAST_TYPE, False)],
}

# rmw_zenoh's compact QoS in liveliness tokens: reliability:durability:history,depth:deadline:
# lifespan:liveliness,lease; an empty component is rmw_zenoh's default (reliable, volatile,
# keep-last depth 42, infinite times, automatic liveliness). Ours: keep-last depth 1, the latest
# prediction is the one that matters.
QOS_KEEP_LAST_1 = "::,1:,:,:,,"

# ROS 2 names: tokens of [A-Za-z0-9_], not starting with a digit, no "__"
_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


# --- type hash (REP-2016 RIHS01) ----------------------------------------------------------------
def _field_type(element: str, sequence: bool) -> dict:
    nested = element not in _TYPE_ID
    type_id = _TYPE_ID["nested" if nested else element] + (_SEQUENCE if sequence else 0)
    return {"type_id": type_id, "capacity": 0, "string_capacity": 0, "nested_type_name": element if nested else ""}


def _description(type_name: str) -> dict:
    return {"type_name": type_name,
            "fields": [{"name": name, "type": _field_type(element, seq)} for name, element, seq in FIELDS[type_name]]}


def _referenced(type_name: str, seen: set[str] | None = None) -> set[str]:
    seen = set() if seen is None else seen
    for _, element, _ in FIELDS[type_name]:
        if element not in _TYPE_ID and element not in seen:
            seen.add(element)
            _referenced(element, seen)
    return seen


def type_hash(type_name: str) -> str:
    """``RIHS01_`` + the SHA-256 (hex) of the type description of ``type_name`` (REP-2016)."""
    hashable = {"type_description": _description(type_name),
                "referenced_type_descriptions": [_description(t) for t in sorted(_referenced(type_name))]}
    text = json.dumps(hashable, separators=(", ", ": "), ensure_ascii=True, allow_nan=False)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the name rmw_zenoh puts in keys)."""
    package, kind, name = type_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def msgdef_text(type_name: str = PREDICTION_TYPE) -> str:
    """The shipped ``.msg`` of ``type_name`` followed by its intentd_msgs dependencies, in the
    concatenated form MCAP's ``ros2msg`` schemas use (a line of 80 ``=``, then ``MSG: pkg/Name``).
    Dependencies of other packages (std_msgs, geometry_msgs, builtin_interfaces) are written out
    from ``FIELDS``, so a reader needs nothing installed."""
    def text_of(t: str) -> str:
        package, _, name = t.split("/")
        if package == "intentd_msgs":
            return resources.files("intentd.protocol").joinpath(MSG_DIR, f"{name}.msg").read_text(encoding="utf-8")
        return "".join(f"{element.replace('/msg/', '/')}{'[]' if seq else ''} {field}\n"
                       for field, element, seq in FIELDS[t])

    parts = [text_of(type_name)]
    for dep in sorted(_referenced(type_name)):
        package, _, name = dep.split("/")
        parts.append("=" * 80 + f"\nMSG: {package}/{name}\n" + text_of(dep))
    return "\n".join(p.rstrip("\n") for p in parts) + "\n"


# --- names and keys ------------------------------------------------------------------------------
def topic_name_problem(topic: str) -> str | None:
    """Why ``topic`` is not a fully qualified ROS 2 topic name, or None when it is."""
    if not topic.startswith("/") or topic.endswith("/") or len(topic) < 2:
        return f"ROS 2 topic {topic!r} must start with '/' and not end with it"
    for token in topic[1:].split("/"):
        if not _ROS_TOKEN.fullmatch(token) or "__" in token:
            return (f"ROS 2 topic {topic!r}: {token!r} is not a ROS name token "
                    "(letters, digits and '_', not starting with a digit, no '__')")
    return None


def topic_key(domain_id: int, topic: str, type_name: str = PREDICTION_TYPE) -> str:
    """The Zenoh key expression rmw_zenoh publishes ``topic`` on (design document, "Topic and
    Service name mapping to Zenoh key expressions")."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(type_name)}/{type_hash(type_name)}"


def _mangle(name: str) -> str:
    return name.replace("/", "%")


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str) -> str:
    """The liveliness token of a node (entity kind ``NN``; no enclave: ``%``)."""
    return f"@ros2_lv/{int(domain_id)}/{zid}/{node_id}/{node_id}/NN/%/{_mangle(namespace)}/{node}"


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str,
                    topic: str, type_name: str = PREDICTION_TYPE, qos: str = QOS_KEEP_LAST_1) -> str:
    """The liveliness token of a message publisher (entity kind ``MP``)."""
    return (f"@ros2_lv/{int(domain_id)}/{zid}/{node_id}/{entity_id}/MP/%/{_mangle(namespace)}/{node}/"
            f"{_mangle(topic)}/{dds_type_name(type_name)}/{type_hash(type_name)}/{qos}")


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-message attachment: seq (int64 LE), timestamp (int64 LE ns), 16-byte GID."""
    if len(gid) != 16:
        raise ValueError(f"a publisher GID has 16 bytes, got {len(gid)}")
    return struct.pack("<qqB", int(sequence_number), int(source_timestamp_ns), 16) + bytes(gid)


# --- CDR -----------------------------------------------------------------------------------------
_STRUCTS = {code: struct.Struct("<" + code) for code in "iIdQ?"}
_PAD = [b"\x00" * n for n in range(8)]


class _Cdr:
    """Little-endian XCDR1 writer: alignment counted from the end of the encapsulation header."""

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def put(self, code: str, value) -> None:
        packer = _STRUCTS[code]
        buf = self.buf
        buf += _PAD[-(len(buf) - 4) % packer.size]
        buf += packer.pack(value)

    def string(self, text: str) -> None:
        data = text.encode("utf-8")
        self.put("I", len(data) + 1)  # the length counts the terminating NUL
        self.buf += data
        self.buf += b"\x00"

    def float64s(self, values: np.ndarray, per_element: int = 1) -> None:
        """A sequence of float64 (``per_element`` 1) or of structs of ``per_element`` float64s."""
        values = np.ascontiguousarray(values, dtype="<f8").ravel()
        self.put("I", values.size // per_element)
        if values.size:
            self.buf += _PAD[-(len(self.buf) - 4) % 8]
            self.buf += values.tobytes()

    def bytes(self) -> bytes:
        return bytes(self.buf)


def _array(value) -> np.ndarray:
    """A numeric field in either wire form of PROTOCOL.md (nested lists or an array map)."""
    if isinstance(value, dict):
        dtype = {"f8": "<f8", "f4": "<f4"}[value["dtype"]]
        return np.frombuffer(value["data"], dtype).reshape(value["shape"]).astype(float)
    return np.asarray(value, dtype=float)


def prediction_from_wire(message: dict) -> dict:
    """The fields of a decoded prediction payload (``msgpack.unpackb`` of an intentd v1
    ``prediction``) as the ROS 2 message's fields: numeric arrays as float64 numpy arrays."""
    forecast = message.get("forecast")
    out = {k: message[k] for k in ("subject", "goal_set", "t", "seq", "ids", "map", "entropy", "state",
                                   "proc_us", "overrun", "stamp")}
    out["prob"] = np.asarray(message["prob"], dtype=float)
    if forecast is not None:
        mean = _array(forecast["mean"])
        cov = forecast.get("cov")
        out["forecast"] = {"dt": float(forecast["dt"]), "mean": mean, "mixture": _array(forecast["mixture"]),
                           "cov": None if cov is None else _array(cov)}
    else:
        out["forecast"] = None
    return out


def encode_prediction_cdr(fields: dict, frame_id: str) -> bytes:
    """CDR bytes of ``intentd_msgs/msg/Prediction`` from :func:`prediction_from_wire`'s fields.

    ``header.stamp`` is the daemon's ``stamp`` split into whole seconds and nanoseconds.
    """
    w = _Cdr()
    stamp_ns = int(round(float(fields["stamp"]) * 1e9))
    w.put("i", stamp_ns // 1_000_000_000)
    w.put("I", stamp_ns % 1_000_000_000)
    w.string(frame_id)
    w.string(fields["subject"])
    w.string(fields["goal_set"])
    w.put("d", float(fields["t"]))
    w.put("Q", int(fields["seq"]))
    w.put("I", len(fields["ids"]))
    for goal in fields["ids"]:
        w.string(goal)
    w.float64s(fields["prob"])
    w.string(fields["map"])
    w.put("d", float(fields["entropy"]))
    w.string(fields["state"])
    w.put("d", float(fields["proc_us"]))
    w.put("?", bool(fields["overrun"]))
    forecast = fields["forecast"]
    w.put("?", forecast is not None)
    if forecast is None:  # an empty Forecast: dt 0, no goals, no steps, empty sequences
        w.put("d", 0.0)
        w.put("I", 0)
        w.put("I", 0)
        for _ in range(3):
            w.put("I", 0)
        return w.bytes()
    mean = forecast["mean"]
    w.put("d", forecast["dt"])
    w.put("I", mean.shape[0])
    w.put("I", mean.shape[1])
    w.float64s(mean)
    w.float64s(np.empty(0) if forecast["cov"] is None else forecast["cov"])
    w.float64s(forecast["mixture"], per_element=3)  # Point[]: S structs of x, y, z
    return w.bytes()
