"""MCAP record, replay and import, over real Zenoh sessions and real daemons in their own processes.

One recorded session (module fixture): a daemon, ``intentd record`` (a second, killed with SIGKILL
half-way) and a simulated human in this process, all peers on unix sockets. Then: the killed
recorder's file reads back; the clean one is a valid MCAP the ``mcap`` library's own reader
indexes; ``intentd replay`` through a fresh daemon gives the recorded predictions to 1e-9; and
``intentd import mcap`` turns it into a dataset equal to the episodes that were sent, which
``intentd train`` and ``intentd eval`` accept.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.protocol.dataset import read_dataset, write_dataset
from intentd.sim_bridge.human import episode_end, episode_messages, episode_start
from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir
from intentd.tools.cli import main
from intentd.tools.mcap_log import SessionWriter, key_kind, read_recording

mcap = pytest.importorskip("mcap")
synth = pytest.importorskip("intentd.tools.synth", reason="needs the synthetic data generator")

PREFIX = "rec"
SUBJECT = "alice"
EPISODES = 8
GAP_S = 1.0  # between episodes, on the sender's clock and in wall time (not divided by SPEED): well
SPEED = 2.0  # beyond stale_hand_s and stale_gaze_s (0.5 s of the daemon's clock), in both runs


def cli(*words: str) -> list[str]:
    return [sys.executable, "-m", "intentd.tools.cli", *words]


class Proc:
    """An ``intentd`` child with its output in a file."""

    def __init__(self, argv: list[str], log: Path):
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)

    def text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, needle: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while needle not in self.text():
            assert self.proc.poll() is None, f"exited {self.proc.returncode}:\n{self.text()}"
            assert time.monotonic() < deadline, f"no {needle!r} within {timeout} s:\n{self.text()}"
            time.sleep(0.05)

    def stop(self, sig=signal.SIGINT, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        finally:
            self._log.close()


def wait(predicate, timeout: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def recorded_status(path: Path) -> bool:
    """The (still open) recording holds a daemon status: the daemon knows the recorder's subscriptions."""
    try:
        return bool(read_recording(path).of("status"))
    except (OSError, ValueError):
        return False


def send_session(session, dataset, episodes, on_half=None) -> list[m.HandSample]:
    """The simulated human (``intentd sim human``'s messages) from this process; returns the hand samples."""
    pubs = {}

    def pub(kind):
        if kind not in pubs:
            pubs[kind] = session.declare_publisher(keys.subject_key(PREFIX, SUBJECT, kind),
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
        return pubs[kind]

    sent, clock, hand_seq, gaze_seq = [], 1.0, 0, 0
    for i, e in enumerate(episodes):
        if on_half is not None and i == len(episodes) // 2:
            on_half()
        goals = dataset.goals_of(e)
        offset = clock - episode_start(e)
        pub("goals").put(m.encode_goal_set(m.GoalSetMsg(
            t=clock, seq=i, name=goals.name, ids=goals.ids, positions=tuple(map(tuple, goals.positions.tolist())))))
        items = episode_messages(e, goals, offset=offset, hand_seq=hand_seq, gaze_seq=gaze_seq)
        hand_seq += len(e.t)
        gaze_seq += sum(1 for it in items if it[1] == "gaze")
        wall0 = time.perf_counter()
        for t, kind, msg in items:
            delay = wall0 + (t - clock) / SPEED - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            pub(kind).put(m.encode_hand(msg) if kind == "hand" else m.encode_gaze(msg))
            if kind == "hand":
                sent.append(msg)
        clock = offset + episode_end(e) + GAP_S
        time.sleep(GAP_S)
    return sent


@pytest.fixture(scope="module")
def session_run():
    """Record one simulated session: the clean recording, the killed one, what was sent."""
    work = short_tempdir("mcap-")
    dataset = synth.synthesise("handover", 60, 2, 3)
    episodes = dataset.split("test")[:EPISODES]
    assert len(episodes) == EPISODES
    write_dataset(dataset, work / "source")
    ends = {n: f"unixsock-stream/{work / (n + '.sock')}" for n in ("daemon", "rec", "killed")}
    daemon = DaemonProcess(["--prefix", PREFIX, "--daemon-id", "d1", "--listen", ends["daemon"],
                            "--status-period-s", "0.2"], work, watchdog_usec=None)
    procs = []
    try:
        daemon.wait_ready(60)
        for name in ("rec", "killed"):
            procs.append(Proc(cli("record", "--out", str(work / f"{name}.mcap"), "--prefix", PREFIX,
                                  "--listen", ends[name], "--connect", ends["daemon"], "--progress", "0.5", "--ros2"),
                              work / f"{name}.log"))
        for p in procs:
            p.wait_for("recording")
        for name in ("rec", "killed"):
            wait(lambda: recorded_status(work / f"{name}.mcap"), 60, f"a status in {name}.mcap")
        with zenoh.open(client_config([ends["daemon"], ends["rec"], ends["killed"]])) as session:
            # key only the recorders subscribe to: matched twice over once both know this session
            probe = session.declare_publisher(f"{PREFIX}/probe/robot/event")
            wait(lambda: probe.matching_status.matching, 30, "the recorders' subscriptions")
            time.sleep(0.5)  # the second recorder's declaration: matching says "any", not "all"
            probe.undeclare()
            sent = send_session(session, dataset, episodes,
                                on_half=lambda: procs[1].proc.send_signal(signal.SIGKILL))
            time.sleep(1.0)  # the last predictions and a status or two
        killed_code = procs[1].stop()
        clean_code = procs[0].stop(signal.SIGINT)
        yield {"work": work, "dataset": dataset, "episodes": episodes, "sent": sent, "ends": ends,
               "clean": work / "rec.mcap", "killed": work / "killed.mcap", "killed_code": killed_code,
               "clean_code": clean_code, "clean_log": procs[0].text()}
    finally:
        for p in procs:
            p.stop(signal.SIGKILL)
        daemon.stop()
        shutil.rmtree(work, ignore_errors=True)


def test_killed_recorder_leaves_a_readable_file(session_run):
    assert session_run["killed_code"] == -signal.SIGKILL
    killed = read_recording(session_run["killed"])
    clean = read_recording(session_run["clean"])
    assert not killed.complete and killed.truncated is not None  # no summary: it died writing
    assert killed.prefix == PREFIX and killed.protocol_version == "1"
    hands = [msgpack.unpackb(x.data) for x in killed.of("hand")]
    assert hands, "the killed recorder kept nothing"
    assert len(hands) < len(session_run["sent"])  # it died half-way through
    # what it kept is exactly what was sent, from the first sample on, without holes
    assert [h["seq"] for h in hands] == list(range(len(hands)))
    clean_payloads = {x.data for x in clean.of("hand")}
    assert all(x.data in clean_payloads for x in killed.of("hand"))
    assert killed.of("prediction") and killed.of("goals")


def test_clean_recording_is_a_complete_indexed_mcap(session_run):
    assert session_run["clean_code"] == 0
    assert "(closed)" in session_run["clean_log"]
    recording = read_recording(session_run["clean"])
    assert recording.complete and recording.truncated is None
    sent = session_run["sent"]
    hands = [msgpack.unpackb(x.data) for x in recording.of("hand")]
    assert [h["seq"] for h in hands] == [s.seq for s in sent]
    assert [h["t"] for h in hands] == [s.t for s in sent]
    from mcap.reader import make_reader

    with open(session_run["clean"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert summary.statistics.message_count == len(recording.messages)
        assert {f"{PREFIX}/{SUBJECT}/{k}" for k in ("hand", "gaze", "goals", "prediction")} <= set(topics)
        assert any(t.startswith(f"{PREFIX}/@daemon/d1/status") for t in topics)
        hand = topics[f"{PREFIX}/{SUBJECT}/hand"]
        assert hand.message_encoding == "msgpack" and hand.metadata["protocol_version"] == "1"
        schema = summary.schemas[hand.schema_id]
        assert schema.name == "intentd.v1.hand" and schema.encoding == "jsonschema"
        assert "protocol v1 hand" in json.loads(schema.data)["title"]
        ros = topics[f"/intentd/{SUBJECT}/prediction"]
        assert ros.message_encoding == "cdr" and summary.schemas[ros.schema_id].encoding == "ros2msg"
        indexed = sum(1 for _ in reader.iter_messages(topics=[f"{PREFIX}/{SUBJECT}/hand"]))
        assert indexed == len(sent)
    assert {x.key for x in recording.messages if x.encoding == "msgpack"} == {
        t for t, c in topics.items() if c.message_encoding == "msgpack"}


def test_ros2_channel_decodes_with_rosbags(session_run, ros2_typestore):
    """The recording's CDR channel, read by an independent CDR implementation, holds the predictions."""
    from intentd.protocol import ros2_msgs

    store = ros2_typestore
    recording = read_recording(session_run["clean"])
    cdr = [x for x in recording.messages if x.encoding == "cdr"]
    msgpacked = [v for _, v in recording.decoded("prediction")]
    assert len(cdr) == len(msgpacked) > 0
    for raw, wire in zip(cdr, msgpacked):
        msg = store.deserialize_cdr(raw.data, ros2_msgs.PREDICTION_TYPE)
        assert msg.seq == wire["seq"] and msg.t == wire["t"] and msg.ids == wire["ids"]
        np.testing.assert_array_equal(msg.prob, wire["prob"])
        assert msg.map == wire["map"] and msg.state == wire["state"] and msg.has_forecast == ("forecast" in wire)
        assert msg.header.frame_id == "workspace"


def test_replay_through_a_fresh_daemon_reproduces_the_predictions(session_run, replay_through_fresh_daemon):
    recorded = read_recording(session_run["clean"])
    assert len(recorded.of("prediction")) >= 0.95 * len(session_run["sent"])
    forecasts = replay_through_fresh_daemon(session_run["clean"])
    assert forecasts > 0


def test_import_recovers_the_episodes_then_train_and_eval_run(session_run, capsys):
    work = session_run["work"]
    out = work / "imported"
    code = main(["import", "mcap", str(session_run["clean"]), str(out), "--test-fraction", "0.25"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    imported = read_dataset(out)
    sent_eps = session_run["episodes"]
    assert len(imported.episodes) == len(sent_eps)
    assert [e.split for e in imported.episodes] == ["train"] * 6 + ["test"] * 2
    for got, want in zip(imported.episodes, sent_eps):
        assert got.goal == want.goal and got.subject == SUBJECT  # the goal the hand stopped at
        np.testing.assert_array_equal(got.hand, want.hand)
        np.testing.assert_allclose(np.diff(got.t), np.diff(want.t), atol=1e-9)
        goals = imported.goals_of(got)
        np.testing.assert_array_equal(goals.positions, session_run["dataset"].goals_of(want).positions)
        assert goals.ids == session_run["dataset"].goals_of(want).ids
        np.testing.assert_allclose(got.gaze_t - got.t[0], want.gaze_t - want.t[0], atol=1e-9)  # onset-relative
        valid = np.isfinite(want.gaze).all(axis=1)
        np.testing.assert_array_equal(np.isfinite(got.gaze).all(axis=1), valid)
        np.testing.assert_array_equal(got.gaze[valid], want.gaze[valid])
    model = work / "model.json"
    code = main(["train", "--data", str(out), "--out", str(model), "--steps-trajectory", "30", "--steps-goal", "10",
                 "--quiet"])
    assert code == 0, capsys.readouterr().err
    from intentd.daemon.model.loader import load_model

    served = load_model(model)
    test_episode = imported.split("test")[0]
    track, post = served.new_track(), served.new_posterior(imported.goals_of(test_episode).positions)
    for t, p in zip(test_episode.t, test_episode.hand):
        post.observe(float(t), p)
        for _, x in track.push(float(t), p):
            post.update(x)
    assert abs(post.probabilities.sum() - 1) < 1e-9
    code = main(["eval", "--data", str(out), "--split", "--methods", "nearest_goal", "direction",
                 "--json", str(work / "eval.json")])
    assert code == 0, capsys.readouterr().err
    scores = json.loads((work / "eval.json").read_text())["methods"]
    assert scores["nearest_goal"]["accuracy"][-1] == 1.0  # reaches end at their goal


def test_import_detects_reaches_without_markers_and_counts_what_it_skips(tmp_path):
    """Without markers the daemon's speed detector segments the stream; unlabelled reaches are skipped."""
    dataset = synth.synthesise("handover", 8, 1, 5)
    path = tmp_path / "s.mcap"
    t0 = 1_000_000_000
    with SessionWriter(path, PREFIX) as writer:
        clock, seq = 1.0, 0
        goals = dataset.goals_of(dataset.episodes[0])
        writer.add(f"{PREFIX}/goals/{goals.name}", m.encode_goal_set(m.GoalSetMsg(
            t=0.0, seq=0, name=goals.name, ids=goals.ids, positions=tuple(map(tuple, goals.positions.tolist())))), t0)
        for k, e in enumerate(dataset.episodes):
            hand = e.hand.copy()
            if k == 3:
                hand[-5:] = hand[-5] + np.array([0.0, 0.0, 0.5])  # stops 0.5 m above every goal: no label
            rest = np.repeat(hand[:1], 15, axis=0)  # at rest before the reach
            still = np.repeat(hand[-1:], 15, axis=0)  # and after it
            for p in np.concatenate([rest, hand, still]):
                writer.add(keys.hand_key(PREFIX, SUBJECT), m.encode_hand(m.HandSample(t=clock, seq=seq, p=tuple(p))),
                           t0 + int(clock * 1e9))
                clock, seq = clock + 1 / 30, seq + 1
            clock += 2.0
    from intentd.tools.import_mcap import build_dataset

    got, skipped = build_dataset(read_recording(path), name="s", goal_set_name=goals.name)
    assert skipped["episode without a label"] == 1
    assert [e.goal for e in got.episodes] == [e.goal for k, e in enumerate(dataset.episodes) if k != 3]
    assert all(e.split == "train" for e in got.episodes)


def test_key_kinds():
    assert key_kind("p", "p/alice/hand") == ("hand", "alice")
    assert key_kind("p", "p/alice/robot/state") == ("robot/state", "alice")
    assert key_kind("p", "p/goals/table") == ("goal_set", None)
    assert key_kind("p", "p/@daemon/d/status") == ("status", None)
    assert key_kind("p", "p/@daemon/d/errors") == ("errors", None)
    assert key_kind("p", "p/alice/label") == ("label", "alice")
    assert key_kind("p", "p/alice/elsewhere") == ("other", None)


def test_record_refuses_a_bad_prefix_and_replay_a_missing_file(tmp_path, capsys):
    assert main(["record", "--out", str(tmp_path / "x.mcap"), "--prefix", "bad*prefix"]) == 2
    assert "prefix" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "none.mcap")]) == 2
    assert "none.mcap" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert main(["import", "mcap", str(tmp_path / "junk.mcap"), str(tmp_path / "out")]) == 2
    assert "junk.mcap" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", ["taken", "label"])
def test_import_takes_labels_from_a_label_key(tmp_path, suffix):
    """``--label-key``: the first {goal, t} map on {prefix}/{subject}/SUFFIX within an episode labels it,
    wherever the hand stopped; a label outside the goal set is skipped and counted. ``label``: the
    protocol's own label messages (a reset among them labels nothing)."""
    dataset = synth.synthesise("handover", 4, 1, 6)
    goals = dataset.goals_of(dataset.episodes[0])
    path = tmp_path / "labels.mcap"
    with SessionWriter(path, PREFIX) as writer:
        writer.add(keys.goals_key(PREFIX, SUBJECT), m.encode_goal_set(m.GoalSetMsg(
            t=0.0, seq=0, name=goals.name, ids=goals.ids, positions=tuple(map(tuple, goals.positions.tolist())))))
        clock, seq, told = 1.0, 0, []
        for k, e in enumerate(dataset.episodes):
            for i, p in enumerate(e.hand):
                writer.add(keys.hand_key(PREFIX, SUBJECT), m.encode_hand(m.HandSample(
                    t=clock, seq=seq, p=tuple(p), reach="start" if i == 0 else None)))
                if i == 3:  # the scene manager says what was taken: not the goal the hand went to
                    label = "nowhere" if k == 2 else goals.ids[(goals.ids.index(e.goal) + 1) % len(goals.ids)]
                    told.append(label)
                    if suffix == "label":
                        writer.add(keys.label_key(PREFIX, SUBJECT), m.encode_label(m.Label(t=clock, seq=k, goal=label)))
                        writer.add(keys.label_key(PREFIX, SUBJECT), m.encode_label(m.Label(t=clock, seq=k, reset=True)))
                    else:
                        writer.add(f"{PREFIX}/{SUBJECT}/taken", msgpack.packb({"goal": label, "t": clock}))
                clock, seq = clock + 1 / 30, seq + 1
            clock += 1.0
    assert main(["import", "mcap", str(path), str(tmp_path / "out"), "--label-key", suffix]) == 0
    got = read_dataset(tmp_path / "out")
    assert [e.goal for e in got.episodes] == [g for k, g in enumerate(told) if k != 2]
    from intentd.tools.import_mcap import build_dataset

    _, skipped = build_dataset(read_recording(path), name="x", label_key=suffix)
    assert skipped == {"label not in the goal set": 1}


def test_a_recorder_killed_before_any_message_leaves_a_readable_file(tmp_path):
    work = short_tempdir("mcap-empty-")
    try:
        rec = Proc(cli("record", "--out", str(work / "empty.mcap"), "--prefix", "quiet",
                       "--listen", f"unixsock-stream/{work / 'r.sock'}"), work / "r.log")
        rec.wait_for("recording")
        assert rec.stop(signal.SIGKILL) == -signal.SIGKILL
        recording = read_recording(work / "empty.mcap")
        assert recording.prefix == "quiet" and recording.protocol_version == "1"
        assert recording.messages == [] and not recording.complete
    finally:
        shutil.rmtree(work, ignore_errors=True)
