"""The [ros2] output: bytes, key, attachment and type hash against independent implementations.

- CDR and RIHS01 type hashes: ``rosbags`` (its own CDR serialiser and REP-2016 hasher, fed the
  shipped ``.msg`` files); rosbags' hash of ``std_msgs/msg/String`` is first held to the value in
  rmw_zenoh's design document, so the reference is itself checked;
- the key expression and names: ``pamoja-ros2`` (its rmw_zenoh key assembly), and the design
  document's examples;
- the attachment: Zenoh's own serializer (``zenoh.ext.z_serialize``) of (int64, int64, bytes), the
  layout rmw_zenoh writes with zenoh-cpp's serializer;
- end to end: a daemon with ``[ros2] enabled`` in its own process, a Zenoh session here that
  subscribes to the rmw_zenoh key and the ``@ros2_lv`` liveliness space.

No ROS 2 runs here: what a ROS 2 node makes of these bytes is not tested (README says so).
"""
from __future__ import annotations

import shutil
import threading
import time
import msgpack
import numpy as np
import pytest
import zenoh
import zenoh.ext

from intentd.daemon.config import ConfigError, default_config_text, load_config, parse_config
from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.protocol import ros2_msgs as r
from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir


STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # rmw_zenoh design.md


@pytest.fixture(scope="module")
def store(ros2_typestore):
    return ros2_typestore


def test_type_hashes_match_rosbags(store):
    assert store.hash_rihs01("std_msgs/msg/String") == STRING_HASH  # the reference agrees with rmw_zenoh
    for name in (r.PREDICTION_TYPE, r.FORECAST_TYPE, "std_msgs/msg/Header", "geometry_msgs/msg/Point",
                 "builtin_interfaces/msg/Time"):
        assert r.type_hash(name) == store.hash_rihs01(name), name
    assert r.type_hash(r.PREDICTION_TYPE) != r.type_hash(r.FORECAST_TYPE)


def test_shipped_msg_files_are_the_fields_the_encoder_writes(store):
    """The .msg files, parsed by rosbags, declare exactly ``FIELDS`` (names, types, order)."""
    for type_name in (r.PREDICTION_TYPE, r.FORECAST_TYPE):
        _, fields = store.fielddefs[type_name]
        got = []
        for name, (node, desc) in fields:
            seq = node.name == "SEQUENCE"  # (SEQUENCE, ((element node, element desc), bound))
            if seq:
                (node, desc), bound = desc
                assert bound == 0  # unbounded
            # (NAME, "pkg/msg/Type") or (BASE, ("float64", string bound))
            got.append((name, desc if node.name == "NAME" else desc[0], seq))
        assert got == r.FIELDS[type_name], type_name


def _prediction(with_forecast: bool, cov: bool = False, G: int = 3, S: int = 4, seed: int = 0, ids=None):
    rng = np.random.default_rng(seed)
    prob = rng.dirichlet(np.ones(G))
    ids = ids or tuple(f"g{i}" for i in range(G))
    forecast = None
    if with_forecast:
        mean = rng.normal(size=(G, S, 3))
        c = None
        if cov:
            a = rng.normal(size=(G, S, 3, 3))
            c = a @ np.swapaxes(a, -1, -2)
        forecast = m.Forecast(dt=0.05, mean=mean, mixture=np.einsum("g,gsk->sk", prob, mean), cov=c)
    return m.Prediction(t=12.5, seq=7, subject="alice", goal_set="table", ids=ids, prob=prob,
                        map=ids[int(np.argmax(prob))], entropy=m.entropy_nats(prob), state="reaching",
                        forecast=forecast, proc_us=212.0, overrun=False, stamp=1700000000.123456789)


def _rosbags_message(store, wire: dict, frame_id: str):
    T = store.types
    stamp_ns = int(round(wire["stamp"] * 1e9))
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)
    f = wire.get("forecast")
    Point = T["geometry_msgs/msg/Point"]
    if f is None:
        forecast = T[r.FORECAST_TYPE](dt=0.0, goals=0, steps=0, mean=np.empty(0), cov=np.empty(0), mixture=[])
    else:
        mean = r._array(f["mean"])
        mix = r._array(f["mixture"])
        cov = np.empty(0) if f.get("cov") is None else r._array(f["cov"]).ravel()
        forecast = T[r.FORECAST_TYPE](dt=f["dt"], goals=mean.shape[0], steps=mean.shape[1], mean=mean.ravel(),
                                      cov=cov, mixture=[Point(x=p[0], y=p[1], z=p[2]) for p in mix])
    return T[r.PREDICTION_TYPE](
        header=header, subject=wire["subject"], goal_set=wire["goal_set"], t=wire["t"], seq=wire["seq"],
        ids=list(wire["ids"]), prob=np.asarray(wire["prob"], dtype=float), map=wire["map"], entropy=wire["entropy"],
        state=wire["state"], proc_us=wire["proc_us"], overrun=wire["overrun"], has_forecast=f is not None,
        forecast=forecast)


@pytest.mark.parametrize("case", [
    dict(with_forecast=False),
    dict(with_forecast=True),
    dict(with_forecast=True, cov=True, G=2, S=5),
    dict(with_forecast=True, G=1, S=1, ids=("a",)),
    dict(with_forecast=False, G=5, ids=("é", "bb", "ccc", "dddd", "ζζ")),  # multi-byte UTF-8, odd lengths
])
def test_cdr_bytes_equal_rosbags_serialisation(store, case):
    wire = msgpack.unpackb(m.encode_prediction(_prediction(**case)))
    for frame in ("workspace", "w"):
        ours = r.encode_prediction_cdr(r.prediction_from_wire(wire), frame)
        theirs = store.serialize_cdr(_rosbags_message(store, wire, frame), r.PREDICTION_TYPE)
        assert ours == bytes(theirs)
        back = store.deserialize_cdr(ours, r.PREDICTION_TYPE)
        assert back.seq == 7 and back.ids == list(wire["ids"]) and back.header.frame_id == frame
        np.testing.assert_array_equal(back.prob, wire["prob"])


def test_key_names_and_tokens_follow_rmw_zenoh():
    pamoja = pytest.importorskip("pamoja.ros2", reason="pamoja-ros2 (dev dependency) assembles rmw_zenoh keys")
    h = r.type_hash(r.PREDICTION_TYPE)
    for topic in ("/intentd/alice/prediction", "/a/b/c/prediction"):
        assert r.topic_key(0, topic) == pamoja.entity_key(0, topic, r.PREDICTION_TYPE, h)
        assert r.topic_key(7, topic) == pamoja.entity_key(7, topic, r.PREDICTION_TYPE, h)
    assert r.dds_type_name(r.PREDICTION_TYPE) == pamoja.dds_type_name(r.PREDICTION_TYPE)
    for topic in ("/intentd/alice/prediction", "/intentd/bob-1/prediction", "/intentd/a__b/prediction",
                  "/intentd/1a/prediction", "/intentd/x_/prediction", "intentd/relative", "/trailing/"):
        fully_qualified = pamoja.is_valid_name(topic) and pamoja.is_fully_qualified(topic)
        assert (r.topic_name_problem(topic) is None) == fully_qualified, topic
    # the design document's own example, with our type in place of std_msgs/String
    assert r.topic_key(0, "/chatter").startswith("0/chatter/intentd_msgs::msg::dds_::Prediction_/RIHS01_")
    token = r.publisher_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "/", "talker", "/chatter")
    assert token == ("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MP/%/%/talker/%chatter/"
                     f"intentd_msgs::msg::dds_::Prediction_/{h}/::,1:,:,:,,")
    assert pamoja.percent_mangle("/chatter") == "%chatter"
    assert r.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener") == \
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"  # design.md's example


def test_attachment_is_zenohs_serialisation_of_seq_time_gid():
    gid = bytes(range(100, 116))
    ours = r.attachment(42, 1_700_000_000_123_456_789, gid)
    theirs = zenoh.ext.z_serialize((zenoh.ext.Int64(42), zenoh.ext.Int64(1_700_000_000_123_456_789), gid))
    assert ours == theirs.to_bytes() and len(ours) == 8 + 8 + 1 + 16
    with pytest.raises(ValueError):
        r.attachment(1, 1, b"short")


def test_ros2_section_defaults_and_errors():
    base = {"daemon": {"default_goal_set": ""}}
    cfg = parse_config(base)
    assert cfg.ros2.enabled is False and cfg.ros2.domain_id == 0 and cfg.ros2.namespace == "/intentd"
    for table, key in (({"namespace": "intentd"}, "ros2.namespace"), ({"namespace": "/a-b"}, "ros2.namespace"),
                       ({"domain_id": 300}, "ros2.domain_id"), ({"node": "a/b"}, "ros2.node"),
                       ({"enabled": "yes"}, "ros2.enabled")):
        with pytest.raises(ConfigError) as err:
            parse_config({**base, "ros2": table})
        assert err.value.key == key
    assert load_config().ros2 == cfg.ros2  # the shipped file documents the same defaults


def _reach(n=40):
    t = 5.0 + np.arange(n) / 90.0
    s = np.linspace(0, 1, n)[:, None]
    start, goal = np.array([0.0, 0.6, 0.3]), np.array([0.1975, 0.9292, 0.05])
    return t, start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def test_daemon_publishes_ros2_messages_and_graph_tokens(store):
    work = short_tempdir("ros2-")
    sock = f"unixsock-stream/{work / 'd.sock'}"
    text = default_config_text()  # the shipped file with [ros2] switched on
    for old, new in (("enabled = false", "enabled = true"), ("domain_id = 0", "domain_id = 3"),
                     ('namespace = "/intentd"', 'namespace = "/cell"')):
        assert text.count("\n" + old + "\n") == 1
        text = text.replace("\n" + old + "\n", "\n" + new + "\n")
    (work / "intentd.toml").write_text(text)
    daemon = DaemonProcess(["--config", str(work / "intentd.toml"), "--prefix", "r2", "--daemon-id", "d",
                            "--listen", sock], work, watchdog_usec=None)
    topic = "/cell/alice/prediction"
    got_ros, got_wire, lock = [], [], threading.Lock()
    try:
        daemon.wait_ready(60)
        with zenoh.open(client_config([sock])) as session:
            def on_ros(sample):
                with lock:
                    got_ros.append((str(sample.key_expr), sample.payload.to_bytes(),
                                    None if sample.attachment is None else sample.attachment.to_bytes()))

            def on_wire(sample):
                with lock:
                    got_wire.append(msgpack.unpackb(sample.payload.to_bytes()))

            session.declare_subscriber("3/**", on_ros)
            session.declare_subscriber(keys.prediction_key("r2", "alice"), on_wire)
            deadline = time.monotonic() + 30
            while not any(x.ok for x in session.get(keys.status_key("r2", "d"), timeout=2)):
                assert time.monotonic() < deadline
            hand = session.declare_publisher(keys.hand_key("r2", "alice"), congestion_control=zenoh.CongestionControl.BLOCK)
            other = session.declare_publisher(keys.hand_key("r2", "bob-1"), congestion_control=zenoh.CongestionControl.BLOCK)
            t, p = _reach()
            for i in range(len(t)):
                sample = m.HandSample(t=float(t[i]), seq=i, p=tuple(p[i]), reach="start" if i == 0 else None)
                hand.put(m.encode_hand(sample))
                other.put(m.encode_hand(sample))
            deadline = time.monotonic() + 20
            while True:
                with lock:
                    if len(got_ros) >= len(t) and len(got_wire) >= len(t):
                        break
                assert time.monotonic() < deadline, (len(got_ros), len(got_wire), daemon.log())
                time.sleep(0.05)
            tokens = sorted(str(reply.ok.key_expr) for reply in session.liveliness().get("@ros2_lv/3/**", timeout=3)
                            if reply.ok is not None)
            log = daemon.log()
    finally:
        daemon.stop()
        shutil.rmtree(work, ignore_errors=True)
    key = r.topic_key(3, topic)
    assert {k for k, _, _ in got_ros} == {key}  # bob-1 is no ROS 2 name: no topic for it
    assert "subject 'bob-1' has no ROS 2 topic" in log
    seqs = []
    for (_, data, att), wire in zip(got_ros, got_wire):
        msg = store.deserialize_cdr(data, r.PREDICTION_TYPE)
        assert msg.seq == wire["seq"] and msg.subject == "alice" and msg.state == wire["state"]
        np.testing.assert_array_equal(msg.prob, wire["prob"])
        assert msg.has_forecast == ("forecast" in wire)
        if msg.has_forecast:
            np.testing.assert_array_equal(np.array([[q.x, q.y, q.z] for q in msg.forecast.mixture]),
                                          r._array(wire["forecast"]["mixture"]))
        assert abs(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 - wire["stamp"]) < 1e-6
        assert att is not None and len(att) == 33 and att[16] == 16
        seqs.append(int.from_bytes(att[:8], "little", signed=True))
        stamp_ns = int.from_bytes(att[8:16], "little", signed=True)
        assert abs(stamp_ns * 1e-9 - time.time()) < 300
    assert seqs == list(range(1, len(seqs) + 1))  # rmw_zenoh's per-publisher sequence numbers
    nodes = [k for k in tokens if "/NN/" in k]
    pubs = [k for k in tokens if "/MP/" in k]
    assert len(nodes) == 1 and nodes[0].endswith("/0/0/NN/%/%/intentd")
    assert len(pubs) == 1
    parts = pubs[0].split("/")  # rmw_zenoh's Entity::make: 13 non-empty parts, the QoS with 6 ':'-fields
    assert len(parts) == 13 and all(parts) and parts[5] == "MP" and parts[9] == "%cell%alice%prediction"
    assert parts[10] == r.dds_type_name(r.PREDICTION_TYPE) and parts[11] == r.type_hash(r.PREDICTION_TYPE)
    assert len(parts[12].split(":")) == 6
