"""``intentd view``: real messages over real Zenoh sessions into a real rerun recording.

In-process: a publishing session and the view's session talk over a unix socket; the test polls
the TopicRecorder until every message is logged, then reads the .rrd back. As a process: the CLI
records what a test session publishes and stops cleanly on SIGTERM.
"""
from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.sim_bridge.recorder import MAP_GOAL_RADIUS, Recorder
from intentd.sim_bridge.session import session_config
from intentd.sim_bridge.view import TopicRecorder, ray_point

PREFIX = "viewtest"
SUBJECT = "alice"
IDS = ("yellow", "black", "red", "green")
POSITIONS = np.array([[-0.24, 1.12, 0.05], [-0.20, 0.93, 0.05], [0.20, 0.93, 0.05], [0.24, 1.12, 0.05]])
HAND = np.array([[0.12, 0.45, 0.02], [0.13, 0.50, 0.05], [0.15, 0.58, 0.08]])
JOINTS = (0.1, -0.3, 2.0, 0.05, 1.4, 0.0)
PROB = np.array([0.1, 0.1, 0.7, 0.1])


@pytest.fixture(scope="module")
def short_dir():
    """Unix socket paths must stay under 108 bytes: a short directory of the test's own."""
    where = Path(tempfile.mkdtemp(prefix="iv-", dir="/tmp" if Path("/tmp").is_dir() else None))
    yield where
    shutil.rmtree(where, ignore_errors=True)


def messages() -> list[tuple[str, bytes]]:
    """(key, payload) of one of every kind the view records, plus one malformed payload."""
    out = [(keys.goals_key(PREFIX, SUBJECT), msgs.encode_goal_set(msgs.GoalSetMsg(
        t=1.0, seq=0, name="handover", ids=IDS, positions=tuple(map(tuple, POSITIONS)))))]
    for k, p in enumerate(HAND):
        out.append((keys.hand_key(PREFIX, SUBJECT), msgs.encode_hand(msgs.HandSample(
            t=1.0 + k / 30, seq=k, p=tuple(p), reach="start" if k == 0 else None))))
    out.append((keys.gaze_key(PREFIX, SUBJECT), msgs.encode_gaze(msgs.GazeSample(
        t=1.01, seq=0, valid=True, origin=(0.0, 0.1, 0.5), dir=(0.0, 0.6, -0.8)))))
    out.append((keys.gaze_key(PREFIX, SUBJECT), msgs.encode_gaze(msgs.GazeSample(t=1.02, seq=1, valid=False))))
    means = np.stack([np.linspace(HAND[-1], POSITIONS[g], 5) for g in range(4)])
    out.append((keys.prediction_key(PREFIX, SUBJECT), msgs.encode_prediction(msgs.Prediction(
        t=1.0 + 2 / 30, seq=2, subject=SUBJECT, goal_set="handover", ids=IDS, prob=PROB, map="red",
        entropy=msgs.entropy_nats(PROB), state="reaching",
        forecast=msgs.Forecast(dt=1 / 30, mean=means, mixture=np.einsum("g,gsi->si", PROB, means)),
        proc_us=321.0, overrun=False, stamp=time.time()))))
    out.append((keys.robot_state_key(PREFIX, SUBJECT), msgs.encode_robot_state(msgs.RobotState(
        t=1.08, seq=1, joints=JOINTS, gripper=1.0, holding=False, phase="approach", takeover=(0.18, 0.8, 0.15)))))
    out.append((keys.robot_event_key(PREFIX, SUBJECT), msgs.encode_robot_event(msgs.RobotEvent(
        t=1.09, seq=2, event="takeover", goal="red", p=(0.18, 0.8, 0.15), time=1.09))))
    out.append((keys.hand_key(PREFIX, SUBJECT), b"\x93not a hand sample"))
    return out


EXPECTED = {"goals": 1, "hand": 3, "gaze": 2, "prediction": 1, "robot/state": 1, "robot/event": 1}


def publish_all(session: zenoh.Session, items) -> None:
    pubs = {}
    for key, _ in items:
        if key not in pubs:
            pubs[key] = session.declare_publisher(key, encoding=msgs.ENCODING,
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 20
    while not all(p.matching_status.matching for p in pubs.values()):
        assert time.monotonic() < deadline, "the view's subscriptions never arrived"
        time.sleep(0.02)
    for key, payload in items:
        pubs[key].put(payload)


def entities(path: Path) -> dict[str, set[str]]:
    """entity path -> timelines, from the recording's summary."""
    out: dict[str, set[str]] = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        out.setdefault(chunk.entity_path, set()).update(n for n in ("sample_time", "tick") if n in batch.schema.names)
    return out




def test_ray_point_is_the_nearest_point_of_the_ray() -> None:
    o, d = np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(ray_point(o, d, [0.3, 2.0, 0.1]), [0.0, 2.0, 0.0])
    np.testing.assert_allclose(ray_point(o, d, [0.0, -1.0, 0.0]), o)  # behind the eye: the origin


@pytest.fixture(scope="module")
def in_process_recording(tmp_path_factory, short_dir):
    where = short_dir
    endpoint = f"unixsock-stream/{where / 'view.sock'}"
    path = tmp_path_factory.mktemp("view") / "view.rrd"
    problems: list[str] = []
    heard: list[tuple[str, str | None]] = []
    view_session = zenoh.open(session_config([], [endpoint]))
    try:
        recorder = Recorder("intentd-test", path=path, flush_interval=0.0)
        topics = TopicRecorder(view_session, PREFIX, recorder, log=problems.append, robot_name="light",
                               listeners=[lambda kind, subject, _m: heard.append((kind, subject))])
        with zenoh.open(session_config([endpoint], [])) as publisher:
            publish_all(publisher, messages())
            deadline = time.monotonic() + 20
            while any(topics.counts[k] < n for k, n in EXPECTED.items()) or not topics.problems:
                assert time.monotonic() < deadline, f"logged only {dict(topics.counts)}"
                topics.poll()
                time.sleep(0.01)
        recorder.close()
    finally:
        view_session.close()
    return path, topics, problems, heard


def test_every_kind_is_logged_once(in_process_recording) -> None:
    path, topics, problems, heard = in_process_recording
    assert dict(topics.counts) == EXPECTED
    assert sum(1 for kind, _ in heard if kind == "hand") == 3 and all(s == SUBJECT for _, s in heard)
    assert dict(topics.problems) == {"hand: malformed-msgpack": 1}
    assert len(problems) == 1 and "ignoring input" in problems[0]  # reported once, not fatal


def test_recording_holds_the_entities_on_both_timelines(in_process_recording) -> None:
    path = in_process_recording[0]
    found = entities(path)
    for entity in ("/world/goals", "/world/hand", "/world/gaze", "/world/forecast/red", "/world/mixture",
                   "/world/takeover", "/world/robot/upper_arm", "/world/block", "/plots/probability/red",
                   "/plots/entropy", "/plots/latency_us", "/events"):
        assert entity in found, f"{entity} missing from {sorted(found)}"
        assert found[entity] == {"sample_time", "tick"}, (entity, found[entity])


def test_recorded_values_are_the_published_ones(in_process_recording, rrd_column) -> None:
    path = in_process_recording[0]
    hands = [p[0] for p in rrd_column(path, "/world/hand", "Points3D:positions")]
    np.testing.assert_allclose(np.array(hands), HAND, atol=1e-6)  # float32 in the file
    prob = [v[0] for goal in IDS for v in rrd_column(path, f"/plots/probability/{goal}", "Scalars:scalars")]
    np.testing.assert_allclose(prob, PROB, atol=1e-6)
    assert rrd_column(path, "/plots/latency_us", "Scalars:scalars") == [[321.0]]
    radii = rrd_column(path, "/world/goals", "Points3D:radii")[-1]
    assert radii[IDS.index("red")] == pytest.approx(MAP_GOAL_RADIUS)  # the MAP goal drawn larger
    gaze = rrd_column(path, "/world/gaze", "Points3D:positions")
    centre = POSITIONS.mean(axis=0)
    np.testing.assert_allclose(gaze[0][0], ray_point([0, 0.1, 0.5], [0, 0.6, -0.8], centre), atol=1e-6)
    texts = rrd_column(path, "/events", "TextLog:text")
    assert texts == [["alice: takeover red at p=(0.180, 0.800, 0.150) time=1.090"]]
    # the mirrored arm is posed by the published joints (same forward kinematics as a fresh arm)
    from intentd.sim_bridge.robot import Robot

    robot = Robot.load()
    robot.reset(q=np.array(JOINTS))
    names, positions, _ = robot.body_poses()
    logged = rrd_column(path, "/world/robot/gripper_body", "Transform3D:translation")
    np.testing.assert_allclose(logged[-1][0], positions[names.index("gripper_body")], atol=1e-5)


def test_view_command_records_and_stops_on_sigterm(tmp_path_factory, short_dir) -> None:
    where = short_dir
    endpoint = f"unixsock-stream/{where / 'cli.sock'}"
    path = tmp_path_factory.mktemp("viewcli") / "cli.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "intentd.tools.cli", "view", "--prefix", PREFIX,
                             "--listen", endpoint, "--rrd", str(path), "--duration", "60", "--robot", "light"],
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not Path(where / "cli.sock").exists():
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "the view never listened"
            time.sleep(0.05)
        with zenoh.open(session_config([endpoint], [])) as publisher:
            publish_all(publisher, messages())
            time.sleep(1.0)  # loopback delivery takes well under a millisecond; then stop the view
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "logged 2 gaze, 1 goals, 3 hand, 1 prediction, 1 robot/event, 1 robot/state" in err, err
    assert "ignoring input: hand:" in err
    found = entities(path)
    assert {"/world/hand", "/world/robot/base", "/plots/probability/green", "/events"} <= set(found)


def test_view_refuses_a_bad_prefix() -> None:
    proc = subprocess.run([sys.executable, "-m", "intentd.tools.cli", "view", "--prefix", "bad/*"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "intentd view:" in proc.stderr
