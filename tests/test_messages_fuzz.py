"""Property-based fuzzing of every decoder: arbitrary bytes, arbitrary msgpack objects, maps with
the right header and random fields, and mutations of valid messages. Nothing escapes the
boundary, every refusal carries a documented reason, and whatever is accepted re-encodes to a
payload that decodes to the same message."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from intentd.protocol import messages as m

FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
KINDS = sorted(m.DECODERS)
KNOWN = set(m.REASONS) - {"internal-error"}


def valid_messages() -> dict[str, object]:
    prob = np.array([0.5, 0.3, 0.2])
    ids = ("a", "b", "c")
    mean = np.linspace(-1, 1, 3 * 4 * 3).reshape(3, 4, 3)
    cov = np.broadcast_to(np.eye(3) * 0.01, (3, 4, 3, 3))
    forecast = m.Forecast(dt=0.05, mean=mean, mixture=np.einsum("g,gsk->sk", prob, mean), cov=cov)
    common = dict(t=2.0, seq=5, subject="alice", goal_set="table", ids=ids, prob=prob, map="a",
                  entropy=m.entropy_nats(prob), state="reaching", forecast=forecast, proc_us=90.0,
                  overrun=False, stamp=3.0)
    return {
        "hand": m.HandSample(t=1.0, seq=1, p=(0.1, 0.2, 0.3), conf=0.9, frame="world", reach="start"),
        "gaze": m.GazeSample(t=1.0, seq=1, valid=True, p=(0.4, 0.0, 0.1), origin=(0, 0, 1.6), dir=(0, 1, 0)),
        "goals": m.GoalSetMsg(t=0.0, seq=0, name="table", ids=ids, positions=[[0.5, 0, 0], [0.5, 0.2, 0], [0.5, -0.2, 0]]),
        "prediction": m.Prediction(**common),
        "belief": m.Belief(**common, steps=4, log_prob=np.log(prob)),
        "status": m.Status(t=1.0, seq=1, daemon="d1", uptime_s=1.0, samples=1, predictions=1, malformed=0,
                           overruns=0, drops=0, gaps=0, out_of_order=0, errors={"bad-type": 1},
                           subjects=("alice",), latency_us={"p50": 1.0, "p99": 2.0, "max": 3.0},
                           model={"kind": "inverse-lqr", "goals": 3}, taught={"alice": 2}),
        "error": m.ErrorReport(t=1.0, seq=1, reason="bad-type", field="p", key="intentd/a/hand", detail="x", count=1),
        "robot-state": m.RobotState(t=1.0, seq=1, joints=(0.0, 0.5, -0.5), gripper=0.04, holding=True,
                                    phase="deliver", takeover=(0.5, 0.0, 0.9)),
        "robot-event": m.RobotEvent(t=1.0, seq=1, event="plan", goal="a", p=(0.5, 0.0, 0.9), time=1.5),
        "label": m.Label(t=1.0, seq=1, goal="a"),
    }


VALID = valid_messages()
VALID_WIRE = {kind: msgpack.unpackb(m.encode(msg)) for kind, msg in VALID.items()}

scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.binary(max_size=24)
    | st.sampled_from(["f8", "f4", "start", "end", "idle", "reaching", "plan", "a", "goals", "@x"])
)
msgpack_objects = st.recursive(
    scalars,
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=8), children, max_size=6),
    max_leaves=25,
)


def check(kind: str, data: bytes) -> None:
    """The decoder's contract on any input."""
    result = m.DECODERS[kind](data)
    if isinstance(result, m.DecodeError):
        assert result.reason in KNOWN, result
        assert isinstance(result.message, str) and result.message
        assert result.field is None or isinstance(result.field, str)
        return
    assert type(result) is m.MESSAGE_TYPES[kind]
    again = m.decode_any(m.encode(result))  # what was accepted is a valid message
    assert again == result


def mutate_wire(wire: dict, path: list[str], value) -> dict:
    """A copy of ``wire`` with the value at ``path`` replaced (or removed when value is DROP)."""
    out = dict(wire)
    if len(path) == 1:
        if value is DROP:
            out.pop(path[0], None)
        else:
            out[path[0]] = value
        return out
    inner = out.get(path[0])
    out[path[0]] = mutate_wire(inner, path[1:], value) if isinstance(inner, dict) else inner
    return out


DROP = object()


def paths(wire: dict, prefix=()) -> list[list[str]]:
    found = []
    for key, value in wire.items():
        found.append([*prefix, key])
        if isinstance(value, dict):
            found.extend(paths(value, (*prefix, key)))
    return found


def right_header_random_fields(kind: str, wire: dict | None = None):
    """Maps that pass the header check, each known field kept, dropped or replaced by anything."""
    wire = VALID_WIRE[kind] if wire is None else wire
    fields = [key for key in wire if key not in ("v", "kind")]
    actions = st.lists(st.one_of(st.just("keep"), st.just(DROP), msgpack_objects),
                       min_size=len(fields), max_size=len(fields))

    def build(chosen):
        out = dict(wire)
        for key, action in zip(fields, chosen):
            if action is DROP:
                del out[key]
            elif not (isinstance(action, str) and action == "keep"):
                out[key] = action
        return msgpack.packb(out, use_bin_type=True)

    return actions.map(build)


def structural_mutation(kind: str, wire: dict | None = None):
    """One field anywhere in the tree (array-map parts included) dropped or replaced by anything."""
    wire = VALID_WIRE[kind] if wire is None else wire
    return st.tuples(st.sampled_from(paths(wire)), st.one_of(st.just(DROP), msgpack_objects)).map(
        lambda pv: msgpack.packb(mutate_wire(wire, *pv), use_bin_type=True)
    )


def byte_mutation(kind: str, message=None):
    """Flipped, inserted and deleted bytes in a valid payload."""
    original = m.encode(VALID[kind] if message is None else message)

    def apply(edits):
        data = bytearray(original)
        for position, byte, how in edits:
            if how == "i":
                data.insert(position % (len(data) + 1), byte)
            elif data and how == "f":
                data[position % len(data)] ^= byte or 1
            elif data:
                del data[position % len(data)]
        return bytes(data)

    edit = st.tuples(st.integers(0, 10**6), st.integers(0, 255), st.sampled_from("fid"))
    return st.lists(edit, min_size=1, max_size=4).map(apply)


def payloads(kind: str):
    return st.one_of(
        st.binary(max_size=256),
        msgpack_objects.map(lambda obj: msgpack.packb(obj, use_bin_type=True)),
        right_header_random_fields(kind),
        structural_mutation(kind),
        byte_mutation(kind),
    )


@pytest.mark.parametrize("kind", KINDS)
def test_decoder_contract_under_fuzzing(kind):
    """~300 payloads per decoder drawn from the five families above."""

    @FUZZ
    @given(data=payloads(kind))
    def fuzz(data):
        check(kind, data)

    fuzz()


@pytest.mark.parametrize("kind", KINDS)
def test_the_fuzz_seeds_are_valid(kind):
    """The mutation tests start from messages the decoders accept (else they fuzz nothing)."""
    assert m.DECODERS[kind](m.encode(VALID[kind])) == VALID[kind]


def test_nan_payloads_never_pass():
    for kind, wire in VALID_WIRE.items():
        for path in paths(wire):
            leaf = wire
            for part in path:
                leaf = leaf[part]
            if isinstance(leaf, float) and path[-1] not in ("v",):
                result = m.DECODERS[kind](msgpack.packb(mutate_wire(wire, path, math.nan)))
                assert isinstance(result, m.DecodeError) and result.reason == "not-finite", (kind, path, result)


# --- the hand decoder's fast path --------------------------------------------------------------

# the shape the fast path takes (v, kind, t, seq, p, reach), and neighbours it must hand over
FAST_HAND = m.HandSample(t=1.0, seq=1, p=(0.1, 0.2, 0.3), reach="start")
FAST_HAND_WIRE = msgpack.unpackb(m.encode(FAST_HAND))
near_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**63), 2**64 - 1), st.booleans(), st.none(),
    st.sampled_from([-0.0, 100.0, -100.0, 100.00000000000001, 1e11, 1e11 * (1 + 1e-16), 2.0**64, 5e-324]),
)


def fast_hand_neighbours():
    """The fast path's shape with its numbers and reach replaced by near misses of every type."""
    def build(values):
        t, seq, x, y, z, reach, drop_reach = values
        wire = dict(FAST_HAND_WIRE, t=t, seq=seq, p=[x, y, z], reach=reach)
        if drop_reach:
            del wire["reach"]
        return msgpack.packb(wire, use_bin_type=True)

    reach = st.one_of(st.sampled_from(["start", "end", "START", "", None]), st.binary(max_size=5),
                    st.integers(-(2**63), 2**64 - 1))
    return st.tuples(near_numbers, near_numbers, near_numbers, near_numbers, near_numbers, reach,
                     st.booleans()).map(build)


def test_the_fast_hand_seed_takes_the_fast_path():
    """A sample of the fast path's shape is built without the dataclass constructor (else the
    equality test below compares the general path with itself)."""
    data = m.encode(FAST_HAND)
    calls = []
    original = m.HandSample.__post_init__
    m.HandSample.__post_init__ = lambda self: calls.append(1) or original(self)
    try:
        assert m.decode_hand(data) == FAST_HAND
        assert calls == []
        assert m._decode(m.HandSample, data) == FAST_HAND and calls == [1]
    finally:
        m.HandSample.__post_init__ = original


def test_fast_hand_decoder_equals_the_general_one():
    """Whatever the payload, ``decode_hand`` gives what the general decoder gives: the same
    sample, or the same refusal (reason, field and message)."""

    @FUZZ
    @given(data=st.one_of(fast_hand_neighbours(), structural_mutation("hand", FAST_HAND_WIRE),
                          right_header_random_fields("hand", FAST_HAND_WIRE), byte_mutation("hand", FAST_HAND),
                          payloads("hand")))
    def fuzz(data):
        fast, general = m.decode_hand(data), m._decode(m.HandSample, data)
        assert fast == general
        assert type(fast) is type(general)
        if isinstance(fast, m.HandSample):
            assert all(type(c) is float for c in fast.p)

    fuzz()
