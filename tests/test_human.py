"""``intentd sim human`` in its own process: what it publishes equals the dataset it read."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from intentd.protocol import messages as msgs
from intentd.protocol.dataset import write_dataset
from intentd.sim_bridge.session import session_config
from intentd.sim_bridge.human import episode_messages, episode_start, select_episodes
from intentd.tools.synth import synthesise


@pytest.fixture(scope="module")
def dataset():
    return synthesise("handover", 6, 2, 3)


def test_episode_messages_are_time_ordered_and_marked(dataset) -> None:
    episode = next(e for e in dataset.episodes if e.gaze is not None)
    items = episode_messages(episode, dataset.goals_of(episode), offset=10.0, hand_seq=5, gaze_seq=0)
    times = [t for t, _, _ in items]
    assert times == sorted(times)
    hands = [m for _, kind, m in items if kind == "hand"]
    assert hands[0].reach == "start" and all(h.reach is None for h in hands[1:])
    assert [h.seq for h in hands] == list(range(5, 5 + len(episode.t)))
    np.testing.assert_array_equal([h.t for h in hands], episode.t + 10.0)
    gazes = [m for _, kind, m in items if kind == "gaze"]
    invalid = ~np.all(np.isfinite(episode.gaze), axis=1)
    assert [not g.valid for g in gazes] == invalid.tolist()
    assert episode_start(episode) <= episode.t[0]


def test_select_episodes(dataset) -> None:
    assert len(select_episodes(dataset, "all")) == 6
    assert all(e.split == "train" for e in select_episodes(dataset, "train"))
    assert len(select_episodes(dataset, "all", limit=2)) == 2
    with pytest.raises(ValueError, match="train, valid, test or all"):
        select_episodes(dataset, "everything")


def test_publishes_the_dataset_over_zenoh(tmp_path: Path, dataset) -> None:
    data = tmp_path / "data"
    write_dataset(dataset, data)
    socket = f"unixsock-stream/{tmp_path / 'human.sock'}"
    received: dict[str, list] = {"goals": [], "hand": [], "gaze": []}
    with zenoh.open(session_config([], [socket])) as session:
        subs = {kind: session.declare_subscriber(f"intentd/*/{kind}", zenoh.handlers.FifoChannel(100_000))
                for kind in received}
        proc = subprocess.Popen(
            [sys.executable, "-m", "intentd.tools.cli", "sim", "human", "--data", str(data), "--episodes", "all",
             "--speed", "20", "--gap", "0.5", "--subject", "s07", "--connect", socket, "--wait-subscribers", "20"],
            stderr=subprocess.PIPE, text=True)
        try:
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, err
        time.sleep(0.3)
        decode = {"goals": msgs.decode_goal_set, "hand": msgs.decode_hand, "gaze": msgs.decode_gaze}
        for kind, sub in subs.items():
            while (s := sub.try_recv()) is not None:
                assert str(s.key_expr) == f"intentd/s07/{kind}"
                message = decode[kind](s.payload.to_bytes())
                assert not isinstance(message, msgs.DecodeError), message
                received[kind].append(message)
    episodes = dataset.episodes
    assert len(received["goals"]) == len(episodes)
    assert received["goals"][0].ids == ("yellow", "black", "red", "green")
    hands = received["hand"]
    assert len(hands) == sum(len(e.t) for e in episodes)
    starts = [i for i, h in enumerate(hands) if h.reach == "start"]
    assert starts == list(np.cumsum([0] + [len(e.t) for e in episodes[:-1]]))
    # One continuous, increasing clock for the subject; within an episode the recorded spacing.
    t = np.array([h.t for h in hands])
    assert np.all(np.diff(t) > 0)
    for k, episode in enumerate(episodes):
        chunk = hands[starts[k]: starts[k] + len(episode.t)]
        np.testing.assert_array_equal([h.p for h in chunk], episode.hand)  # exact float64 round trip
        np.testing.assert_allclose(np.diff([h.t for h in chunk]), np.diff(episode.t), atol=1e-12)
        # The goal set came before the reach started.
        assert received["goals"][k].t <= chunk[0].t
    n_gaze = sum(len(e.gaze_t) for e in episodes if e.gaze_t is not None)
    assert len(received["gaze"]) == n_gaze
    n_invalid = sum(int((~np.all(np.isfinite(e.gaze), axis=1)).sum()) for e in episodes if e.gaze is not None)
    assert sum(not g.valid for g in received["gaze"]) == n_invalid
    assert "6/6" in err


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    from intentd.tools.cli import main

    assert main(["sim", "human", "--data", str(tmp_path / "missing")]) == 2
    assert main(["sim", "human", "--data", str(tmp_path), "--speed", "0"]) == 2
