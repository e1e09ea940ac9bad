"""Property-based fuzzing of a running daemon's inputs (hypothesis, bounded).

Whatever arrives on the hand, gaze and goal-set keys -- random bytes, msgpack of the wrong shape,
NaN, infinities, absurd magnitudes, out-of-order and jumping clocks, floods -- the daemon must not
crash, and every input must be accounted for: the status counters add up to what was sent.
"""
from __future__ import annotations

import math
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir, write_random_model

PREFIX = "fuzz"
SUBJECTS = ("s1", "s2", "s3")

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e300, -1e300, 1e-320, 1e11, 1e12]),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
)
scalars = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=8), st.binary(max_size=8))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4), max_leaves=8)
vec3 = st.lists(numbers, min_size=0, max_size=4)

wire_hand = st.fixed_dictionaries(
    {"v": st.sampled_from([1, 1, 1, 2, "1"]), "kind": st.sampled_from(["hand", "hand", "gaze", "x"]),
     "t": numbers, "seq": st.one_of(st.integers(min_value=-5, max_value=2**64), numbers)},
    optional={"p": st.one_of(vec3, values), "reach": st.sampled_from(["start", "end", "middle", 3]),
              "landmarks": values, "conf": numbers},
)
wire_gaze = st.fixed_dictionaries(
    {"v": st.just(1), "kind": st.just("gaze"), "t": numbers, "seq": st.integers(min_value=0, max_value=100)},
    optional={"valid": st.one_of(st.booleans(), scalars), "p": vec3, "origin": vec3, "dir": vec3},
)
wire_goals = st.fixed_dictionaries(
    {"v": st.just(1), "kind": st.just("goals"), "t": numbers, "seq": st.integers(min_value=0, max_value=100),
     "name": st.sampled_from(["table", "shelf", "bad name", "", "x" * 70]),
     "ids": st.one_of(st.lists(st.text(min_size=1, max_size=3), min_size=0, max_size=4), values),
     "positions": st.one_of(st.lists(vec3, max_size=4), values)},
)


@st.composite
def valid_hand(draw):
    """Well-formed hand samples with times that go back, repeat and jump."""
    t = draw(st.sampled_from([50.0, 50.01, 50.02, 49.0, 10.0, 1e5])) + draw(st.floats(0, 0.05))
    p = draw(st.lists(st.floats(-2, 2), min_size=3, max_size=3))
    reach = draw(st.sampled_from([None, None, None, "start", "end"]))
    return m.encode_hand(m.HandSample(t=t, seq=draw(st.integers(0, 50)), p=tuple(p), reach=reach))


def packed(strategy):
    return strategy.map(lambda d: msgpack.packb(d, use_bin_type=True))


hand_payloads = st.one_of(st.binary(max_size=64), packed(wire_hand), valid_hand(), packed(values))
inputs = st.one_of(
    st.tuples(st.just("hand"), st.sampled_from(SUBJECTS), hand_payloads),
    st.tuples(st.just("gaze"), st.sampled_from(SUBJECTS), st.one_of(packed(wire_gaze), st.binary(max_size=32))),
    st.tuples(st.just("goals"), st.sampled_from(SUBJECTS), packed(wire_goals)),
    st.tuples(st.just("goal_set"), st.sampled_from(["table", "shelf"]), packed(wire_goals)),
)


def key_of(kind: str, name: str) -> str:
    if kind == "goal_set":
        return keys.goal_set_key(PREFIX, name)
    return keys.subject_key(PREFIX, name, kind)


class Fuzzer:
    def __init__(self, endpoint: str):
        self.session = zenoh.open(client_config([endpoint]))
        self.pubs: dict[str, object] = {}
        self.sent = 0

    def put(self, key: str, payload: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.005)
            assert pub.matching_status.matching, key
        pub.put(payload)
        self.sent += 1

    def status(self) -> m.Status:
        replies = list(self.session.get(keys.status_key(PREFIX, "fz"), timeout=5))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        status = m.decode_status(replies[0].ok.payload.to_bytes())
        assert isinstance(status, m.Status), status
        return status

    def settled(self, timeout: float = 15.0) -> m.Status:
        """The status once every input sent has been received or counted as dropped."""
        deadline = time.monotonic() + timeout
        while True:
            status = self.status()
            if status.samples + status.drops >= self.sent or time.monotonic() > deadline:
                return status
            time.sleep(0.02)


@pytest.fixture(scope="module")
def daemon():
    work = short_tempdir("intentd-fuzz-")
    model = write_random_model(work / "model.json", dt=1 / 60)
    endpoint = f"unixsock-stream/{work}/fuzz.sock"
    config = work / "fuzz.toml"
    config.write_text(f'[daemon]\nmodel = "{model}"\nid = "fz"\nprefix = "{PREFIX}"\nqueue_capacity = 256\n'
                      '[goal_sets.table]\nids = ["a", "b", "c"]\npositions = [[0.4, 0.2, 0], [0.5, 0, 0], [0.4, -0.2, 0]]\n')
    proc = DaemonProcess(["--config", str(config), "--listen", endpoint], work, watchdog_usec=1_000_000)
    proc.wait_ready()
    fuzzer = Fuzzer(endpoint)
    try:
        yield proc, fuzzer
    finally:
        fuzzer.session.close()
        rc = proc.stop()
        for child in sorted(work.rglob("*"), reverse=True):
            child.unlink() if not child.is_dir() else child.rmdir()
        work.rmdir()
    assert rc == 0


def check_accounts(proc, status: m.Status, sent: int) -> None:
    assert proc.proc.poll() is None, proc.log()
    assert status.samples + status.drops == sent  # nothing lost without a count
    # a sample that jumped the clock is held until the next sample of its stream decides
    assert (status.model["runtime.accepted"] + status.model["runtime.refused"] + status.model["runtime.held"]
            == status.samples)
    decoder_reasons = sum(n for reason, n in status.errors.items() if reason in m.REASONS)
    assert status.malformed == decoder_reasons
    assert "internal-error" not in status.errors, status.errors
    assert status.out_of_order == status.errors.get("out-of-order", 0)


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(batch=st.lists(inputs, min_size=1, max_size=25))
def test_fuzzed_inputs_never_crash_and_are_all_counted(daemon, batch):
    proc, fuzzer = daemon
    for kind, name, payload in batch:
        fuzzer.put(key_of(kind, name), payload)
    check_accounts(proc, fuzzer.settled(), fuzzer.sent)


def test_a_flood_is_counted_and_valid_input_still_flows(daemon):
    proc, fuzzer = daemon
    key = keys.hand_key(PREFIX, "s1")
    before = fuzzer.status()
    for i in range(5000):  # far more than the 256-item inbox holds at once
        fuzzer.put(key, b"\x92\x01" if i % 2 else msgpack.packb({"v": 1, "kind": "hand", "t": math.nan, "seq": i}))
    status = fuzzer.settled(timeout=30)
    check_accounts(proc, status, fuzzer.sent)
    # every flooded payload is malformed: each one was refused with a reason, or dropped
    assert (status.malformed - before.malformed) + (status.drops - before.drops) == 5000
    # afterwards an ordinary reach is served
    got = []
    sub = fuzzer.session.declare_subscriber(keys.prediction_key(PREFIX, "s2"),
                                            lambda s: got.append(m.decode_prediction(s.payload.to_bytes())))
    fuzzer.status()  # a round trip: the subscription has reached the daemon
    t0 = 5e4
    for i in range(30):
        p = (0.1 + 0.01 * i, 0.0, 0.2)
        fuzzer.put(keys.hand_key(PREFIX, "s2"), m.encode_hand(m.HandSample(t=t0 + i / 60, seq=i, p=p,
                                                                             reach="start" if i == 0 else None)))
    deadline = time.monotonic() + 10
    while len([g for g in got if g.state == "reaching" and g.t >= t0]) < 30 and time.monotonic() < deadline:
        time.sleep(0.02)
    sub.undeclare()
    answered = [g for g in got if g.state == "reaching" and g.t >= t0]
    assert len(answered) == 30
    assert all(isinstance(g, m.Prediction) and abs(float(np.sum(g.prob)) - 1.0) < 1e-9 for g in answered)
