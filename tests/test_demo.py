"""``intentd demo`` as a real process tree: daemon, robot bridge and human over loopback Zenoh.

The live run replays two episodes of a dataset written here (so the recording's values can be
checked against it); the summary, the recording and the absence of leftover processes are
checked. Failure paths: a child that dies at start, and Ctrl-C in the middle of the replay.
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from intentd.protocol import messages as msgs
from intentd.protocol.dataset import write_dataset
from intentd.tools.demo import (Collected, SUBJECT, landed_goal, sample_at_fraction, score_episodes,
                                summarise, takeover_rules)
from intentd.sim_bridge.handover import HandoverConfig

DEMO = [sys.executable, "-m", "intentd.tools.cli", "demo"]


def alive(pid: int) -> bool:
    """A running (not zombie) process with this pid."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def child_pids(stderr: str) -> list[int]:
    return [int(p) for p in re.findall(r"started the \w+(?: \w+)*, pid (\d+)", stderr)]


@pytest.fixture(scope="module")
def dataset():
    from intentd.tools.synth import synthesise

    return synthesise("handover", 20, 2, 3)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory, dataset):
    out = tmp_path_factory.mktemp("demo")
    write_dataset(dataset, out / "data")
    proc = subprocess.run(
        DEMO + ["--data", str(out / "data"), "--episodes", "2", "--gap", "2.0",
                "--rrd", str(out / "demo.rrd"), "--json", str(out / "demo.json"), "--record", str(out / "demo.mcap")],
        capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "demo.json").read_text())
    return proc, report["summary"], report["per_episode"], out / "demo.rrd"


def test_summary_counts_and_ranges(live_run, dataset) -> None:
    proc, summary, rows, _ = live_run
    episodes = dataset.split("test")[:2]
    assert summary["episodes"] == len(rows) == 2
    assert [r["episode"] for r in rows] == [e.episode for e in episodes]
    assert summary["hand_samples_seen"] == sum(len(e.t) for e in episodes)
    assert 0.0 <= summary["accuracy_at_50"] <= 1.0
    assert summary["accuracy_at_50"] == pytest.approx(np.mean([r["correct_at_50"] for r in rows]))
    for r, e in zip(rows, episodes):
        assert 0 < r["predictions"] <= r["samples"] == len(e.t)
        assert r["map_at_50"] in dataset.goals_of(e).ids
        assert r["baseline_takeover_s"] is not None and 0 < r["baseline_takeover_s"] < 10
        assert "simulated_takeover_s" in r  # the in-process predictive run of the same model
        if r["takeover_s"] is not None:
            assert 0 < r["takeover_s"] < 10
    h = summary["handover"]
    assert 0.0 <= h["success_rate"] <= 1.0 and 0.0 <= h["correct_delivery_rate"] <= 1.0
    assert h["robot_states"] > 0 and h["robot_events"] > 0  # the loop closed: the robot planned
    assert summary["baseline"]["success_rate"] == 1.0
    for source in ("status", "proc_us"):
        lat = summary["latency_us"][source]
        assert 0 < lat["p50"] <= lat["p99"] <= lat["max"], (source, lat)
    assert summary["daemon"]["malformed"] == 0
    assert "accuracy at 50% of the reach" in proc.stdout and "handover success rate" in proc.stdout
    # one latency line, with its denominator and the budget it is held against
    assert proc.stdout.count("daemon latency") == 1
    assert f"{summary['overruns']} of {summary['predictions']} predictions over the 2 ms budget" in proc.stdout
    assert summary["robot"] == "panda" and "intentd demo: replaying 2 episodes" in proc.stderr
    assert "every goal and hand sample in reach" in proc.stderr
    rules = summary["takeover_rules"]  # both takeover rules simulated on the same two reaches
    assert rules["mean"]["episodes"] == rules["spread"]["episodes"] == 2
    assert rules["confidence"] == HandoverConfig().confidence and rules["calibration"]["split"] == "valid"
    assert rules["mean"]["missed"] == sum(r["simulated_takeover_s"] is None for r in rows)
    assert rules["spread"]["missed"] == sum(r["spread_takeover_s"] is None for r in rows)
    assert "takeover rule (simulated)" in proc.stdout and "wrong deliveries" in proc.stdout


def test_no_child_left_running(live_run) -> None:
    proc, summary, _, _ = live_run
    pids = list(summary["children"].values())
    assert sorted(pids) == sorted(child_pids(proc.stderr)) and len(pids) == 3
    assert not any(alive(pid) for pid in pids)


def test_recording_has_the_world_and_plots_on_both_timelines(live_run, dataset) -> None:
    _, summary, _, path = live_run
    timelines: dict[str, set[str]] = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        names = chunk.to_record_batch().schema.names
        timelines.setdefault(chunk.entity_path, set()).update(n for n in ("sample_time", "tick") if n in names)
    ids = dataset.goal_sets["handover"].ids
    wanted = ["/world/goals", "/world/hand", "/world/mixture", "/world/robot/panda_link3", "/world/robot/panda_hand",
              "/world/block", "/plots/entropy", "/plots/latency_us", "/events"]  # the Panda, the demo's default
    wanted += [f"/world/forecast/{g}" for g in ids] + [f"/plots/probability/{g}" for g in ids]
    for entity in wanted:
        assert timelines.get(entity) == {"sample_time", "tick"}, (entity, sorted(timelines))
    summary_text = str(rr.chunk.RrdReader(path).stream().collect().summary())
    assert "/world/hand " in summary_text
    assert "/world/table " in summary_text and "/world/robot/panda_link3/" in summary_text  # its STL mesh




def test_recorded_values(live_run, dataset, rrd_column) -> None:
    _, summary, _, path = live_run
    episodes = dataset.split("test")[:2]
    hands = np.array([p[0] for p in rrd_column(path, "/world/hand", "Points3D:positions")])
    np.testing.assert_allclose(hands, np.concatenate([e.hand for e in episodes]), atol=1e-6)  # float32
    ids = dataset.goal_sets["handover"].ids
    prob = np.array([[v[0] for v in rrd_column(path, f"/plots/probability/{g}", "Scalars:scalars")] for g in ids])
    assert prob.shape[1] == summary["predictions_published"]
    assert np.all((prob >= 0) & (prob <= 1)) and np.allclose(prob.sum(axis=0), 1.0, atol=1e-5)
    texts = [t[0] for t in rrd_column(path, "/events", "TextLog:text")]
    assert any(t.startswith(f"{SUBJECT}: plan ") for t in texts), texts
    # the replay's clock restarts at each episode: the daemon keeps those samples, and says so
    assert any("notice" in t and "clock-jump" in t for t in texts), texts
    assert not any("refused" in t and "clock-jump" in t for t in texts), texts


def test_a_child_dying_early_fails_with_its_output(tmp_path) -> None:
    proc = subprocess.run(DEMO + ["--data", str(tmp_path / "none"), "--episodes", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "intentd demo:" in proc.stderr  # no dataset: refused before starting
    proc = subprocess.run(DEMO + ["--episodes", "1", "--model", str(tmp_path / "missing.json"),
                                  "--rrd", str(tmp_path / "x.rrd")], capture_output=True, text=True, timeout=90)
    assert proc.returncode == 1, proc.stderr
    assert "the daemon (intentd run) exited early with status 2" in proc.stderr
    assert "missing.json" in proc.stderr  # the tail of the daemon's own output
    pids = child_pids(proc.stderr)
    assert len(pids) == 1 and not alive(pids[0])


def test_ctrl_c_stops_every_process(tmp_path) -> None:
    proc = subprocess.Popen(DEMO + ["--episodes", "5", "--rrd", str(tmp_path / "i.rrd")],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines: list[str] = []
    replaying = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "started the human" in line:
                replaying.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert replaying.wait(120), "".join(lines)
        time.sleep(1.0)  # into the first episode
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    text = "".join(lines)
    assert "interrupted; stopping every process" in text
    pids = child_pids(text)
    assert len(pids) == 3 and not any(alive(pid) for pid in pids)
    assert (tmp_path / "i.rrd").stat().st_size > 0  # the recording was closed, not lost


# ---------------------------------------------------------------------- scoring, on plain data
def test_takeover_rules_side_by_side() -> None:
    """Median takeover over the reaches handed over; a reach without one is missed; a handover to
    the wrong goal is a wrong delivery; each rule counted on the same reaches."""
    rows = [
        {"simulated_takeover_s": 1.0, "simulated_correct_delivery": True, "spread_takeover_s": 0.8, "spread_correct_delivery": True},
        {"simulated_takeover_s": 1.2, "simulated_correct_delivery": False, "spread_takeover_s": None, "spread_correct_delivery": False},
        {"simulated_takeover_s": None, "simulated_correct_delivery": False, "spread_takeover_s": 0.9, "spread_correct_delivery": False},
    ]
    got = takeover_rules(rows)
    assert got["mean"] == {"median_takeover_s": pytest.approx(1.1), "missed": 1, "wrong_deliveries": 1, "episodes": 3}
    assert got["spread"] == {"median_takeover_s": pytest.approx(0.85), "missed": 1, "wrong_deliveries": 1, "episodes": 3}
    assert takeover_rules([{"simulated_takeover_s": 1.0}]) is None  # the spread rule was not simulated


def test_sample_at_fraction_and_landed_goal() -> None:
    t = np.array([10.0, 10.1, 10.2, 10.5, 11.0])
    assert sample_at_fraction(t, 0.5) == 3  # 10.5 is exactly half way
    assert sample_at_fraction(t, 0.49) == 2 and sample_at_fraction(t, 1.0) == 4
    goals = np.array([[0.0, 1.0, 0.05], [0.3, 1.0, 0.05]])
    assert landed_goal([0.29, 1.01, 0.03], ("a", "b"), goals, 0.06) == "b"
    assert landed_goal([0.15, 1.0, 0.05], ("a", "b"), goals, 0.06) is None  # between the bowls


def _prediction(seq: int, t: float, ids, winner: str, state: str = "reaching") -> msgs.Prediction:
    prob = np.full(len(ids), 0.1 / (len(ids) - 1))
    prob[ids.index(winner)] = 0.9
    return msgs.Prediction(t=t, seq=seq, subject=SUBJECT, goal_set="g", ids=ids, prob=prob, map=winner,
                           entropy=msgs.entropy_nats(prob), state=state, proc_us=100.0, overrun=False, stamp=1.0)


def test_score_episodes_ties_predictions_and_events_to_episodes(dataset) -> None:
    episodes = dataset.split("test")[:2]
    ids = dataset.goals_of(episodes[0]).ids
    got = Collected()
    seq, onsets = 0, []
    for i, e in enumerate(episodes):
        onset = 100.0 * (i + 1)
        onsets.append(onset)
        k_half = sample_at_fraction(e.t, 0.5)
        for k in range(len(e.t)):
            t = onset + float(e.t[k] - e.t[0])
            got("hand", SUBJECT, msgs.HandSample(t=t, seq=seq + k, p=(0.0, 0.5, 0.1),
                                                 reach="start" if k == 0 else None))
            # episode 0: right at 50 %. Episode 1: the answer to the 50 % sample was dropped; the
            # one before it is wrong, the ones after it (not causal) right
            if i == 0 or k != k_half:
                winner = e.goal if (i == 0 or k > k_half) else next(g for g in ids if g != e.goal)
                got("prediction", SUBJECT, _prediction(seq + k, t, ids, winner))
        # the daemon's idle re-publication at the reach's end must not replace the answer
        got("prediction", SUBJECT, _prediction(seq + len(e.t) - 1, t, ids, next(g for g in ids if g != e.goal), "idle"))
        seq += len(e.t)
    goal0 = dataset.goal_position(episodes[0])
    got("robot/event", SUBJECT, msgs.RobotEvent(t=onsets[0] + 0.3, seq=1, event="plan", goal=episodes[0].goal,
                                                p=(0.1, 0.8, 0.2), time=onsets[0] + 0.9))
    got("robot/event", SUBJECT, msgs.RobotEvent(t=onsets[0] + 0.9, seq=2, event="takeover", goal=episodes[0].goal,
                                                p=(0.1, 0.8, 0.2), time=onsets[0] + 0.9))
    got("robot/event", SUBJECT, msgs.RobotEvent(t=onsets[0] + 2.0, seq=3, event="deliver", goal=episodes[0].goal,
                                                p=tuple(goal0 + [0.01, 0.0, -0.02]), time=onsets[0] + 2.0))
    got("robot/event", SUBJECT, msgs.RobotEvent(t=onsets[1] + 1.5, seq=4, event="miss", goal="none",
                                                p=(0.1, 0.8, 0.2), time=onsets[1] + 1.5))
    simulated = [{"baseline_takeover_s": 1.5, "simulated_takeover_s": 0.8}, {"baseline_takeover_s": None}]
    rows = score_episodes(episodes, dataset, got, HandoverConfig(), simulated)
    assert [r["correct_at_50"] for r in rows] == [True, False]
    assert [r["exact_sample_at_50"] for r in rows] == [True, False]
    assert rows[0]["predictions"] == len(episodes[0].t) and rows[1]["predictions"] == len(episodes[1].t) - 1
    assert rows[0]["takeover_s"] == pytest.approx(0.9) and rows[0]["delivered"] == episodes[0].goal
    assert rows[0]["correct_delivery"] and not rows[0]["missed"]
    assert rows[1]["takeover_s"] is None and rows[1]["missed"] and not rows[1]["correct_delivery"]
    assert [r["baseline_takeover_s"] for r in rows] == [1.5, None]
    summary = summarise(rows, got, None)
    assert summary["accuracy_at_50"] == 0.5 and summary["episodes"] == 2
    assert summary["handover"]["success_rate"] == 0.5 and summary["handover"]["correct_delivery_rate"] == 0.5
    assert summary["handover"]["misses"] == 1 and summary["handover"]["median_takeover_s"] == pytest.approx(0.9)
    assert summary["baseline"]["median_time_saved_s"] == pytest.approx(0.6) and summary["baseline"]["compared"] == 1
    assert summary["simulated_predictive"]["success_rate"] == 0.5
    assert summary["predictions"] == sum(len(e.t) for e in episodes) - 1
    assert summary["predictions_published"] == summary["predictions"] + 2  # the idle re-publications
    assert summary["latency_us"]["proc_us"]["p50"] == 100.0 and summary["latency_us"]["status"] is None


def test_demo_records_the_session_as_mcap(live_run, dataset) -> None:
    """``--record``: the whole run in one MCAP file, which a fresh daemon replays to the same predictions."""
    from intentd.tools.mcap_log import read_recording

    proc, summary, _, path = live_run
    mcap_path = path.with_suffix(".mcap")
    assert f"session: {mcap_path}" in proc.stdout
    recording = read_recording(mcap_path)
    assert recording.complete and recording.prefix == summary["prefix"]
    kinds = {m.kind for m in recording.messages}
    assert {"hand", "gaze", "goals", "prediction", "status", "robot/state", "robot/event"} <= kinds
    hands = recording.of("hand")
    assert len(hands) == summary["hand_samples_seen"] == sum(len(e.t) for e in dataset.split("test")[:2])
    assert {m.subject for m in hands} == {SUBJECT}


def test_demo_recording_replays_to_the_same_predictions(live_run, replay_through_fresh_daemon) -> None:
    _, _, _, path = live_run
    assert replay_through_fresh_daemon(path.with_suffix(".mcap")) > 0


def test_the_live_robot_can_plan_on_the_served_spread(tmp_path, dataset) -> None:
    """``--takeover-rule spread``: the daemon serves its forecast covariances and the live robot
    takes over where its capture ball covers the predicted hand with the configured confidence."""
    write_dataset(dataset, tmp_path / "data")
    proc = subprocess.run(
        DEMO + ["--data", str(tmp_path / "data"), "--episodes", "2", "--gap", "2.0", "--no-baseline",
                "--takeover-rule", "spread", "--rrd", str(tmp_path / "demo.rrd"), "--json", str(tmp_path / "demo.json")],
        capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "demo.json").read_text())["summary"]
    assert summary["takeover_rule"] == "spread" and "live takeover rule: spread" in proc.stdout
    assert summary["handover"]["success_rate"] > 0  # the robot met the hand on the spread rule
