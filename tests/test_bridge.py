"""``intentd sim robot`` in its own process, driven over a real Zenoh unix-socket link."""
from __future__ import annotations

import dataclasses

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.sim_bridge.bridge import to_handover_prediction
from intentd.sim_bridge.session import session_config

IDS = ("yellow", "black", "red", "green")
POSITIONS = np.array([[-0.45, 1.06, 0.0], [-0.30, 0.90, 0.0], [0.30, 0.90, 0.0], [0.45, 1.06, 0.0]])
REST = np.array([0.0, 0.20, 0.10])
REACH = 1.6
T0 = 5.0  # the publisher's clock at reach onset
DT = 1 / 30
STEPS = 40
SUBJECT = "s01"


def reach(goal: int, t: np.ndarray) -> np.ndarray:
    s = np.clip(t / REACH, 0.0, 1.0)[:, None]
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    p = REST + (POSITIONS[goal] + [0, 0, 0.03] - REST) * s
    p[:, 2] += 0.12 * np.sin(np.pi * s[:, 0])
    return p


def prediction(k: int, true: int) -> msgs.Prediction:
    t = k * DT
    p_true = min(0.97, 0.25 + 0.75 * (t / REACH) / 0.15)
    prob = np.full(4, (1 - p_true) / 3)
    prob[true] = p_true
    future = t + DT * np.arange(STEPS)  # row 0: the current position
    means = np.stack([reach(g, future) for g in range(4)])
    return msgs.Prediction(
        t=T0 + t, seq=k, subject=SUBJECT, goal_set="handover", ids=IDS, prob=prob, map=IDS[true],
        entropy=msgs.entropy_nats(prob), state="reaching",
        forecast=msgs.Forecast(dt=DT, mean=means, mixture=np.einsum("g,gsi->si", prob, means)),
        proc_us=150.0, overrun=False, stamp=time.time(),
    )


def test_prediction_adapter() -> None:
    view = to_handover_prediction(prediction(10, 2))
    assert view.goal_ids == IDS and view.map_goal == "red"
    np.testing.assert_allclose(view.forecast_times()[:2], [T0 + 10 * DT, T0 + 11 * DT])
    assert view.means.shape == (4, STEPS, 3) and view.cov is None
    # a served covariance reaches the spread rule
    msg = prediction(10, 2)
    cov = np.broadcast_to(np.eye(3) * 4e-4, (4, STEPS, 3, 3))
    with_cov = dataclasses.replace(msg, forecast=dataclasses.replace(msg.forecast, cov=cov))
    np.testing.assert_array_equal(to_handover_prediction(with_cov).cov, cov)


def test_the_bridge_takes_its_takeover_rule_from_the_command_line() -> None:
    import argparse

    import zenoh

    from intentd.sim_bridge.bridge import RobotBridge, add_arguments
    from intentd.sim_bridge.session import session_config

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with zenoh.open(session_config([], [])) as session:
        bridge = RobotBridge(session, parser.parse_args(["--robot", "light", "--rule", "spread", "--confidence", "0.9"]))
        assert bridge.config.rule == "spread" and bridge.config.confidence == 0.9
        assert RobotBridge(session, parser.parse_args(["--robot", "light"])).config.rule == "mean"


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture()
def bridge_process(tmp_path: Path):
    socket = f"unixsock-stream/{tmp_path / 'bridge.sock'}"
    proc = subprocess.Popen(
        # the light arm: this test is about the bridge over Zenoh (the real arms: test_arms, test_demo)
        [sys.executable, "-m", "intentd.tools.cli", "sim", "robot", "--robot", "light", "--listen", socket, "--subject", SUBJECT,
         "--duration", "30", "--record", str(tmp_path / "robot.rrd"), "--summary", str(tmp_path / "summary.json")],
        stderr=subprocess.PIPE, text=True,
    )
    try:
        yield socket, proc, tmp_path
    finally:
        if proc.poll() is None:
            proc.terminate()
        proc.wait(timeout=20)


def test_bridge_meets_the_hand_over_zenoh(bridge_process) -> None:
    socket, proc, out = bridge_process
    true = IDS.index("red")
    with zenoh.open(session_config([socket], [])) as session:
        pub = {kind: session.declare_publisher(keys.subject_key("intentd", SUBJECT, kind), encoding=msgs.ENCODING,
                                               congestion_control=zenoh.CongestionControl.BLOCK)
               for kind in ("goals", "hand", "prediction")}
        events_sub = session.declare_subscriber(keys.robot_event_key("intentd", SUBJECT), zenoh.handlers.FifoChannel(256))
        states_sub = session.declare_subscriber(keys.robot_state_key("intentd", SUBJECT), zenoh.handlers.FifoChannel(4096))
        wait_for(lambda: all(p.matching_status.matching for p in pub.values()), 30, "the bridge's subscribers")
        pub["hand"].put(b"\x93not a hand sample")  # bad input must be ignored, not fatal
        pub["goals"].put(msgs.encode_goal_set(msgs.GoalSetMsg(t=T0, seq=0, name="handover", ids=IDS,
                                                              positions=tuple(map(tuple, POSITIONS)))))
        time.sleep(0.2)
        times = np.arange(0.0, REACH + 1e-9, DT)
        hand = reach(true, times)
        start = time.perf_counter()
        for k, (t, p) in enumerate(zip(times, hand)):
            delay = start + t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sample = msgs.HandSample(t=T0 + t, seq=k, p=tuple(p), reach="start" if k == 0 else None)
            pub["hand"].put(msgs.encode_hand(sample))
            pub["prediction"].put(msgs.encode_prediction(prediction(k, true)))
        events: list[msgs.RobotEvent] = []

        def delivered() -> bool:
            while (s := events_sub.try_recv()) is not None:
                events.append(msgs.decode_robot_event(s.payload.to_bytes()))
            return any(e.event in ("deliver", "miss") for e in events)

        wait_for(delivered, 15, "the deliver event")
        # The tracker keeps reporting the resting hand while the shadow baseline goes to it.
        for k in range(50):
            sample = msgs.HandSample(t=T0 + REACH + (k + 1) * DT, seq=len(times) + k, p=tuple(hand[-1]))
            pub["hand"].put(msgs.encode_hand(sample))
            time.sleep(DT)
        states = []
        while (s := states_sub.try_recv()) is not None:
            states.append(msgs.decode_robot_state(s.payload.to_bytes()))
    names = [e.event for e in events]
    assert names[0] == "plan" and "takeover" in names and names[-1] == "deliver", names
    assert all(e.goal == "red" for e in events)
    plan = events[0]
    takeover = next(e for e in events if e.event == "takeover")
    # Where, not when: wall-clock pacing varies with machine load, so the timing of the takeover
    # (and which arm is first) is checked in simulated time (test_handover); here the gripper met
    # the hand: the takeover point lies within the capture radius (5 cm, +1 cm) of the hand's path.
    # (Under load the robot may meet the hand further along its path than planned: not asserted.)
    assert T0 < takeover.time and plan.event == "plan"
    assert np.min(np.linalg.norm(hand - np.array(takeover.p), axis=1)) < 0.06
    assert np.linalg.norm(np.array(events[-1].p)[:2] - POSITIONS[true][:2]) < 0.06  # the block lies at red
    assert states and all(isinstance(s, msgs.RobotState) and len(s.joints) == 6 for s in states)
    phases = {s.phase for s in states}
    assert {"approach", "carry"} <= phases
    assert any(s.holding for s in states) and any(s.takeover is not None for s in states)
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "ignoring input" in err  # the malformed sample was reported, and the run went on
    assert (out / "robot.rrd").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    (reach_record,) = summary["reaches"]
    assert reach_record["onset"] == pytest.approx(T0)
    assert reach_record["predict"]["success"] and reach_record["predict"]["delivered"] == "red"
    assert reach_record["wait"]["success"] and reach_record["wait"]["delivered"] == "red"
    # Both arms ran on the same ticks and hand samples; the time saved is their difference (which
    # arm is first depends on wall-clock pacing here: test_handover checks it in simulated time)
    assert reach_record["time_saved_s"] == pytest.approx(
        reach_record["wait"]["handover_s"] - reach_record["predict"]["handover_s"])
    assert summary["median_time_saved_s"] == pytest.approx(reach_record["time_saved_s"])
