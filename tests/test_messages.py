"""Messages: construction rules, encode/decode round trips, every refusal reason, the array map
form, and one payload carried by real Zenoh sessions on a unix socket."""
from __future__ import annotations

import math
import struct
import time

import msgpack
import numpy as np
import pytest

from intentd.protocol import keys
from intentd.protocol import messages as m


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def hand_wire(**extra):
    wire = {"v": 1, "kind": "hand", "t": 12.5, "seq": 7, "p": [0.1, -0.2, 0.9]}
    wire.update(extra)
    return {k: v for k, v in wire.items() if v is not _DROP}


_DROP = object()


def refused(decoder, obj_or_bytes, reason, field=None):
    data = obj_or_bytes if isinstance(obj_or_bytes, (bytes, bytearray)) else pack(obj_or_bytes)
    result = decoder(data)
    assert isinstance(result, m.DecodeError), result
    assert result.reason == reason, result
    if field is not None:
        assert result.field == field, result
    assert result.message  # a human explanation always comes with the code
    return result


def make_prediction(G=4, S=6, cov=True, seed=0, cls=m.Prediction, **extra):
    rng = np.random.default_rng(seed)
    prob = rng.random(G) + 0.05
    prob /= prob.sum()
    ids = tuple(f"g{i}" for i in range(G))
    mean = rng.normal(scale=0.3, size=(G, S, 3))
    covariance = None
    if cov:
        a = rng.normal(scale=0.05, size=(G, S, 3, 3))
        covariance = a @ a.swapaxes(-1, -2)
    forecast = m.Forecast(dt=0.05, mean=mean, mixture=np.einsum("g,gsk->sk", prob, mean), cov=covariance)
    fields = dict(
        t=3.25, seq=41, subject="alice", goal_set="table", ids=ids, prob=prob,
        map=ids[int(np.argmax(prob))], entropy=m.entropy_nats(prob), state="reaching",
        forecast=forecast, proc_us=180.5, overrun=False, stamp=1000.125,
    )
    if cls is m.Belief:
        fields.update(steps=12, log_prob=np.log(prob))
    fields.update(extra)
    return cls(**fields)


# --- hand -----------------------------------------------------------------------------------------


def test_hand_point_round_trip_and_key_order():
    sample = m.HandSample(t=12.5, seq=7, p=(0.1, -0.2, 0.9), conf=0.75, frame="world", reach="start")
    data = m.encode_hand(sample)
    assert list(msgpack.unpackb(data)) == ["v", "kind", "t", "seq", "p", "conf", "frame", "reach"]
    decoded = m.decode_hand(data)
    assert decoded == sample
    assert decoded.point == (0.1, -0.2, 0.9)
    assert m.from_dict(m.to_dict(decoded)) == sample


def test_hand_landmarks_give_the_palm_centroid():
    rng = np.random.default_rng(3)
    landmarks = rng.uniform(-0.5, 0.5, size=(21, 3))
    sample = m.decode_hand(m.encode_hand(m.HandSample(t=1.0, seq=0, landmarks=landmarks)))
    expected = (landmarks[0] + landmarks[5] + landmarks[9] + landmarks[13] + landmarks[17]) / 5
    np.testing.assert_allclose(sample.point, expected, rtol=0, atol=1e-15)
    assert sample.p is None and len(sample.landmarks) == 21
    # the vectorised form agrees with the per-sample one
    batch = rng.uniform(-0.5, 0.5, size=(7, 21, 3))
    np.testing.assert_allclose(m.tracked_points(batch), [m.tracked_point(b) for b in batch], atol=1e-15)
    # a sender's own tracked point wins over the landmarks
    both = m.HandSample(t=1.0, seq=0, p=(1.0, 2.0, 3.0), landmarks=landmarks)
    assert both.point == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    "change, reason, field",
    [
        ({"p": _DROP}, "missing-field", "p"),
        ({"t": _DROP}, "missing-field", "t"),
        ({"t": None}, "missing-field", "t"),  # nil is absence
        ({"seq": _DROP}, "missing-field", "seq"),
        ({"t": True}, "bad-type", "t"),  # a bool is not a number
        ({"t": "12.5"}, "bad-type", "t"),
        ({"t": math.nan}, "not-finite", "t"),
        ({"t": -1.0}, "out-of-range", "t"),
        ({"seq": -1}, "out-of-range", "seq"),
        ({"seq": 7.0}, "bad-type", "seq"),  # a float is not a sequence number
        ({"seq": False}, "bad-type", "seq"),
        ({"p": [0.1, math.inf, 0.0]}, "not-finite", "p"),
        ({"p": [0.1, 0.2, math.nan]}, "not-finite", "p"),
        ({"p": [100.5, 0.0, 0.0]}, "out-of-range", "p"),
        ({"p": [0.1, 0.2]}, "bad-shape", "p"),
        ({"p": [[0.1, 0.2, 0.3]]}, "bad-shape", "p"),  # extra nesting
        ({"p": [0.1, [0.2], 0.3]}, "bad-shape", "p"),
        ({"p": [0.1, True, 0.3]}, "bad-type", "p"),
        ({"p": "0.1,0.2,0.3"}, "bad-type", "p"),
        ({"p": _DROP, "landmarks": [[0.0, 0.0, 0.0]] * 20}, "bad-shape", "landmarks"),
        ({"p": _DROP, "landmarks": [[0.0, 0.0]] * 21}, "bad-shape", "landmarks"),
        ({"p": _DROP, "landmarks": [[0.0, 0.0, 0.0]] * 20 + [[0.0, 0.0]]}, "bad-shape", "landmarks"),
        ({"conf": 1.5}, "out-of-range", "conf"),
        ({"conf": -0.1}, "out-of-range", "conf"),
        ({"frame": ""}, "bad-value", "frame"),
        ({"frame": 3}, "bad-type", "frame"),
        ({"reach": "begin"}, "bad-value", "reach"),
        ({"v": 2}, "unknown-version", "v"),
        ({"v": _DROP}, "missing-field", "v"),
        ({"v": True}, "bad-type", "v"),
        ({"kind": "gaze"}, "wrong-kind", "kind"),
        ({"kind": 1}, "bad-type", "kind"),
    ],
)
def test_hand_refusals(change, reason, field):
    refused(m.decode_hand, hand_wire(**change), reason, field)


def test_seq_spans_uint64_and_nothing_more():
    assert m.decode_hand(pack(hand_wire(seq=2**64 - 1))).seq == 2**64 - 1
    assert m.decode_hand(pack(hand_wire(seq=2**63))).seq == 2**63  # beyond int64 still fine
    with pytest.raises(OverflowError):  # msgpack itself cannot carry more than uint64
        pack(hand_wire(seq=2**64))
    with pytest.raises(m.MessageError, match="out-of-range"):
        m.HandSample(t=0.0, seq=2**64, p=(0, 0, 0))


def test_unknown_keys_are_ignored_and_order_does_not_matter():
    wire = hand_wire(future_field={"anything": [1, 2]}, another="x")
    shuffled = dict(reversed(list(wire.items())))
    assert m.decode_hand(pack(shuffled)) == m.decode_hand(pack(hand_wire()))


def test_payload_level_refusals():
    good = m.encode_hand(m.HandSample(t=0.0, seq=0, p=(0, 0, 0)))
    refused(m.decode_hand, b"", "malformed-msgpack")
    refused(m.decode_hand, b"\xc1", "malformed-msgpack")  # a never-used msgpack byte
    refused(m.decode_hand, good + b"\x00", "malformed-msgpack")  # trailing data
    refused(m.decode_hand, good[:-1], "malformed-msgpack")  # truncated
    refused(m.decode_hand, b"\x91" * 5000 + b"\x00", "malformed-msgpack")  # nesting past the stack
    refused(m.decode_hand, b"\xa2\xff\xfe", "malformed-msgpack")  # invalid UTF-8 in a str
    refused(m.decode_hand, pack([1, 2, 3]), "bad-type")
    refused(m.decode_hand, pack({1: 2, "v": 1}), "bad-type")
    refused(m.decode_hand, pack(msgpack.ExtType(5, b"xy")), "bad-type")
    refused(m.decode_hand, pack(hand_wire(p=msgpack.ExtType(1, b"abc"))), "bad-type", "p")
    refused(m.decode_hand, pack(hand_wire(filler="x" * m.MAX_BYTES["hand"])), "too-large")
    assert isinstance(m.decode_hand("not bytes"), m.DecodeError)
    assert m.decode_hand(None).reason == "bad-type"
    # any bytes-like payload is accepted
    assert m.decode_hand(bytearray(good)) == m.decode_hand(memoryview(good)) == m.decode_hand(good)


def test_constructors_refuse_what_decoders_refuse():
    with pytest.raises(m.MessageError) as error:
        m.HandSample(t=0.0, seq=0, p=(0.0, float("nan"), 0.0))
    assert (error.value.reason, error.value.field) == ("not-finite", "p")
    assert isinstance(error.value, ValueError)
    with pytest.raises(m.MessageError, match="missing-field"):
        m.HandSample(t=0.0, seq=0)
    with pytest.raises(m.MessageError, match="out-of-range"):
        m.HandSample(t=10**400, seq=0, p=(0, 0, 0))
    with pytest.raises(m.MessageError, match="bad-type"):
        m.HandSample(t=np.bool_(True), seq=0, p=(0, 0, 0))
    # numpy scalars and arrays are welcome on the Python side and come out as plain floats
    sample = m.HandSample(t=np.float32(1.5), seq=np.int64(2), p=np.array([0.1, 0.2, 0.3]))
    assert type(sample.t) is float and type(sample.seq) is int and type(sample.p[0]) is float
    assert m.decode_hand(m.encode_hand(sample)) == sample
    with pytest.raises(TypeError):
        m.encode_hand(m.GazeSample(t=0.0, seq=0, valid=False))


# --- gaze -----------------------------------------------------------------------------------------


def test_gaze_ray_is_normalised_and_invalid_samples_carry_no_coordinates():
    sample = m.GazeSample(t=1.0, seq=1, valid=True, origin=(0, 0, 1.6), dir=(0.0, 3.0, -4.0))
    assert sample.dir == pytest.approx((0.0, 0.6, -0.8), abs=1e-15)
    assert math.isclose(math.hypot(*sample.dir), 1.0, abs_tol=1e-15)
    again = m.decode_gaze(m.encode_gaze(sample))
    assert again == sample  # normalising a unit vector changes nothing
    blink = m.decode_gaze(pack({"v": 1, "kind": "gaze", "t": 1.0, "seq": 2, "valid": False,
                                "p": [-99999.0, math.nan, "junk"]}))
    assert blink == m.GazeSample(t=1.0, seq=2, valid=False)
    assert blink.p is None and blink.origin is None


@pytest.mark.parametrize(
    "change, reason, field",
    [
        ({"valid": _DROP}, "missing-field", "valid"),
        ({"valid": 1}, "bad-type", "valid"),
        ({"p": _DROP}, "missing-field", "p"),
        ({"p": _DROP, "origin": [0, 0, 0]}, "missing-field", "dir"),
        ({"p": _DROP, "dir": [0, 0, 1]}, "missing-field", "origin"),
        ({"origin": [0, 0, 0], "dir": [0, 0, 0]}, "out-of-range", "dir"),
        ({"origin": [0, 0, 0], "dir": [0, 0, 1e-12]}, "out-of-range", "dir"),
        ({"origin": [0, 0, 0], "dir": [0, math.nan, 1]}, "not-finite", "dir"),
        ({"p": [0, 0, 1e3]}, "out-of-range", "p"),
    ],
)
def test_gaze_refusals(change, reason, field):
    wire = {"v": 1, "kind": "gaze", "t": 1.0, "seq": 1, "valid": True, "p": [0.5, 0.2, 0.8]}
    wire.update(change)
    refused(m.decode_gaze, {k: v for k, v in wire.items() if v is not _DROP}, reason, field)


# --- goal sets ------------------------------------------------------------------------------------


def test_goal_set_round_trip_and_dataset_view():
    msg = m.GoalSetMsg(t=0.0, seq=0, name="table", ids=("red", "green"), positions=[[0.5, 0.1, 0.0], [0.5, -0.1, 0.0]])
    decoded = m.decode_goal_set(m.encode_goal_set(msg))
    assert decoded == msg
    goals = decoded.to_goal_set()
    assert goals.ids == ("red", "green") and goals.positions.shape == (2, 3)
    assert m.GoalSetMsg.from_goal_set(goals, t=0.0, seq=0) == msg


@pytest.mark.parametrize(
    "change, reason, field",
    [
        ({"ids": ["a", "a"], "positions": [[0, 0, 0], [1, 0, 0]]}, "bad-value", "ids"),
        ({"ids": [], "positions": []}, "out-of-range", "ids"),
        ({"ids": [f"g{i}" for i in range(1001)], "positions": [[0, 0, 0]] * 1001}, "out-of-range", "ids"),
        ({"ids": ["a", 2]}, "bad-type", "ids"),
        ({"ids": "a"}, "bad-type", "ids"),
        ({"positions": [[0, 0, 0]]}, "bad-shape", "positions"),
        ({"name": "a/b"}, "bad-value", "name"),
        ({"name": "@x"}, "bad-value", "name"),
        ({"name": _DROP}, "missing-field", "name"),
    ],
)
def test_goal_set_refusals(change, reason, field):
    wire = {"v": 1, "kind": "goals", "t": 0.0, "seq": 0, "name": "table", "ids": ["a", "b"],
            "positions": [[0.5, 0.1, 0.0], [0.5, -0.1, 0.0]]}
    wire.update(change)
    refused(m.decode_goal_set, {k: v for k, v in wire.items() if v is not _DROP}, reason, field)


# --- prediction and belief ------------------------------------------------------------------------


def test_prediction_round_trip_keeps_every_bit_and_decodes_without_copying():
    pred = make_prediction()
    data = m.encode_prediction(pred)
    wire = msgpack.unpackb(data)
    assert list(wire) == ["v", "kind", "t", "seq", "subject", "goal_set", "ids", "prob", "map",
                          "entropy", "state", "forecast", "proc_us", "overrun", "stamp"]
    assert set(wire["forecast"]["mean"]) == {"dtype", "shape", "data"}
    decoded = m.decode_prediction(data)
    assert isinstance(decoded, m.Prediction) and decoded == pred
    np.testing.assert_array_equal(decoded.forecast.cov, pred.forecast.cov)
    assert not decoded.forecast.mean.flags.writeable and not decoded.prob.flags.writeable
    assert not decoded.forecast.mean.flags.owndata  # a view of the payload bytes
    assert math.isclose(decoded.prob.sum(), 1.0, abs_tol=1e-12)
    assert m.encode_prediction(decoded) == data  # deterministic


def test_array_map_is_little_endian_c_order_readable_without_numpy():
    mean = np.arange(2 * 1 * 3, dtype=np.float64).reshape(2, 1, 3) / 10
    forecast = m.Forecast(dt=0.1, mean=mean, mixture=mean[0])
    wire = msgpack.unpackb(m.encode_prediction(make_prediction(G=2, S=1, forecast=forecast)))
    block = wire["forecast"]["mean"]
    assert block["dtype"] == "f8" and block["shape"] == [2, 1, 3]
    assert struct.unpack("<6d", block["data"]) == tuple(mean.ravel().tolist())
    assert "cov" not in wire["forecast"]
    # f4 on request, read back as float64 within float32 precision
    small = m.decode_prediction(m.encode_prediction(make_prediction(), dtype="f4"))
    np.testing.assert_allclose(small.forecast.mean, make_prediction().forecast.mean, rtol=1e-6, atol=1e-7)
    assert small.forecast.mean.dtype == np.float64


def test_forecast_arrays_may_come_as_nested_lists():
    pred = make_prediction(cov=False)
    wire = msgpack.unpackb(m.encode_prediction(pred))
    wire["forecast"]["mean"] = pred.forecast.mean.tolist()
    wire["forecast"]["mixture"] = pred.forecast.mixture.tolist()
    assert m.decode_prediction(pack(wire)) == pred


def _prediction_wire(**change):
    wire = msgpack.unpackb(m.encode_prediction(make_prediction()))
    for dotted, value in change.items():
        target = wire
        *path, last = dotted.split("__")
        for part in path:
            target = target[part]
        if value is _DROP:
            del target[last]
        else:
            target[last] = value
    return wire


@pytest.mark.parametrize(
    "change, reason, field",
    [
        ({"prob": [0.25, 0.25, 0.25, 0.2]}, "bad-value", "prob"),
        ({"prob": [1.25, -0.25, 0.0, 0.0]}, "out-of-range", "prob"),
        ({"prob": [0.5, 0.5, -0.0001, 0.0001]}, "out-of-range", "prob"),
        ({"prob": [0.5, 0.5, 0.0]}, "bad-shape", "prob"),
        ({"prob": [0.5, 0.5, math.nan, 0.0]}, "not-finite", "prob"),
        ({"map": "nope"}, "bad-value", "map"),
        ({"entropy": 0.01}, "bad-value", "entropy"),
        ({"entropy": 5.0}, "out-of-range", "entropy"),
        ({"state": "running"}, "bad-value", "state"),
        ({"subject": "goals"}, "bad-value", "subject"),
        ({"subject": "a b"}, "bad-value", "subject"),
        ({"overrun": 0}, "bad-type", "overrun"),
        ({"proc_us": -1.0}, "out-of-range", "proc_us"),
        ({"stamp": _DROP}, "missing-field", "stamp"),
        ({"forecast__dt": 0.0}, "out-of-range", "forecast.dt"),
        ({"forecast__mixture": _DROP}, "missing-field", "forecast.mixture"),
        ({"forecast__mean__dtype": "f2"}, "bad-value", "forecast.mean.dtype"),
        ({"forecast__mean__dtype": _DROP}, "missing-field", "forecast.mean.dtype"),
        ({"forecast__mean__data": b"\x00" * 8}, "bad-shape", "forecast.mean"),
        ({"forecast__mean__data": "text"}, "bad-type", "forecast.mean.data"),
        ({"forecast__mean__shape": [4, 6]}, "bad-shape", "forecast.mean"),
        ({"forecast__mean__shape": [4, 6, True]}, "bad-type", "forecast.mean.shape"),
        ({"forecast__mean__shape": [3, 8, 3]}, "bad-shape", "forecast.mixture"),  # same bytes, other S
        ({"forecast__cov": _DROP, "forecast__mean__shape": [3, 6, 3],
          "forecast__mean__data": struct.pack("<54d", *([0.0] * 54))}, "bad-shape", "forecast.mean"),  # G=3 of 4
        ({"forecast__mean__shape": [4, 3, 6]}, "bad-shape", "forecast.mean"),
        ({"forecast__mean__data": struct.pack("<72d", *([math.nan] * 72))}, "not-finite", "forecast.mean"),
        ({"forecast__mean__data": struct.pack("<72d", *([500.0] * 72))}, "out-of-range", "forecast.mean"),
        ({"forecast__cov__data": struct.pack("<216d", *([0.0, 1.0, 0.0] + [0.0] * 6) * 24)},
         "bad-value", "forecast.cov"),
        ({"forecast__cov__data": struct.pack("<216d", *([-1.0] + [0.0] * 8) * 24)}, "bad-value", "forecast.cov"),
        ({"forecast": [1, 2]}, "bad-type", "forecast"),
    ],
)
def test_prediction_refusals(change, reason, field):
    refused(m.decode_prediction, _prediction_wire(**change), reason, field)


def test_prediction_map_must_be_an_arg_max_and_ties_are_allowed():
    ids = ("a", "b")
    fields = dict(t=0.0, seq=0, subject="s", goal_set="g", ids=ids, prob=[0.5, 0.5], entropy=math.log(2),
                  state="idle", proc_us=1.0, overrun=False, stamp=0.0)
    assert m.Prediction(map="b", **fields).map == "b"
    with pytest.raises(m.MessageError, match="most probable"):
        m.Prediction(map="a", **{**fields, "prob": [0.25, 0.75], "entropy": m.entropy_nats([0.25, 0.75])})


def test_prediction_too_large_to_send_is_refused_by_the_encoder():
    G, S = 1000, 1000
    prob = np.full(G, 1.0 / G)
    forecast = m.Forecast(dt=0.01, mean=np.zeros((G, S, 3)), mixture=np.zeros((S, 3)))
    pred = m.Prediction(t=0.0, seq=0, subject="s", goal_set="g", ids=[f"g{i}" for i in range(G)], prob=prob,
                        map="g0", entropy=math.log(G), state="reaching", forecast=forecast, proc_us=1.0,
                        overrun=False, stamp=0.0)
    with pytest.raises(m.MessageError, match="too-large"):
        m.encode_prediction(pred)
    assert len(m.encode_prediction(pred, dtype="f4")) <= m.MAX_BYTES["prediction"]


def test_belief_adds_steps_and_consistent_log_probabilities():
    belief = make_prediction(cls=m.Belief)
    data = m.encode_belief(belief)
    assert list(msgpack.unpackb(data))[-2:] == ["steps", "log_prob"]
    assert m.decode_belief(data) == belief
    assert isinstance(m.decode_prediction(data), m.DecodeError)  # a belief is not a prediction
    wire = msgpack.unpackb(data)
    wire["log_prob"] = [0.0] * 4
    refused(m.decode_belief, wire, "bad-value", "log_prob")
    wire["log_prob"] = [0.5] * 4
    refused(m.decode_belief, wire, "out-of-range", "log_prob")
    del wire["steps"]
    refused(m.decode_belief, wire, "missing-field", "steps")


# --- status, errors, robot ------------------------------------------------------------------------


def make_status(**change):
    fields = dict(t=5.0, seq=2, daemon="d1", uptime_s=5.0, samples=600, predictions=598, malformed=1,
                  overruns=0, drops=1, gaps=2, out_of_order=1, errors={"not-finite": 1, "bad-type": 2},
                  subjects=("alice", "bob"), latency_us={"p50": 150.0, "p99": 420.0, "max": 900.0},
                  model={"kind": "inverse-lqr", "goals": 4, "dt": 0.05, "gaze": True})
    fields.update(change)
    return m.Status(**fields)


def test_status_round_trip_with_sorted_maps():
    status = make_status()
    assert list(status.errors) == ["bad-type", "not-finite"]  # deterministic bytes
    assert m.decode_status(m.encode_status(status)) == status
    for change, reason in [
        ({"latency_us": {"p50": 1.0, "p99": 2.0}}, "missing-field"),
        ({"errors": {"Bad Reason": 1}}, "bad-value"),
        ({"errors": {"x": -1}}, "out-of-range"),
        ({"subjects": ["ok", "@bad"]}, "bad-value"),
        ({"model": {"weights": [1.0, 2.0]}}, "bad-type"),
        ({"samples": 1.5}, "bad-type"),
    ]:
        with pytest.raises(m.MessageError) as error:
            make_status(**change)
        assert error.value.reason == reason, change


def test_error_report_round_trip_and_rules():
    report = m.ErrorReport(t=1.0, seq=3, reason="not-finite", field="p", key="intentd/alice/hand",
                           detail="nan is not finite", count=4)
    assert m.decode_error(m.encode_error(report)) == report
    bare = m.ErrorReport(t=1.0, seq=3, reason="malformed-msgpack", key="intentd/alice/hand", detail="", count=1)
    assert "field" not in msgpack.unpackb(m.encode_error(bare))
    with pytest.raises(m.MessageError, match="out-of-range"):
        m.ErrorReport(t=1.0, seq=3, reason="x", key="k", detail="", count=0)


def test_robot_state_and_event_round_trip():
    state = m.RobotState(t=2.0, seq=9, joints=np.linspace(-1, 1, 7), gripper=0.04, holding=False,
                         phase="approach", takeover=(0.5, 0.0, 0.9))
    assert m.decode_robot_state(m.encode_robot_state(state)) == state
    assert isinstance(state.joints, tuple) and len(state.joints) == 7
    event = m.RobotEvent(t=2.0, seq=10, event="takeover", goal="red", p=(0.5, 0.1, 0.9), time=2.4)
    assert m.decode_robot_event(m.encode_robot_event(event)) == event
    refused(m.decode_robot_event, {**m.to_dict(event), "event": "wave"}, "bad-value", "event")
    refused(m.decode_robot_state, {**m.to_dict(state), "joints": [0.0] * 65}, "out-of-range", "joints")
    refused(m.decode_robot_state, {**m.to_dict(state), "joints": []}, "bad-shape", "joints")


def test_decode_any_dispatches_on_kind():
    for message in (m.HandSample(t=0.0, seq=0, p=(0, 0, 0)), make_status(), make_prediction(cls=m.Belief)):
        assert m.decode_any(m.encode(message)) == message
    refused(m.decode_any, {"v": 1, "kind": "teleport", "t": 0.0, "seq": 0}, "unknown-kind", "kind")
    refused(m.decode_any, pack(hand_wire(filler="x" * m.MAX_BYTES["hand"])), "too-large")
    assert set(m.DECODERS) == set(m.MESSAGE_TYPES) == set(m.MAX_BYTES)


# --- over a real Zenoh session --------------------------------------------------------------------


def test_a_hand_sample_crosses_zenoh_and_is_routed_by_its_key(tmp_path):
    import zenoh

    socket = f"unixsock-stream/{tmp_path / 'z.sock'}"

    def config(listen: bool):
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("transport/shared_memory/enabled", "false")
        cfg.insert_json5("listen/endpoints" if listen else "connect/endpoints", f'["{socket}"]')
        if not listen:
            cfg.insert_json5("listen/endpoints", "[]")
        return cfg

    sample = m.HandSample(t=time.time(), seq=1, p=(0.4, 0.0, 0.8), reach="start")
    with zenoh.open(config(True)) as daemon_side, zenoh.open(config(False)) as sender:
        sub = daemon_side.declare_subscriber(keys.hand_selector("intentd"), zenoh.handlers.FifoChannel(16))
        pub = sender.declare_publisher(keys.hand_key("intentd", "alice"), encoding=m.ENCODING)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        pub.put(m.encode_hand(sample))
        received = sub.recv()
        assert keys.parse_subject("intentd", str(received.key_expr), "hand") == "alice"
        assert str(received.encoding) == m.ENCODING
        assert m.decode_hand(received.payload.to_bytes()) == sample


def test_protocol_md_client_snippet_runs_against_a_responder(tmp_path):
    """The PROTOCOL.md client (zenoh and msgpack only) in its own process, answered by a stand-in
    daemon that decodes each hand sample and publishes a prediction with a forecast."""
    import re
    import subprocess
    import sys
    import threading
    from pathlib import Path

    import zenoh

    text = (Path(__file__).resolve().parents[1] / "protocol" / "PROTOCOL.md").read_text()
    snippet = re.search(r"<!-- snippet client -->\s*```python\n(.*?)```", text, re.S)[1]
    socket = f"unixsock-stream/{tmp_path / 'd.sock'}"
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("listen/endpoints", f'["{socket}"]')
    stop = threading.Event()
    refusals = []

    with zenoh.open(cfg) as session:
        hands = session.declare_subscriber(keys.hand_selector("intentd"), zenoh.handlers.FifoChannel(256))
        out = session.declare_publisher(keys.prediction_key("intentd", "alice"), encoding=m.ENCODING)

        def respond():
            while not stop.is_set():
                sample = hands.try_recv()
                if sample is None:
                    time.sleep(0.002)
                    continue
                hand = m.decode_hand(sample.payload.to_bytes())
                if isinstance(hand, m.DecodeError):
                    refusals.append(hand)
                    continue
                deadline = time.monotonic() + 10
                while not out.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.005)
                pred = make_prediction(G=3, S=5, t=hand.t, seq=hand.seq)
                out.put(m.encode_prediction(pred))

        responder = threading.Thread(target=respond, daemon=True)
        responder.start()
        try:
            run = subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, timeout=60,
                                 env={"INTENTD_ZENOH": socket, "PATH": "/usr/bin:/bin"})
        finally:
            stop.set()
            responder.join(timeout=5)
    assert run.returncode == 0, run.stderr
    assert refusals == []
    lines = run.stdout.strip().splitlines()
    assert lines[-1] == "30 predictions", run.stdout
    assert lines[0].startswith("seq 0: reaching map=") and "forecast (5, 3)" in lines[0]


# --- the producer's fast path ---------------------------------------------------------------------


def _fields(pred: m.Prediction) -> dict:
    return dict(t=pred.t, seq=pred.seq, subject=pred.subject, goal_set=pred.goal_set, ids=pred.ids,
                prob=pred.prob, state=pred.state, forecast=pred.forecast, proc_us=pred.proc_us,
                overrun=pred.overrun, stamp=pred.stamp)


@pytest.mark.parametrize("G, S, cov, seed", [(1, 1, False, 0), (4, 6, True, 1), (10, 30, False, 2), (37, 3, True, 3)])
def test_fast_encoder_writes_the_bytes_of_the_validated_encoder(G, S, cov, seed):
    pred = make_prediction(G=G, S=S, cov=cov, seed=seed)
    for dtype in ("f8", "f4"):
        assert m.encode_prediction_fast(pred, dtype=dtype) == m.encode_prediction(pred, dtype=dtype)
    idle = make_prediction(G=G, S=S, seed=seed, forecast=None, state="idle")
    assert m.encode_prediction_fast(idle) == m.encode_prediction(idle)
    with pytest.raises(TypeError):
        m.encode_prediction_fast(make_prediction(cls=m.Belief))  # a belief keeps its own encoder
    with pytest.raises(ValueError):
        m.encode_prediction_fast(pred, dtype="f2")


@pytest.mark.parametrize("G, S, cov, seed", [(1, 1, False, 0), (4, 6, True, 1), (10, 30, False, 2), (37, 3, True, 3)])
def test_prediction_template_writes_the_bytes_of_the_validated_encoder(G, S, cov, seed):
    """Answers built from one template equal the validated encoding of the same prediction with
    the five per-sample fields replaced, byte for byte, over the edges of their ranges."""
    import dataclasses

    rng = np.random.default_rng(seed)
    per_sample = [dict(t=0.0, seq=0, proc_us=0.0, overrun=False, stamp=0.0),
                  dict(t=m.MAX_TIME_S, seq=m.MAX_SEQ, proc_us=m.MAX_PROC_US, overrun=True, stamp=m.MAX_TIME_S),
                  dict(t=5, seq=127, proc_us=3, overrun=False, stamp=7),  # integers where floats go
                  *[dict(t=1.0, seq=n, proc_us=1.0, overrun=False, stamp=1.0)  # each integer width's edges
                    for n in (128, 255, 256, 2**16 - 1, 2**16, 2**32 - 1, 2**32)],
                  *[dict(t=float(rng.uniform(0, 1e6)), seq=int(rng.integers(0, 2**40)), proc_us=float(rng.uniform(0, 5e3)),
                         overrun=bool(rng.integers(2)), stamp=float(rng.uniform(0, 2e9))) for _ in range(20)]]
    for pred in (make_prediction(G=G, S=S, cov=cov, seed=seed),
                 make_prediction(G=G, S=S, seed=seed, forecast=None, state="idle")):
        for dtype in ("f8", "f4"):
            template = m.PredictionTemplate(pred, dtype=dtype)
            for fields in per_sample:
                expected = m.encode_prediction(dataclasses.replace(pred, **fields), dtype=dtype)
                assert template.encode(**fields) == expected


@pytest.mark.parametrize("field, value, reason", [
    ("t", math.nan, "not-finite"), ("t", -1.0, "out-of-range"), ("t", "1", "bad-type"),
    ("stamp", math.inf, "not-finite"), ("proc_us", 2e9, "out-of-range"), ("seq", -1, "out-of-range"),
    ("seq", 2**64, "out-of-range"), ("seq", 1.0, "bad-type"), ("seq", True, "bad-type"), ("overrun", 1, "bad-type"),
])
def test_prediction_template_checks_the_per_sample_fields(field, value, reason):
    template = m.PredictionTemplate(make_prediction())
    fields = dict(t=1.0, seq=1, proc_us=1.0, overrun=False, stamp=1.0) | {field: value}
    with pytest.raises(m.MessageError) as err:
        template.encode(**fields)
    assert (err.value.reason, err.value.field) == (reason, field)
    with pytest.raises(TypeError):
        m.PredictionTemplate(make_prediction(cls=m.Belief))


def test_trusted_prediction_equals_the_validated_one_and_derives_map_and_entropy():
    for seed in range(20):
        rng = np.random.default_rng(seed)
        G = int(rng.integers(1, 12))
        prob = rng.dirichlet(np.full(G, 0.3))
        if seed % 4 == 0:
            prob[rng.integers(G)] = 0.0  # exact zeros: 0 log 0 = 0
            prob /= prob.sum()
        pred = make_prediction(G=G, S=4, seed=seed, prob=prob, map=f"g{int(np.argmax(prob))}",
                               entropy=m.entropy_nats(prob),
                               forecast=m.Forecast(dt=0.05, mean=np.zeros((G, 4, 3)), mixture=np.zeros((4, 3))))
        fast = m.Prediction.trusted(**_fields(pred))
        assert fast.map == pred.map and abs(fast.entropy - m.entropy_nats(prob)) <= 1e-12
        # every other field, arrays included, is the validated constructor's
        assert type(fast) is m.Prediction and fast == dataclasses_replace(pred, entropy=fast.entropy)
        assert not fast.prob.flags.writeable
        assert m.decode_prediction(m.encode_prediction_fast(fast)) == fast
        # the fast bytes are what the validated encoder writes for the same message
        assert m.encode_prediction_fast(fast) == m.encode_prediction(m.Prediction(**{**_fields(fast),
                                                                                      "map": fast.map,
                                                                                      "entropy": fast.entropy}))


@pytest.mark.parametrize("prob, reason", [
    ([0.5, 0.5, 0.1], "bad-value"),  # sums to 1.1
    ([0.6, 0.5, -0.1], "out-of-range"),
    ([1.5, -0.5, 0.0], "out-of-range"),
    ([0.5, 0.5, math.nan], "not-finite"),
    ([0.5, math.inf, 0.0], "not-finite"),
    ([0.5, 0.5], "bad-shape"),
])
def test_trusted_prediction_still_checks_the_probabilities(prob, reason):
    fields = _fields(make_prediction(G=3, S=2, forecast=None))
    with pytest.raises(m.MessageError) as error:
        m.Prediction.trusted(**{**fields, "prob": np.array(prob)})
    assert error.value.reason == reason and error.value.field == "prob"
    with pytest.raises(m.MessageError) as validated:  # the same verdict as the constructor's
        m.Prediction(**{**fields, "prob": np.array(prob), "map": "g0", "entropy": 0.0})
    assert validated.value.reason == reason
    with pytest.raises(TypeError):
        m.Belief.trusted(**fields)


def test_reweighted_forecast_shares_paths_and_checks_only_the_new_mixture():
    pred = make_prediction(G=4, S=6, cov=True)
    base = pred.forecast
    prob = np.array([0.1, 0.2, 0.3, 0.4])
    mixture = np.einsum("g,gsi->si", prob, base.mean)
    again = base.reweighted(mixture)
    assert again == m.Forecast(dt=base.dt, mean=base.mean, cov=base.cov, mixture=mixture)
    assert again.mean is base.mean and again.cov is base.cov and not again.mixture.flags.writeable
    # the encoded paths are shared, and the bytes are the validated encoder's
    first = m.encode_prediction_fast(pred)
    later = dataclasses_replace(pred, forecast=again)
    assert m.encode_prediction_fast(later) == m.encode_prediction(later)
    assert base.__dict__["_wire_parts"] is again.__dict__["_wire_parts"]
    assert m.decode_prediction(first) == pred
    far = base.reweighted(np.full((6, 3), 99.0))  # spread wider than the bound in total, each within it
    assert float(far.mixture.max()) == 99.0
    for bad, reason in [(np.full((6, 3), 500.0), "out-of-range"), (np.eye(6, 3) * 100.5, "out-of-range"), (np.full((6, 3), math.nan), "not-finite"),
                        (np.zeros((5, 3)), "bad-shape")]:
        with pytest.raises(m.MessageError) as error:
            base.reweighted(bad)
        assert error.value.reason == reason and error.value.field == "forecast.mixture"


def dataclasses_replace(pred, **change):
    import dataclasses

    return dataclasses.replace(pred, **change)
