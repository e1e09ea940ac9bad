"""The msgpack messages of the intentd wire contract (normative text: PROTOCOL.md).

Every payload is one msgpack map with string keys, published with encoding
``application/msgpack``. Every message carries ``v`` (schema version, 1), ``kind``, ``t`` (sample
time, float seconds on the sender's clock) and ``seq`` (the sender's uint64 sequence number).

Python side: one frozen dataclass per message, validated and normalised on construction, so a
message object is always encodable and a decoded one always satisfies the contract. Small
vectors are tuples of floats (``Vec3``); the probability vectors and forecast arrays of
``Prediction`` / ``Belief`` are read-only float64 numpy arrays, taken without copying when the
caller already holds float64 (so do not mutate them afterwards), and decoded from the array map
form as zero-copy views of the payload.

Encoding is deterministic: keys in the documented order (``v, kind, t, seq``, then the fields in
dataclass order), optional fields omitted when ``None``, floats always float64, integers in their
shortest msgpack form. ``Forecast`` arrays are written in the array map form
``{"dtype": "f8" | "f4", "shape": [...], "data": <bin, little-endian, C order>}``; every other
array is written as nested lists. Decoders accept either form for every numeric array field.

Decoding never raises: ``decode_X(data)`` returns the message or a ``DecodeError(reason, field,
message)`` with a stable ``reason`` code from ``REASONS``. Unknown keys are ignored (forward
compatibility); ``nil`` is the same as an absent key; a message of another ``v`` is refused.
"""
from __future__ import annotations

import dataclasses
import math
import re
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar, Mapping, Sequence, Union

import msgpack
import numpy as np

from intentd.protocol import keys as _keys

__all__ = [
    "SCHEMA_VERSION",
    "ENCODING",
    "MAX_BYTES",
    "REASONS",
    "DecodeError",
    "MessageError",
    "tracked_point",
    "tracked_points",
    "entropy_nats",
    "HandSample",
    "GazeSample",
    "GoalSetMsg",
    "Forecast",
    "Prediction",
    "PredictionTemplate",
    "Belief",
    "Status",
    "ErrorReport",
    "RobotState",
    "RobotEvent",
    "Label",
    "Message",
    "MESSAGE_TYPES",
    "DECODERS",
    "decode_any",
    "encode",
    "to_dict",
    "from_dict",
    "encode_hand",
    "decode_hand",
    "encode_gaze",
    "decode_gaze",
    "encode_goal_set",
    "decode_goal_set",
    "encode_prediction",
    "encode_prediction_fast",
    "decode_prediction",
    "encode_belief",
    "decode_belief",
    "encode_status",
    "decode_status",
    "encode_error",
    "decode_error",
    "encode_robot_state",
    "decode_robot_state",
    "encode_robot_event",
    "decode_robot_event",
    "encode_label",
    "decode_label",
]

SCHEMA_VERSION = 1
ENCODING = "application/msgpack"

# Bounds of the contract (PROTOCOL.md, "Limits").
MAX_ABS_POSITION_M = 100.0  # every position component, metres
MAX_ABS_DIRECTION = 1e6  # components of an unnormalised gaze direction
MIN_DIRECTION_NORM = 1e-9  # a shorter gaze direction has no direction
MAX_TIME_S = 1e11  # t, stamp and event times: [0, 1e11] s on the sender's clock
MAX_SEQ = 2**64 - 1
MAX_GOALS = 1000
MAX_FORECAST_STEPS = 1000
MAX_FORECAST_DT_S = 10.0
MAX_ABS_COVARIANCE_M2 = 1e4
MAX_JOINTS = 64
MAX_ABS_JOINT = 100.0  # radians or metres
MAX_ID_BYTES = 64  # goal ids, frame and phase names, reason codes, map keys
MAX_TEXT_BYTES = 1024  # free text: error detail, key, model info values
MAX_SUBJECTS = 10_000
MAX_MAP_ENTRIES = 64  # Status.errors and Status.model
MAX_PROC_US = 1e9
PROB_SUM_TOL = 1e-6  # |sum(prob) - 1|
ENTROPY_TOL = 1e-6  # |entropy - H(prob)|, nats
LOG_PROB_TOL = 1e-6  # |exp(log_prob) - prob|
N_LANDMARKS = 21
# MediaPipe hand landmarks averaged into the tracked point: the wrist and the index, middle,
# ring and little finger MCP joints. A protocol convention (not a seed equation): the palm
# centre they span barely moves when the fingers close around an object.
TRACKED_LANDMARKS = (0, 5, 9, 13, 17)

_KIB = 1024
MAX_BYTES: dict[str, int] = {
    "hand": 64 * _KIB,
    "gaze": 64 * _KIB,
    "goals": 1024 * _KIB,
    "prediction": 16 * 1024 * _KIB,
    "belief": 16 * 1024 * _KIB,
    "status": 1024 * _KIB,
    "error": 64 * _KIB,
    "robot-state": 64 * _KIB,
    "robot-event": 64 * _KIB,
    "label": 64 * _KIB,
}

REASONS: dict[str, str] = {
    "malformed-msgpack": "the payload is not exactly one well-formed msgpack object",
    "too-large": "the payload exceeds MAX_BYTES for its kind",
    "unknown-version": "'v' is not a schema version this decoder knows",
    "wrong-kind": "'kind' names another message than the one expected",
    "unknown-kind": "'kind' names no message of this schema version",
    "missing-field": "a required field is absent (or nil)",
    "bad-type": "a value has the wrong msgpack type (a bool is not a number, a float not a seq)",
    "bad-shape": "an array has the wrong nesting or length, or an array map's data and shape disagree",
    "not-finite": "a number is NaN or infinite",
    "out-of-range": "a number or a count lies outside its documented range",
    "bad-value": "a value breaks a rule: unknown enum value, invalid name, duplicate id, "
    "probabilities that do not sum to one, inconsistent fields",
    "internal-error": "a decoder bug: reported, never raised; should never happen",
}

HAND_REACH = ("start", "end")
PREDICTION_STATES = ("idle", "reaching")
ROBOT_EVENTS = ("plan", "replan", "takeover", "deliver", "miss")
ARRAY_DTYPES = {"f8": np.dtype("<f8"), "f4": np.dtype("<f4")}

Vec3 = tuple[float, float, float]

_EPS = float(np.finfo(np.float64).eps)
_IDENT = re.compile(r"[^\x00-\x1f\x7f]+")
_REASON_CODE = re.compile(r"[a-z0-9][a-z0-9-]*")


# --- errors ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecodeError:
    """Why a payload was refused: a stable ``reason`` code, the offending ``field`` (dotted path,
    None for the whole payload) and a human ``message``. Returned, never raised."""

    reason: str
    field: str | None = None
    message: str = ""

    def __str__(self) -> str:
        where = f" in {self.field!r}" if self.field else ""
        return f"{self.reason}{where}: {self.message}"


class MessageError(ValueError):
    """Raised by constructors and encoders for a value the contract forbids."""

    def __init__(self, reason: str, field: str | None, message: str):
        assert reason in REASONS, reason
        super().__init__(f"{reason}" + (f" in {field!r}" if field else "") + f": {message}")
        self.reason = reason
        self.field = field
        self.detail = message

    def to_decode_error(self) -> DecodeError:
        return DecodeError(self.reason, self.field, self.detail)


# --- value validators: raw value in, normalised value out, MessageError otherwise -----------------


def _is_number(value: object) -> bool:
    return (type(value) is float or type(value) is int) or (
        isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    )


def _type_name(value: object) -> str:
    return "bool" if isinstance(value, (bool, np.bool_)) else type(value).__name__


def _real(value: object, field: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if not _is_number(value):
        raise MessageError("bad-type", field, f"expected a number, got {_type_name(value)}")
    try:
        x = float(value)
    except OverflowError:  # a Python int beyond float64 (msgpack cannot carry one)
        raise MessageError("out-of-range", field, "too large for a float64") from None
    if not math.isfinite(x):
        raise MessageError("not-finite", field, f"{x} is not finite")
    if not lo <= x <= hi:
        raise MessageError("out-of-range", field, f"{x} is outside [{lo}, {hi}]")
    return x


def _time(value: object, field: str) -> float:
    return _real(value, field, 0.0, MAX_TIME_S)


def _uint(value: object, field: str, lo: int = 0, hi: int = MAX_SEQ) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise MessageError("bad-type", field, f"expected an integer, got {_type_name(value)}")
    n = int(value)
    if not lo <= n <= hi:
        raise MessageError("out-of-range", field, f"{n} is outside [{lo}, {hi}]")
    return n


def _bool(value: object, field: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise MessageError("bad-type", field, f"expected a bool, got {_type_name(value)}")
    return bool(value)


def _text(value: object, field: str, max_bytes: int = MAX_TEXT_BYTES) -> str:
    if not isinstance(value, str):
        raise MessageError("bad-type", field, f"expected a string, got {_type_name(value)}")
    try:
        size = len(value.encode("utf-8"))
    except UnicodeEncodeError:
        raise MessageError("bad-value", field, "not valid UTF-8") from None
    if size > max_bytes:
        raise MessageError("out-of-range", field, f"longer than {max_bytes} bytes")
    return value


def _ident(value: object, field: str) -> str:
    """A short identifier: 1..MAX_ID_BYTES bytes, no control characters."""
    text = _text(value, field, MAX_ID_BYTES)
    if _IDENT.fullmatch(text) is None:
        raise MessageError("bad-value", field, f"{text!r} is empty or holds a control character")
    return text


def _choice(value: object, field: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str):
        raise MessageError("bad-type", field, f"expected a string, got {_type_name(value)}")
    if value not in choices:
        raise MessageError("bad-value", field, f"{value!r} is not one of {list(choices)}")
    return value


def _key_name(value: object, field: str, validate) -> str:
    if not isinstance(value, str):
        raise MessageError("bad-type", field, f"expected a string, got {_type_name(value)}")
    try:
        return validate(value)
    except _keys.InvalidName as error:
        raise MessageError("bad-value", field, str(error)) from None


def _reason_code(value: object, field: str) -> str:
    code = _text(value, field, MAX_ID_BYTES)
    if _REASON_CODE.fullmatch(code) is None:
        raise MessageError("bad-value", field, f"{code!r} is not a reason code ([a-z0-9-]+)")
    return code


def _vec3(value: object, field: str, bound: float = MAX_ABS_POSITION_M) -> Vec3:
    """Three finite numbers with |component| <= bound, from a list, tuple, array or array map."""
    if type(value) is list or type(value) is tuple:  # the common wire case, kept fast
        if len(value) != 3:
            raise MessageError("bad-shape", field, f"expected 3 numbers, got {len(value)} items")
        for item in value:
            if isinstance(item, (list, tuple, dict)):
                raise MessageError("bad-shape", field, "too deeply nested: expected 3 numbers")
        x, y, z = value
        return (_real(x, field, -bound, bound), _real(y, field, -bound, bound), _real(z, field, -bound, bound))
    array = _array(value, field, (3,), bound)
    return (float(array[0]), float(array[1]), float(array[2]))


def _nested_numbers(value: object, field: str, depth: int) -> tuple[list, tuple[int, ...]]:
    """Flatten nested lists of numbers ``depth`` levels deep; return (flat list, shape).

    Bools, strings and other types are refused (numpy would silently turn True into 1.0 and
    "1.5" into 1.5); ragged nesting is refused.
    """
    if depth == 0:
        if not _is_number(value):
            if isinstance(value, (list, tuple, dict)):
                raise MessageError("bad-shape", field, "too deeply nested: expected a number")
            raise MessageError("bad-type", field, f"expected a number, got {_type_name(value)}")
        return [value], ()
    if not isinstance(value, (list, tuple)) or isinstance(value, msgpack.ExtType):
        if _is_number(value):
            raise MessageError("bad-shape", field, f"expected {depth} more level(s) of nesting, got a number")
        raise MessageError("bad-type", field, f"expected an array, got {_type_name(value)}")
    flat: list = []
    inner: tuple[int, ...] | None = None
    for item in value:
        if depth == 1:
            if not _is_number(item):
                if isinstance(item, (list, tuple, dict)):
                    raise MessageError("bad-shape", field, "too deeply nested: expected numbers")
                raise MessageError("bad-type", field, f"expected a number, got {_type_name(item)}")
            flat.append(item)
            continue
        sub, shape = _nested_numbers(item, field, depth - 1)
        if inner is None:
            inner = shape
        elif shape != inner:
            raise MessageError("bad-shape", field, "ragged nesting: rows of different lengths")
        flat.extend(sub)
    if depth == 1:
        return flat, (len(value),)
    return flat, (len(value),) + (inner if inner is not None else (0,) * (depth - 1))


def _from_array_map(value: Mapping, field: str, ndim: int) -> np.ndarray:
    """Decode ``{"dtype", "shape", "data"}`` (little-endian, C order) without copying f8 data."""
    for part in ("dtype", "shape", "data"):
        if value.get(part) is None:
            raise MessageError("missing-field", f"{field}.{part}", "array map needs dtype, shape and data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype, str):
        raise MessageError("bad-type", f"{field}.dtype", f"expected a string, got {_type_name(dtype)}")
    if dtype not in ARRAY_DTYPES:
        raise MessageError("bad-value", f"{field}.dtype", f"{dtype!r} is not one of {list(ARRAY_DTYPES)}")
    if not isinstance(shape, (list, tuple)) or isinstance(shape, msgpack.ExtType):
        raise MessageError("bad-type", f"{field}.shape", f"expected an array, got {_type_name(shape)}")
    dims = [_uint(d, f"{field}.shape", 0, 2**32) for d in shape]
    if len(dims) != ndim:
        raise MessageError("bad-shape", field, f"expected {ndim} dimensions, got {len(dims)}")
    if not isinstance(data, (bytes, bytearray)):
        raise MessageError("bad-type", f"{field}.data", f"expected bin, got {_type_name(data)}")
    item = ARRAY_DTYPES[dtype]
    if math.prod(dims) * item.itemsize != len(data):
        raise MessageError(
            "bad-shape", field, f"{len(data)} bytes of data do not hold shape {dims} of {dtype}"
        )
    array = np.frombuffer(data, dtype=item).reshape(dims)
    return array.astype(np.float64) if dtype == "f4" else array


def _array(
    value: object, field: str, shape: tuple[int | None, ...], bound: float = math.inf, lower: float | None = None
) -> np.ndarray:
    """A read-only float64 array of ``shape`` (None = any length >= 1), finite, within
    [lower, bound] (``lower`` defaults to -bound).

    Accepts a numpy array (float64 is not copied), nested lists or tuples, or an array map.
    """
    ndim = len(shape)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise MessageError("bad-type", field, f"expected a numeric array, got dtype {value.dtype}")
        array = np.asarray(value, dtype=np.float64)
    elif isinstance(value, dict):
        array = _from_array_map(value, field, ndim)
    else:
        flat, got = _nested_numbers(value, field, ndim)
        array = np.array(flat, dtype=np.float64).reshape(got)
    if array.ndim != ndim:
        raise MessageError("bad-shape", field, f"expected {ndim} dimensions, got {array.ndim}")
    for axis, (want, got) in enumerate(zip(shape, array.shape)):
        if (want is None and got < 1) or (want is not None and got != want):
            raise MessageError(
                "bad-shape", field, f"expected shape {_shape_text(shape)}, got {list(array.shape)} (axis {axis})"
            )
    if array.size:
        # two reductions cover NaN (propagates), infinities and the bound
        lo, hi = float(array.min()), float(array.max())
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise MessageError("not-finite", field, "holds NaN or infinity")
        low = -bound if lower is None else lower
        if lo < low or hi > bound:
            raise MessageError("out-of-range", field, f"a component lies outside [{low}, {bound}]")
    if array.flags.writeable:
        array = array.view()
        array.flags.writeable = False
    return array


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "[" + ", ".join("n" if s is None else str(s) for s in shape) + "]"


def _points(value: object, field: str, count: int | None = None) -> tuple[Vec3, ...]:
    """(N, 3) positions as a tuple of Vec3, each component within MAX_ABS_POSITION_M."""
    array = _array(value, field, (count, 3), MAX_ABS_POSITION_M)
    return tuple(tuple(row) for row in array.tolist())  # type: ignore[misc]


def _ids(value: object, field: str) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)) or isinstance(value, msgpack.ExtType):
        raise MessageError("bad-type", field, f"expected an array of strings, got {_type_name(value)}")
    if all(type(item) is str for item in value):
        return _ids_of_strings(tuple(value), field)  # a daemon sends the same ids every sample
    return _check_ids(value, field)


@lru_cache(maxsize=256)
def _ids_of_strings(value: tuple[str, ...], field: str) -> tuple[str, ...]:
    return _check_ids(value, field)


def _check_ids(value: Sequence, field: str) -> tuple[str, ...]:
    if not 1 <= len(value) <= MAX_GOALS:
        raise MessageError("out-of-range", field, f"{len(value)} ids; expected 1..{MAX_GOALS}")
    ids = tuple(_ident(item, field) for item in value)
    if len(set(ids)) != len(ids):
        raise MessageError("bad-value", field, "goal ids are not unique")
    return ids


def _set(message: object, name: str, value: object) -> None:
    object.__setattr__(message, name, value)  # normalising a frozen dataclass in __post_init__


# --- pure functions -------------------------------------------------------------------------------


def tracked_point(landmarks: Sequence[Sequence[float]] | np.ndarray) -> Vec3:
    """The tracked hand point of 21 MediaPipe landmarks: the centroid of landmarks
    ``TRACKED_LANDMARKS`` (wrist and the four finger MCPs), ``(1/5) * sum_k L_k``."""
    if isinstance(landmarks, np.ndarray):
        point = landmarks[list(TRACKED_LANDMARKS)].mean(axis=0)
        return (float(point[0]), float(point[1]), float(point[2]))
    chosen = [landmarks[k] for k in TRACKED_LANDMARKS]
    n = len(chosen)
    return (
        sum(p[0] for p in chosen) / n,
        sum(p[1] for p in chosen) / n,
        sum(p[2] for p in chosen) / n,
    )


def tracked_points(landmarks: np.ndarray) -> np.ndarray:
    """Vectorised ``tracked_point``: (..., 21, 3) landmarks -> (..., 3) points."""
    landmarks = np.asarray(landmarks, dtype=np.float64)
    if landmarks.shape[-2:] != (N_LANDMARKS, 3):
        raise ValueError(f"expected (..., {N_LANDMARKS}, 3) landmarks, got {landmarks.shape}")
    return landmarks[..., list(TRACKED_LANDMARKS), :].mean(axis=-2)


def entropy_nats(prob: np.ndarray) -> float:
    """Shannon entropy ``H(p) = -sum_g p_g log p_g`` in nats, with ``0 log 0 = 0``."""
    prob = np.asarray(prob, dtype=np.float64)
    positive = prob[prob > 0]
    return float(-(positive * np.log(positive)).sum())


# --- messages -------------------------------------------------------------------------------------


class _Message:
    """Shared machinery: wire conversion, dict conversion, decoding."""

    KIND: ClassVar[str]
    ARRAY_MAP_FIELDS: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def _from_wire(cls, obj: Mapping[str, Any]):
        """Build from a decoded map: nil equals absent, unknown keys are ignored."""
        kwargs = {}
        for name, required in _field_spec(cls):
            value = obj.get(name)
            if value is not None:
                kwargs[name] = value
            elif required:
                raise MessageError("missing-field", name, "required")
        return cls(**kwargs)

    def _to_wire(self, dtype: str = "f8") -> dict:
        wire: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": self.KIND} if self.KIND else {}
        for name, _ in _field_spec(type(self)):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, np.ndarray):
                value = _array_map(value, dtype) if name in self.ARRAY_MAP_FIELDS else value.tolist()
            elif isinstance(value, _Message):
                value = value._to_wire(dtype)
            wire[name] = value
        return wire

    def to_dict(self) -> dict:
        """JSON-compatible form: the wire map with arrays as nested lists (as in the vectors)."""
        return _plain(self._to_wire_plain())

    def _to_wire_plain(self) -> dict:
        wire: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": self.KIND} if self.KIND else {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if value is not None:
                wire[f.name] = value._to_wire_plain() if isinstance(value, _Message) else value
        return wire


@lru_cache(maxsize=None)
def _field_spec(cls: type) -> tuple[tuple[str, bool], ...]:
    """(field name, required) of a message class, in wire order."""
    return tuple(
        (f.name, f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        for f in dataclasses.fields(cls)
    )


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _array_map(array: np.ndarray, dtype: str = "f8") -> dict:
    """The array map form of ``array``: little-endian, C order."""
    return {
        "dtype": dtype,
        "shape": list(array.shape),
        "data": np.ascontiguousarray(array, dtype=ARRAY_DTYPES[dtype]).tobytes(),
    }


def _array_eq(self, other) -> bool:
    if type(self) is not type(other):
        return NotImplemented
    return self.to_dict() == other.to_dict()


@dataclass(frozen=True, kw_only=True)
class HandSample(_Message):
    """One hand observation: a tracked point ``p`` (metres) or 21 MediaPipe ``landmarks``.

    When both are sent, ``p`` is the tracked point and the landmarks are detail. ``reach`` marks
    the onset (``"start"``: the belief restarts here) or the ``"end"`` of a reach.
    """

    KIND: ClassVar[str] = "hand"
    t: float
    seq: int
    p: Vec3 | None = None
    landmarks: tuple[Vec3, ...] | None = None
    conf: float | None = None
    frame: str | None = None
    reach: str | None = None

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        if self.p is None and self.landmarks is None:
            raise MessageError("missing-field", "p", "a hand sample needs 'p' or 'landmarks'")
        if self.p is not None:
            _set(self, "p", _vec3(self.p, "p"))
        if self.landmarks is not None:
            _set(self, "landmarks", _points(self.landmarks, "landmarks", N_LANDMARKS))
        if self.conf is not None:
            _set(self, "conf", _real(self.conf, "conf", 0.0, 1.0))
        if self.frame is not None:
            _set(self, "frame", _ident(self.frame, "frame"))
        if self.reach is not None:
            _set(self, "reach", _choice(self.reach, "reach", HAND_REACH))

    @property
    def point(self) -> Vec3:
        """The tracked point, whichever form was sent: ``p``, else ``tracked_point(landmarks)``."""
        return self.p if self.p is not None else tracked_point(self.landmarks)  # type: ignore[arg-type]


@dataclass(frozen=True, kw_only=True)
class GazeSample(_Message):
    """One gaze observation: a 3D gaze point ``p`` and/or a ray ``origin`` + unit ``dir``.

    ``valid`` false marks a blink or a lost track: coordinates may then be absent and any that are
    sent are dropped unchecked. ``dir`` is normalised on construction; a zero one is refused.
    """

    KIND: ClassVar[str] = "gaze"
    t: float
    seq: int
    valid: bool
    p: Vec3 | None = None
    origin: Vec3 | None = None
    dir: Vec3 | None = None

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "valid", _bool(self.valid, "valid"))
        if not self.valid:
            for name in ("p", "origin", "dir"):
                _set(self, name, None)
            return
        if self.p is not None:
            _set(self, "p", _vec3(self.p, "p"))
        if (self.origin is None) != (self.dir is None):
            missing = "dir" if self.dir is None else "origin"
            raise MessageError("missing-field", missing, "'origin' and 'dir' come together")
        if self.origin is None and self.p is None:
            raise MessageError("missing-field", "p", "a valid gaze sample needs 'p' or 'origin' + 'dir'")
        if self.origin is not None:
            _set(self, "origin", _vec3(self.origin, "origin"))
            x, y, z = _vec3(self.dir, "dir", MAX_ABS_DIRECTION)
            norm = math.sqrt(x * x + y * y + z * z)
            if norm < MIN_DIRECTION_NORM:
                raise MessageError("out-of-range", "dir", f"norm {norm} is too small to give a direction")
            if abs(norm - 1.0) > 4 * _EPS:  # leave unit vectors bit-exact: normalising is idempotent
                _set(self, "dir", (x / norm, y / norm, z / norm))
            else:
                _set(self, "dir", (x, y, z))


@dataclass(frozen=True, kw_only=True)
class GoalSetMsg(_Message):
    """A named set of candidate goals: unique ``ids`` (1..MAX_GOALS) and ``positions`` (G x 3, m)."""

    KIND: ClassVar[str] = "goals"
    t: float
    seq: int
    name: str
    ids: tuple[str, ...]
    positions: tuple[Vec3, ...]

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "name", _key_name(self.name, "name", _keys.validate_goal_set))
        _set(self, "ids", _ids(self.ids, "ids"))
        _set(self, "positions", _points(self.positions, "positions"))
        if len(self.positions) != len(self.ids):
            raise MessageError(
                "bad-shape", "positions", f"{len(self.positions)} positions for {len(self.ids)} ids"
            )

    def to_goal_set(self):
        """The dataset ``GoalSet`` of this message (positions as a (G, 3) float64 array)."""
        from intentd.protocol.dataset import GoalSet

        return GoalSet(self.name, self.ids, np.array(self.positions, dtype=np.float64))

    @classmethod
    def from_goal_set(cls, goals, *, t: float, seq: int) -> "GoalSetMsg":
        return cls(t=t, seq=seq, name=goals.name, ids=tuple(goals.ids), positions=np.asarray(goals.positions))


@dataclass(frozen=True, kw_only=True, eq=False)
class Forecast(_Message):
    """Per-goal forecast of the hand path at the model's step ``dt`` (s), S steps ahead.

    ``mean`` (G, S, 3) m, ``cov`` (G, S, 3, 3) m^2 or None, ``mixture`` (S, 3) m: the
    probability-weighted path. Arrays are read-only float64; written in the array map form.
    """

    KIND: ClassVar[str] = ""
    ARRAY_MAP_FIELDS: ClassVar[frozenset[str]] = frozenset({"mean", "cov", "mixture"})
    dt: float
    mean: np.ndarray
    cov: np.ndarray | None = None
    mixture: np.ndarray

    __eq__ = _array_eq
    __hash__ = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        _set(self, "dt", _real(self.dt, "forecast.dt", 0.0, MAX_FORECAST_DT_S))
        if self.dt <= 0.0:
            raise MessageError("out-of-range", "forecast.dt", "must be > 0")
        mean = _array(self.mean, "forecast.mean", (None, None, 3), MAX_ABS_POSITION_M)
        steps = mean.shape[1]
        if steps > MAX_FORECAST_STEPS or mean.shape[0] > MAX_GOALS:
            raise MessageError("out-of-range", "forecast.mean", f"shape {list(mean.shape)} beyond the limits")
        _set(self, "mean", mean)
        _set(self, "mixture", _array(self.mixture, "forecast.mixture", (steps, 3), MAX_ABS_POSITION_M))
        if self.cov is not None:
            cov = _array(self.cov, "forecast.cov", (mean.shape[0], steps, 3, 3), MAX_ABS_COVARIANCE_M2)
            asymmetry = np.abs(cov - cov.swapaxes(-1, -2)).max()
            if asymmetry > 1e-9 * max(1.0, float(np.abs(cov).max())):
                raise MessageError("bad-value", "forecast.cov", "covariances are not symmetric")
            if (np.diagonal(cov, axis1=-2, axis2=-1) < 0).any():
                raise MessageError("bad-value", "forecast.cov", "a variance is negative")
            _set(self, "cov", cov)

    def reweighted(self, mixture: np.ndarray) -> "Forecast":
        """This forecast with another ``mixture``: the same per-goal paths re-weighted by a newer
        posterior (``sum_g P(g) mean_g``).

        ``dt``, ``mean`` and ``cov`` are this validated forecast's own read-only arrays, so they are
        not checked again, and their encoded array maps (``encode_prediction_fast``) are computed
        once and shared by every forecast re-weighted from this one. ``mixture``, the only new
        value, is checked as the constructor checks it: shape (S, 3), finite, every component
        within ``MAX_ABS_POSITION_M``; ``MessageError`` otherwise.
        """
        mixture = np.asarray(mixture, dtype=np.float64)
        steps = self.mean.shape[1]
        if mixture.shape != (steps, 3):
            raise MessageError("bad-shape", "forecast.mixture", f"expected shape [{steps}, 3], got {list(mixture.shape)}")
        flat = mixture.ravel()
        # one product instead of abs and max: |x_i| <= ||x||_2, so ||x||_2^2 <= bound^2 bounds every
        # component (a NaN or an infinity fails the comparison); only a path that spreads wider
        # than the bound in total takes the componentwise check, which names the exact reason
        if not float(flat @ flat) <= MAX_ABS_POSITION_M * MAX_ABS_POSITION_M:
            _array(mixture, "forecast.mixture", (steps, 3), MAX_ABS_POSITION_M)
        if mixture.flags.writeable:
            mixture = mixture.view()
            mixture.flags.writeable = False
        shared = self.__dict__.get("_wire_parts")
        if shared is None:
            shared = {}
            object.__setattr__(self, "_wire_parts", shared)
        other = object.__new__(type(self))
        other.__dict__.update(self.__dict__)  # dt, mean, cov and the shared encoded maps
        other.__dict__["mixture"] = mixture
        return other

    def _fast_wire(self, dtype: str) -> dict:
        """``_to_wire(dtype)``, with the array maps of ``mean`` and ``cov`` encoded once per forecast
        (and per family of ``reweighted`` forecasts)."""
        shared = self.__dict__.get("_wire_parts")
        if shared is None:
            shared = {}
            object.__setattr__(self, "_wire_parts", shared)
        maps = shared.get(dtype)
        if maps is None:
            maps = shared[dtype] = (_array_map(self.mean, dtype),
                                    None if self.cov is None else _array_map(self.cov, dtype))
        wire = {"dt": self.dt, "mean": maps[0]}
        if maps[1] is not None:
            wire["cov"] = maps[1]
        mixture = self.mixture
        if mixture.dtype == ARRAY_DTYPES[dtype]:  # tobytes writes C order: no contiguous copy needed
            wire["mixture"] = {"dtype": dtype, "shape": list(mixture.shape), "data": mixture.tobytes()}
        else:
            wire["mixture"] = _array_map(mixture, dtype)
        return wire

    @classmethod
    def _coerce(cls, value: object) -> "Forecast":
        if isinstance(value, Forecast):
            return value
        if not isinstance(value, dict):
            raise MessageError("bad-type", "forecast", f"expected a map, got {_type_name(value)}")
        kwargs = {}
        for name in ("dt", "mean", "mixture", "cov"):
            if value.get(name) is not None:
                kwargs[name] = value[name]
            elif name != "cov":
                raise MessageError("missing-field", f"forecast.{name}", "required")
        return cls(**kwargs)


@dataclass(frozen=True, kw_only=True, eq=False)
class Prediction(_Message):
    """The daemon's answer to one hand sample (``t``, ``seq`` are that sample's).

    ``prob`` is the posterior over ``ids`` (read-only float64, sums to one), ``map`` the arg max
    id, ``entropy`` ``H(prob)`` in nats, ``state`` idle or reaching, ``forecast`` optional,
    ``proc_us`` the daemon's processing time (us), ``overrun`` whether it broke its budget,
    ``stamp`` the daemon clock (s) at publication.
    """

    KIND: ClassVar[str] = "prediction"
    t: float
    seq: int
    subject: str
    goal_set: str
    ids: tuple[str, ...]
    prob: np.ndarray
    map: str
    entropy: float
    state: str
    forecast: Forecast | None = None
    proc_us: float
    overrun: bool
    stamp: float

    __eq__ = _array_eq
    __hash__ = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "subject", _key_name(self.subject, "subject", _keys.validate_subject))
        _set(self, "goal_set", _key_name(self.goal_set, "goal_set", _keys.validate_goal_set))
        ids = _ids(self.ids, "ids")
        _set(self, "ids", ids)
        prob = _array(self.prob, "prob", (len(ids),), 1.0, lower=0.0)
        total = float(prob.sum())
        if abs(total - 1.0) > PROB_SUM_TOL:
            raise MessageError("bad-value", "prob", f"probabilities sum to {total!r}, not 1")
        _set(self, "prob", prob)
        map_id = _ident(self.map, "map")
        if map_id not in ids:
            raise MessageError("bad-value", "map", f"{map_id!r} is not one of the ids")
        if prob[ids.index(map_id)] < prob.max():
            raise MessageError("bad-value", "map", f"{map_id!r} is not the most probable goal")
        _set(self, "map", map_id)
        entropy = _real(self.entropy, "entropy", 0.0, math.log(len(ids)) + ENTROPY_TOL)
        expected = entropy_nats(prob)
        if abs(entropy - expected) > ENTROPY_TOL:
            raise MessageError("bad-value", "entropy", f"{entropy!r} is not H(prob) = {expected!r}")
        _set(self, "entropy", entropy)
        _set(self, "state", _choice(self.state, "state", PREDICTION_STATES))
        if self.forecast is not None:
            forecast = Forecast._coerce(self.forecast)
            if forecast.mean.shape[0] != len(ids):
                raise MessageError(
                    "bad-shape", "forecast.mean", f"{forecast.mean.shape[0]} goal paths for {len(ids)} ids"
                )
            _set(self, "forecast", forecast)
        _set(self, "proc_us", _real(self.proc_us, "proc_us", 0.0, MAX_PROC_US))
        _set(self, "overrun", _bool(self.overrun, "overrun"))
        _set(self, "stamp", _time(self.stamp, "stamp"))


    @classmethod
    def trusted(cls, *, t: float, seq: int, subject: str, goal_set: str, ids: tuple[str, ...], prob: np.ndarray,
                state: str, forecast: Forecast | None = None, proc_us: float, overrun: bool,
                stamp: float) -> "Prediction":
        """A producer's own prediction, built with only the checks its values need.

        For a producer whose inputs are validated already (the daemon): ``t`` and ``seq`` of a
        decoded sample, ``subject``, ``goal_set`` and ``ids`` (a tuple) that have passed the
        validating constructor once, ``state`` one of ``PREDICTION_STATES``, a validated
        ``forecast`` with ``len(ids)`` paths (or None), ``proc_us`` in [0, MAX_PROC_US] and
        ``stamp`` in [0, MAX_TIME_S]. Those are taken as given (scalars only converted to their
        wire types). ``prob``, the one computed value, is checked as the constructor checks it
        (``len(ids)`` finite values in [0, 1] summing to one within ``PROB_SUM_TOL``;
        ``MessageError`` otherwise), and ``map`` (its first arg max) and ``entropy``
        (``H(p) = -sum_g p_g log p_g`` in nats, ``0 log 0 = 0``) are derived from it, so they agree
        with it by construction. The result equals the validated constructor's for the same fields
        and this ``map`` and ``entropy``; ``entropy`` is ``entropy_nats(prob)`` up to rounding
        (``-p . log p`` when every ``p_g > 0``).
        """
        if cls is not Prediction:
            raise TypeError("trusted builds a Prediction only")
        prob = np.asarray(prob, dtype=np.float64)
        if prob.shape != (len(ids),):
            _array(prob, "prob", (len(ids),), 1.0, lower=0.0)  # raises, naming the shape
        # the checks on the list the encoder writes anyway: C builtins, cheaper than numpy
        # reductions for the few goals of a scene, and the same verdicts
        values = prob.tolist()
        lowest, highest, total = min(values), max(values), sum(values)
        # a NaN or an infinity anywhere makes the sum fail (min and max alone may step over a NaN)
        if not (lowest >= 0.0 and highest <= 1.0 and abs(total - 1.0) <= PROB_SUM_TOL):
            _array(prob, "prob", (len(ids),), 1.0, lower=0.0)  # not-finite or out-of-range, as the constructor
            raise MessageError("bad-value", "prob", f"probabilities sum to {total!r}, not 1")
        if lowest > 0.0:
            entropy = float(-np.dot(prob, np.log(prob)))
        else:
            entropy = entropy_nats(prob)
        if prob.flags.writeable:
            prob = prob.view()
            prob.flags.writeable = False
        message = object.__new__(cls)
        message.__dict__.update(
            t=float(t), seq=int(seq), subject=subject, goal_set=goal_set, ids=ids, prob=prob,
            map=ids[values.index(highest)], entropy=entropy, state=state, forecast=forecast,
            proc_us=float(proc_us), overrun=bool(overrun), stamp=float(stamp), _prob_list=values)
        return message


@dataclass(frozen=True, kw_only=True, eq=False)
class Belief(Prediction):
    """A subject's current belief (answer to a query on its belief key): a ``Prediction`` of the
    last absorbed hand sample plus ``steps`` (hand samples absorbed since the reach started) and
    ``log_prob`` (G log posteriors, finite, ``exp(log_prob) = prob``)."""

    KIND: ClassVar[str] = "belief"
    steps: int
    log_prob: np.ndarray

    def __post_init__(self) -> None:
        super().__post_init__()
        _set(self, "steps", _uint(self.steps, "steps"))
        log_prob = _array(self.log_prob, "log_prob", (len(self.ids),), LOG_PROB_TOL, lower=-math.inf)
        if np.abs(np.exp(log_prob) - self.prob).max() > LOG_PROB_TOL:
            raise MessageError("bad-value", "log_prob", "exp(log_prob) disagrees with prob")
        _set(self, "log_prob", log_prob)


LATENCY_KEYS = ("p50", "p99", "max")
_COUNTERS = ("samples", "predictions", "malformed", "overruns", "drops", "gaps", "out_of_order")


@dataclass(frozen=True, kw_only=True)
class Status(_Message):
    """Daemon health: counters since start, per-reason error counts, the subjects served,
    per-sample processing latency percentiles (us), uptime (s) and model information."""

    KIND: ClassVar[str] = "status"
    t: float
    seq: int
    daemon: str
    uptime_s: float
    samples: int
    predictions: int
    malformed: int
    overruns: int
    drops: int
    gaps: int
    out_of_order: int
    errors: dict[str, int]
    subjects: tuple[str, ...]
    latency_us: dict[str, float]
    model: dict[str, Union[str, int, float, bool]]
    taught: dict[str, int] | None = None  # reaches each adapted subject has taught (optional)

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "daemon", _key_name(self.daemon, "daemon", _keys.validate_daemon_id))
        _set(self, "uptime_s", _real(self.uptime_s, "uptime_s", 0.0, MAX_TIME_S))
        for name in _COUNTERS:
            _set(self, name, _uint(getattr(self, name), name))
        errors = _small_map(self.errors, "errors")
        _set(self, "errors", {_reason_code(k, "errors"): _uint(errors[k], "errors") for k in sorted(errors)})
        subjects = self.subjects
        if not isinstance(subjects, (list, tuple)) or isinstance(subjects, msgpack.ExtType):
            raise MessageError("bad-type", "subjects", f"expected an array, got {_type_name(subjects)}")
        if len(subjects) > MAX_SUBJECTS:
            raise MessageError("out-of-range", "subjects", f"more than {MAX_SUBJECTS} subjects")
        _set(self, "subjects", tuple(_key_name(s, "subjects", _keys.validate_subject) for s in subjects))
        latency = _small_map(self.latency_us, "latency_us")
        for name in LATENCY_KEYS:
            if latency.get(name) is None:
                raise MessageError("missing-field", f"latency_us.{name}", "required")
        _set(
            self,
            "latency_us",
            {name: _real(latency[name], f"latency_us.{name}", 0.0, MAX_PROC_US) for name in LATENCY_KEYS},
        )
        model = _small_map(self.model, "model")
        _set(self, "model", {_ident(k, "model"): _scalar(model[k], f"model.{k}") for k in sorted(model)})
        if self.taught is not None:
            taught = self.taught
            if not isinstance(taught, Mapping):
                raise MessageError("bad-type", "taught", f"expected a map, got {_type_name(taught)}")
            if len(taught) > MAX_SUBJECTS:
                raise MessageError("out-of-range", "taught", f"more than {MAX_SUBJECTS} subjects")
            _set(self, "taught", {_key_name(k, "taught", _keys.validate_subject): _uint(taught[k], "taught")
                                  for k in sorted(taught)})


def _small_map(value: object, field: str) -> dict:
    if not isinstance(value, Mapping):
        raise MessageError("bad-type", field, f"expected a map, got {_type_name(value)}")
    if len(value) > MAX_MAP_ENTRIES:
        raise MessageError("out-of-range", field, f"more than {MAX_MAP_ENTRIES} entries")
    for k in value:
        if not isinstance(k, str):
            raise MessageError("bad-type", field, f"map keys must be strings, got {_type_name(k)}")
    return dict(value)


def _scalar(value: object, field: str) -> Union[str, int, float, bool]:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str):
        return _text(value, field)
    if isinstance(value, (int, np.integer)):
        return _uint(value, field, -(2**63), MAX_SEQ)
    if _is_number(value):
        return _real(value, field)
    raise MessageError("bad-type", field, f"expected a string, number or bool, got {_type_name(value)}")


@dataclass(frozen=True, kw_only=True)
class ErrorReport(_Message):
    """One rejected input: its ``reason`` code, ``field``, the ``key`` it arrived on, a human
    ``detail`` and ``count``, the number of rejections with this reason on this key so far."""

    KIND: ClassVar[str] = "error"
    t: float
    seq: int
    reason: str
    field: str | None = None
    key: str
    detail: str
    count: int

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "reason", _reason_code(self.reason, "reason"))
        if self.field is not None:
            _set(self, "field", _ident(self.field, "field"))
        _set(self, "key", _text(self.key, "key"))
        _set(self, "detail", _text(self.detail, "detail"))
        _set(self, "count", _uint(self.count, "count", 1))


@dataclass(frozen=True, kw_only=True)
class RobotState(_Message):
    """The robot bridge's state: ``joints`` (rad or m), normalised ``gripper`` opening (0 closed,
    1 fully open), ``holding`` an object, the behaviour ``phase``, and the planned ``takeover``
    point (m)."""

    KIND: ClassVar[str] = "robot-state"
    t: float
    seq: int
    joints: tuple[float, ...]
    gripper: float
    holding: bool
    phase: str
    takeover: Vec3 | None = None

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        joints = _array(self.joints, "joints", (None,), MAX_ABS_JOINT)
        if joints.shape[0] > MAX_JOINTS:
            raise MessageError("out-of-range", "joints", f"more than {MAX_JOINTS} joints")
        _set(self, "joints", tuple(joints.tolist()))
        _set(self, "gripper", _real(self.gripper, "gripper", 0.0, 1.0))
        _set(self, "holding", _bool(self.holding, "holding"))
        _set(self, "phase", _ident(self.phase, "phase"))
        if self.takeover is not None:
            _set(self, "takeover", _vec3(self.takeover, "takeover"))


@dataclass(frozen=True, kw_only=True)
class RobotEvent(_Message):
    """A robot bridge event about ``goal``: where (``p``, m) and when (``time``, s, the event's own
    time on the sender's clock, e.g. the planned meeting time of a ``plan``)."""

    KIND: ClassVar[str] = "robot-event"
    t: float
    seq: int
    event: str
    goal: str
    p: Vec3
    time: float

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "event", _choice(self.event, "event", ROBOT_EVENTS))
        _set(self, "goal", _ident(self.goal, "goal"))
        _set(self, "p", _vec3(self.p, "p"))
        _set(self, "time", _time(self.time, "time"))


@dataclass(frozen=True, kw_only=True)
class Label(_Message):
    """What a subject's last completed reach was for (``goal``, an id of the subject's goal set),
    from whoever knows (an experimenter, a grasp detector, the robot); or, with ``reset`` true and
    no ``goal``, an operator's reset of the subject's adaptation. ``t`` is a time of the reach
    labelled, or after its end (the sender's clock, as the hand samples')."""

    KIND: ClassVar[str] = "label"
    t: float
    seq: int
    goal: str | None = None
    reset: bool = False

    def __post_init__(self) -> None:
        _set(self, "t", _time(self.t, "t"))
        _set(self, "seq", _uint(self.seq, "seq"))
        _set(self, "reset", _bool(self.reset, "reset"))
        if self.goal is not None:
            _set(self, "goal", _ident(self.goal, "goal"))
        if self.reset and self.goal is not None:
            raise MessageError("bad-value", "goal", "a reset names no goal")
        if not self.reset and self.goal is None:
            raise MessageError("missing-field", "goal", "a label names a goal (or resets, reset: true)")


Message = Union[HandSample, GazeSample, GoalSetMsg, Prediction, Belief, Status, ErrorReport, RobotState, RobotEvent,
                Label]
MESSAGE_TYPES: dict[str, type] = {
    cls.KIND: cls
    for cls in (HandSample, GazeSample, GoalSetMsg, Prediction, Belief, Status, ErrorReport, RobotState, RobotEvent,
                Label)
}
assert set(MESSAGE_TYPES) == set(MAX_BYTES)


# --- codec ----------------------------------------------------------------------------------------


class _Ext:
    """Stands for a msgpack extension value: no field accepts one."""

    __slots__ = ("code",)

    def __init__(self, code: int, data: bytes):
        self.code = code


def _unpack(data: object, max_bytes: int) -> dict:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError("bad-type", None, f"payload must be bytes, got {_type_name(data)}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > max_bytes:
        raise MessageError("too-large", None, f"{size} bytes; the limit is {max_bytes}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=True, ext_hook=_Ext)
    except Exception as error:  # ExtraData, OutOfData, StackError, FormatError, bad UTF-8, ...
        raise MessageError("malformed-msgpack", None, f"{type(error).__name__}: {error}") from None
    if not isinstance(obj, dict):
        raise MessageError("bad-type", None, f"payload must be a map, got {_type_name(obj)}")
    for key in obj:
        if not isinstance(key, str):
            raise MessageError("bad-type", None, f"map keys must be strings, got {_type_name(key)}")
    version = obj.get("v")
    if version is None:
        raise MessageError("missing-field", "v", "the schema version is required")
    if isinstance(version, bool) or not isinstance(version, int):
        raise MessageError("bad-type", "v", f"expected an integer, got {_type_name(version)}")
    if version != SCHEMA_VERSION:
        raise MessageError("unknown-version", "v", f"version {version}; this decoder knows {SCHEMA_VERSION}")
    kind = obj.get("kind")
    if kind is None:
        raise MessageError("missing-field", "kind", "required")
    if not isinstance(kind, str):
        raise MessageError("bad-type", "kind", f"expected a string, got {_type_name(kind)}")
    return obj


def _decode(cls: type, data: object):
    try:
        obj = _unpack(data, MAX_BYTES[cls.KIND])
        if obj["kind"] != cls.KIND:
            raise MessageError("wrong-kind", "kind", f"{obj['kind']!r} where {cls.KIND!r} was expected")
        return cls._from_wire(obj)
    except MessageError as error:
        return error.to_decode_error()
    except Exception as error:  # a bug; the boundary still must not raise
        return DecodeError("internal-error", None, f"{type(error).__name__}: {error}")


def decode_any(data: object) -> Message | DecodeError:
    """Decode a payload of any kind (dispatching on its ``kind``)."""
    try:
        obj = _unpack(data, max(MAX_BYTES.values()))
        cls = MESSAGE_TYPES.get(obj["kind"])
        if cls is None:
            raise MessageError("unknown-kind", "kind", f"{obj['kind']!r} is not one of {list(MESSAGE_TYPES)}")
        size = data.nbytes if isinstance(data, memoryview) else len(data)  # type: ignore[union-attr]
        if size > MAX_BYTES[cls.KIND]:
            raise MessageError("too-large", None, f"{size} bytes; the limit for {cls.KIND} is {MAX_BYTES[cls.KIND]}")
        return cls._from_wire(obj)
    except MessageError as error:
        return error.to_decode_error()
    except Exception as error:
        return DecodeError("internal-error", None, f"{type(error).__name__}: {error}")


def encode(message: Message, *, dtype: str = "f8") -> bytes:
    """The payload of any message; ``dtype`` ("f8" or "f4") applies to forecast arrays."""
    if not isinstance(message, _Message) or not message.KIND:
        raise TypeError(f"not a message: {type(message).__name__}")
    if dtype not in ARRAY_DTYPES:
        raise ValueError(f"dtype must be one of {list(ARRAY_DTYPES)}")
    payload = msgpack.packb(message._to_wire(dtype), use_bin_type=True)
    if len(payload) > MAX_BYTES[message.KIND]:
        raise MessageError(
            "too-large", None, f"{len(payload)} bytes; the limit for {message.KIND} is {MAX_BYTES[message.KIND]}"
        )
    return payload


def to_dict(message: Message) -> dict:
    """JSON-compatible form of a message (arrays as nested lists)."""
    return message.to_dict()


def from_dict(obj: Mapping[str, Any]) -> Message:
    """Build a message from its ``to_dict`` form (or a decoded wire map); raises ``MessageError``."""
    if not isinstance(obj, Mapping):
        raise MessageError("bad-type", None, f"expected a map, got {_type_name(obj)}")
    version = obj.get("v", SCHEMA_VERSION)
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise MessageError("unknown-version", "v", f"version {version!r}")
    cls = MESSAGE_TYPES.get(obj.get("kind"))  # type: ignore[arg-type]
    if cls is None:
        raise MessageError("unknown-kind", "kind", f"{obj.get('kind')!r} is not one of {list(MESSAGE_TYPES)}")
    return cls._from_wire(obj)


def encode_hand(message: HandSample) -> bytes:
    return _encode_as(message, HandSample)


def decode_hand(data: bytes) -> HandSample | DecodeError:
    """A hand sample, or the reason it is refused. The common sample -- ``v``, ``kind``, ``t``,
    ``seq``, ``p`` and perhaps ``reach``, as floats, an integer and a string -- is checked in a
    few comparisons; anything else (landmarks, integers for floats, any doubt) takes the general
    path, which gives the same sample or names the problem. Both give equal results (tested)."""
    if type(data) is bytes and len(data) <= _HAND_FAST_MAX_BYTES:
        try:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=True, ext_hook=_Ext)
        except Exception:
            obj = None
        if type(obj) is dict and (obj.keys() == _HAND_FAST_KEYS or obj.keys() == _HAND_FAST_KEYS_REACH):
            t, seq, p, reach = obj["t"], obj["seq"], obj["p"], obj.get("reach")
            v = obj["v"]
            if (type(v) is int and v == SCHEMA_VERSION and obj["kind"] == "hand"
                    and type(t) is float and 0.0 <= t <= MAX_TIME_S
                    and type(seq) is int and 0 <= seq <= MAX_SEQ
                    and type(p) is list and len(p) == 3
                    and (reach is None or (type(reach) is str and reach in HAND_REACH))):
                x, y, z = p
                bound = MAX_ABS_POSITION_M
                if (type(x) is float and type(y) is float and type(z) is float
                        and -bound <= x <= bound and -bound <= y <= bound and -bound <= z <= bound):
                    sample = object.__new__(HandSample)
                    sample.__dict__.update(t=t, seq=seq, p=(x, y, z), landmarks=None, conf=None, frame=None,
                                           reach=reach)
                    return sample
    return _decode(HandSample, data)


_HAND_FAST_KEYS = frozenset(("v", "kind", "t", "seq", "p"))
_HAND_FAST_KEYS_REACH = _HAND_FAST_KEYS | {"reach"}
_HAND_FAST_MAX_BYTES = 256  # a sample with p is ~60 bytes; larger ones take the general path


def encode_gaze(message: GazeSample) -> bytes:
    return _encode_as(message, GazeSample)


def decode_gaze(data: bytes) -> GazeSample | DecodeError:
    return _decode(GazeSample, data)


def encode_goal_set(message: GoalSetMsg) -> bytes:
    return _encode_as(message, GoalSetMsg)


def decode_goal_set(data: bytes) -> GoalSetMsg | DecodeError:
    return _decode(GoalSetMsg, data)


def encode_prediction(message: Prediction, *, dtype: str = "f8") -> bytes:
    return _encode_as(message, Prediction, dtype)


def decode_prediction(data: bytes) -> Prediction | DecodeError:
    return _decode(Prediction, data)


def encode_prediction_fast(message: Prediction, *, dtype: str = "f8") -> bytes:
    """The same bytes as ``encode_prediction(message, dtype=dtype)``, built without the generic
    field walk (through :class:`PredictionTemplate`); forecasts made by ``Forecast.reweighted``
    share their encoded ``mean`` and ``cov``. For a producer's own predictions (with
    ``Prediction.trusted``); one that answers many samples with one belief keeps the template."""
    return PredictionTemplate(message, dtype=dtype).encode(
        t=message.t, seq=message.seq, proc_us=message.proc_us, overrun=message.overrun, stamp=message.stamp)


class PredictionTemplate:
    """A prediction encoded once, with its five per-sample fields left open.

    A producer answers many samples with the same belief: ``subject``, ``goal_set``, ``ids``,
    ``prob``, ``map``, ``entropy``, ``state`` and ``forecast`` change only when the belief does,
    while ``t`` and ``seq`` (the sample answered), ``proc_us``, ``overrun`` and ``stamp`` change with
    every sample. A msgpack map is its header followed by its key-value pairs in order, so the
    payload is the constant bytes with the five values packed in between::

        template = PredictionTemplate(prediction)
        template.encode(t=..., seq=..., proc_us=..., overrun=..., stamp=...)
            == encode_prediction(dataclasses.replace(prediction, t=..., seq=..., ...))

    byte for byte (tested). ``encode`` checks its five values as the constructor would (ranges
    and types, ``MessageError`` otherwise) at the cost of a few comparisons.
    """

    __slots__ = ("_head", "_middle")

    _F64 = struct.Struct(">Bd")  # msgpack float 64: 0xcb and the big-endian double

    def __init__(self, message: Prediction, *, dtype: str = "f8"):
        if type(message) is not Prediction:
            raise TypeError(f"expected a Prediction, got {type(message).__name__}")
        if dtype not in ARRAY_DTYPES:
            raise ValueError(f"dtype must be one of {list(ARRAY_DTYPES)}")
        pack = msgpack.Packer(use_bin_type=True).pack
        middle = {"subject": message.subject, "goal_set": message.goal_set, "ids": message.ids,
                  "prob": message.__dict__.get("_prob_list") or message.prob.tolist(), "map": message.map,
                  "entropy": message.entropy, "state": message.state}
        if message.forecast is not None:
            middle["forecast"] = message.forecast._fast_wire(dtype)
        header = msgpack.Packer().pack_map_header(len(middle) + 7)
        self._head = header + pack("v") + pack(SCHEMA_VERSION) + pack("kind") + pack(Prediction.KIND) + pack("t")
        # the middle pairs as one map, less its header: a fixmap (<= 15 entries) has a 1-byte one
        pairs = pack(middle)
        assert pairs[0] == 0x80 | len(middle)
        self._middle = pairs[1:] + pack("proc_us")
        longest = len(self._head) + len(self._middle) + _PER_SAMPLE_MAX_BYTES
        if longest > MAX_BYTES["prediction"]:
            raise MessageError(
                "too-large", None, f"{longest} bytes; the limit for prediction is {MAX_BYTES['prediction']}"
            )

    def encode(self, *, t: float, seq: int, proc_us: float, overrun: bool, stamp: float) -> bytes:
        """The payload of this prediction answering sample ``(t, seq)`` (see the class doc)."""
        # the common case in two comparisons (NaN fails them); anything else through the checks
        if type(t) is not float or not 0.0 <= t <= MAX_TIME_S:
            t = _time(t, "t")
        if type(stamp) is not float or not 0.0 <= stamp <= MAX_TIME_S:
            stamp = _time(stamp, "stamp")
        if type(proc_us) is not float or not 0.0 <= proc_us <= MAX_PROC_US:
            proc_us = _real(proc_us, "proc_us", 0.0, MAX_PROC_US)
        if type(seq) is not int or not 0 <= seq <= MAX_SEQ:
            seq = _uint(seq, "seq")
        if type(overrun) is not bool:
            overrun = _bool(overrun, "overrun")
        f64 = self._F64.pack
        return b"".join((self._head, f64(0xCB, t), _SEQ_KEY, _pack_uint(seq), self._middle, f64(0xCB, proc_us),
                         _OVERRUN_TRUE if overrun else _OVERRUN_FALSE, f64(0xCB, stamp)))


def _pack_uint(n: int) -> bytes:
    """msgpack's smallest encoding of an unsigned integer (as ``msgpack.packb(n)``), without the
    packer object (and its buffer) that ``packb`` sets up on every call."""
    if n < 0x80:
        return _FIXINT[n]
    if n <= 0xFF:
        return _U8.pack(0xCC, n)
    if n <= 0xFFFF:
        return _U16.pack(0xCD, n)
    if n <= 0xFFFFFFFF:
        return _U32.pack(0xCE, n)
    return _U64.pack(0xCF, n)


_FIXINT = tuple(bytes((i,)) for i in range(0x80))
_U8, _U16, _U32, _U64 = (struct.Struct(f">B{c}") for c in "BHIQ")
_SEQ_KEY = msgpack.packb("seq")
_OVERRUN_TRUE = msgpack.packb("overrun") + msgpack.packb(True) + msgpack.packb("stamp")
_OVERRUN_FALSE = msgpack.packb("overrun") + msgpack.packb(False) + msgpack.packb("stamp")
# what encode adds at most: t, proc_us, stamp as 9-byte floats, seq in up to 9 bytes, the keys
# "seq", "overrun", "stamp" and the bool
_PER_SAMPLE_MAX_BYTES = 3 * 9 + 9 + len(_SEQ_KEY) + len(_OVERRUN_TRUE)


def encode_belief(message: Belief, *, dtype: str = "f8") -> bytes:
    return _encode_as(message, Belief, dtype)


def decode_belief(data: bytes) -> Belief | DecodeError:
    return _decode(Belief, data)


def encode_status(message: Status) -> bytes:
    return _encode_as(message, Status)


def decode_status(data: bytes) -> Status | DecodeError:
    return _decode(Status, data)


def encode_error(message: ErrorReport) -> bytes:
    return _encode_as(message, ErrorReport)


def decode_error(data: bytes) -> ErrorReport | DecodeError:
    return _decode(ErrorReport, data)


def encode_robot_state(message: RobotState) -> bytes:
    return _encode_as(message, RobotState)


def decode_robot_state(data: bytes) -> RobotState | DecodeError:
    return _decode(RobotState, data)


def encode_robot_event(message: RobotEvent) -> bytes:
    return _encode_as(message, RobotEvent)


def decode_robot_event(data: bytes) -> RobotEvent | DecodeError:
    return _decode(RobotEvent, data)


def _encode_as(message: Message, cls: type, dtype: str = "f8") -> bytes:
    if type(message) is not cls:
        raise TypeError(f"expected a {cls.__name__}, got {type(message).__name__}")
    return encode(message, dtype=dtype)


def encode_label(message: Label) -> bytes:
    return _encode_as(message, Label)


def decode_label(data: bytes) -> Label | DecodeError:
    return _decode(Label, data)


DECODERS = {
    "hand": decode_hand,
    "gaze": decode_gaze,
    "goals": decode_goal_set,
    "prediction": decode_prediction,
    "belief": decode_belief,
    "status": decode_status,
    "error": decode_error,
    "robot-state": decode_robot_state,
    "robot-event": decode_robot_event,
    "label": decode_label,
}
