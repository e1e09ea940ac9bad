"""Scale-out over Zenoh, every node its own process: a router (zenoh-python in router mode on a
loopback TCP port), daemons in client mode, publishers and a subscriber connected to the router.

Router deployment: a client-mode daemon listens nowhere, so several share a host. Static sharding:
daemons serving disjoint subject chunks each answer their own subjects only.
"""
from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.tools.bench_failover import wait_until
from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir, write_random_model
from intentd.tools.router import RouterProcess, free_tcp_endpoint

PREFIX = "scale"
GOALS = np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]])


@pytest.fixture(scope="module")
def workdir():
    path = short_tempdir("intentd-scale-")
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def model_file(workdir):
    return write_random_model(workdir / "model.json", dt=1 / 60)


@pytest.fixture(scope="module")
def router(workdir):
    r = RouterProcess(workdir, free_tcp_endpoint())
    yield r
    r.stop()


def write_config(workdir: Path, model_file: Path, name: str, extra: str = "") -> Path:
    """A client-mode daemon configuration without any listen endpoint (the router's is added by flag)."""
    path = workdir / f"{name}.toml"
    path.write_text(f'[daemon]\nmodel = "{model_file}"\nid = "{name}"\nprefix = "{PREFIX}"\nstatus_period_s = 0.2\n'
                    f"{extra}"
                    '[goal_sets.table]\nids = ["left", "centre", "right"]\n'
                    "positions = [[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]]\n")
    return path


def start_client_daemon(workdir, model_file, router, name: str, extra: str = "") -> DaemonProcess:
    config = write_config(workdir, model_file, name, extra)
    daemon = DaemonProcess(["--config", str(config), "--mode", "client", "--connect", router.endpoint], workdir,
                           watchdog_usec=None)
    daemon.wait_ready()
    return daemon


class Answers:
    """A subscriber session on the router: every prediction received, as (arrival, subject, seq, state)."""

    def __init__(self, endpoint: str):
        self.session = zenoh.open(client_config([endpoint], mode="client"))
        self.lock = threading.Lock()
        self.rows: list[tuple[float, str, int, str]] = []

        def on_prediction(sample):
            obj = msgpack.unpackb(sample.payload.to_bytes())
            with self.lock:
                self.rows.append((time.monotonic(), obj["subject"], obj["seq"], obj["state"]))

        self.sub = self.session.declare_subscriber(keys.prediction_selector(PREFIX), on_prediction)

    def subjects(self) -> set[str]:
        with self.lock:
            return {r[1] for r in self.rows}

    def of(self, subject: str) -> list[tuple[float, str, int, str]]:
        with self.lock:
            return [r for r in self.rows if r[1] == subject]

    def close(self) -> None:
        self.session.close()


def send_samples(session, subject: str, n: int, t0: float, rate: float = 60.0) -> None:
    """``n`` hand samples of a reach to the centre goal (plain puts: the publisher declares nothing)."""
    start = np.array([0.1, 0.0, 0.2])
    for i in range(n):
        s = min(1.0, i / max(1, n - 1))
        p = start + (GOALS[1] - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)
        sample = m.HandSample(t=t0 + i / rate, seq=i, p=tuple(map(float, p)), reach="start" if i == 0 else None)
        session.put(keys.hand_key(PREFIX, subject), m.encode_hand(sample))
        time.sleep(1 / rate)


def wait_for(predicate, timeout: float = 20.0) -> bool:
    return wait_until(predicate, timeout)


def test_client_mode_daemons_listen_nowhere_and_share_a_host_behind_a_router(workdir, model_file, router):
    # two client-mode daemons with the default [zenoh] listen: neither binds a port (the old default
    # endpoint would have refused the second one with "Address already in use")
    first = start_client_daemon(workdir, model_file, router, "client-a", '[zenoh]\nlisten = []\n')
    second = start_client_daemon(workdir, model_file, router, "client-b")
    answers = Answers(router.endpoint)
    try:
        for daemon in (first, second):  # the "ready" log line follows READY=1
            assert wait_for(lambda: f"client, listening on nothing, connecting to {router.endpoint}" in daemon.log(),
                            10), daemon.log()
        with zenoh.open(client_config([router.endpoint], mode="client")) as publisher:
            # both daemons answer (same prefix, every subject): each sample is answered twice
            assert wait_for(lambda: len(list(publisher.liveliness().get(keys.alive_selector(PREFIX), timeout=2))) == 2)
            send_samples(publisher, "hana", 30, t0=100.0)
            assert wait_for(lambda: len(answers.of("hana")) >= 60), (len(answers.of("hana")), first.log())
        seqs = [r[2] for r in answers.of("hana")]
        assert all(seqs.count(s) == 2 for s in range(30))
    finally:
        answers.close()
        assert first.stop() == 0 and second.stop() == 0


def test_static_shards_serve_disjoint_subject_chunks(workdir, model_file, router):
    cell_a = start_client_daemon(workdir, model_file, router, "cell-a", 'subjects = "cell-a-$*"\n')
    cell_b = start_client_daemon(workdir, model_file, router, "cell-b", 'subjects = "cell-b-$*"\n')
    answers = Answers(router.endpoint)
    try:
        with zenoh.open(client_config([router.endpoint], mode="client")) as publisher:
            # each daemon subscribes to its own chunk only: the router routes a key to one of them
            for subject in ("cell-a-1", "cell-b-1"):
                pub = publisher.declare_publisher(keys.hand_key(PREFIX, subject))
                assert wait_for(lambda: pub.matching_status.matching), subject
                pub.undeclare()
            orphan = publisher.declare_publisher(keys.hand_key(PREFIX, "cell-c-1"))
            time.sleep(0.5)
            assert not orphan.matching_status.matching  # nobody serves cell-c-*
            for subject in ("cell-a-1", "cell-a-2", "cell-b-1", "cell-c-1"):
                send_samples(publisher, subject, 20, t0=200.0, rate=120.0)
            assert wait_for(lambda: all(len(answers.of(s)) >= 20 for s in ("cell-a-1", "cell-a-2", "cell-b-1")))
            time.sleep(0.3)
        assert answers.subjects() == {"cell-a-1", "cell-a-2", "cell-b-1"}
        for subject in ("cell-a-1", "cell-a-2", "cell-b-1"):
            # every sample answered once (the reach's idle end, when the stream stops, is one more)
            assert sorted(r[2] for r in answers.of(subject) if r[3] == "reaching") == list(range(20)), subject
        with zenoh.open(client_config([router.endpoint], mode="client")) as probe:
            def status(daemon_id):
                replies = list(probe.get(keys.status_key(PREFIX, daemon_id), timeout=5))
                return m.decode_status(replies[0].ok.payload.to_bytes())

            assert status("cell-a").samples == 40 and status("cell-b").samples == 20  # receiving divided
    finally:
        answers.close()
        assert cell_a.stop() == 0 and cell_b.stop() == 0


# --- a group: three members behind the router, one killed and started again ---------------------------


def test_group_splits_subjects_fails_over_on_sigkill_and_rejoins_without_double_answers(workdir, model_file):
    from intentd.daemon.sharding import announce_key, owners
    from intentd.tools.bench_failover import Answers as GroupAnswers
    from intentd.tools.bench_failover import Cluster, Publisher, analyse

    prefix, rate = "grp", 60.0
    subjects = [f"worker-{i}" for i in range(9)]
    ids = ["d1", "d2", "d3"]
    cluster = Cluster(workdir, prefix, "line-1", model_file)
    answers = publisher = None
    try:
        for daemon_id in ids:
            cluster.start(daemon_id)
        answers = GroupAnswers(cluster.endpoint, prefix)
        publisher = Publisher(workdir, cluster.endpoint, prefix, subjects, rate)  # plain puts, its own process
        started = time.monotonic()
        assert wait_for(lambda: answers.answered_since(started) >= set(subjects), 30), answers.answered_since(started)

        with zenoh.open(client_config([cluster.endpoint], mode="client")) as probe:
            seen: dict[str, object] = {}  # the last status subjects of each member, for the failure message

            def served(members):
                """Each member tracks exactly the subjects rendezvous hashing gives it (status)."""
                want = owners(subjects, members)
                ok = True
                for daemon_id in members:
                    replies = list(probe.get(keys.status_key(prefix, daemon_id), timeout=5))
                    if len(replies) != 1 or replies[0].ok is None:
                        seen[daemon_id] = "no status"
                        ok = False
                        continue
                    status = m.decode_status(replies[0].ok.payload.to_bytes())
                    seen[daemon_id] = (sorted(status.subjects), sorted(s for s, o in want.items() if o == daemon_id))
                    ok &= set(status.subjects) == {s for s, o in want.items() if o == daemon_id}
                return ok

            assert wait_for(lambda: served(ids), 15), seen
            # an intent-aware client announces a subject before its first sample: exactly one member
            # (its owner) declares its keys at once
            token = probe.liveliness().declare_token(announce_key(prefix, "newcomer"))

            def holders(subject):
                return [r for r in probe.get(keys.prediction_key(prefix, subject), timeout=2)]

            assert wait_for(lambda: len(holders("newcomer")) == 1, 10)
            token.undeclare()

            share = owners(subjects, ids)
            victim = max(ids, key=lambda d: (sum(o == d for o in share.values()), d))
            moved = [s for s, o in share.items() if o == victim]
            assert moved
            t_kill = time.monotonic()
            cluster.kill(victim)
            survivors = [d for d in ids if d != victim]
            assert wait_for(lambda: answers.answered_since(t_kill + 0.5) >= set(subjects), 15)
            assert wait_for(lambda: served(survivors), 15), (seen, cluster.daemons[survivors[0]].log()[-3000:])
            time.sleep(1.0)
            t_rejoin = time.monotonic()
            cluster.start(victim)  # the same id again
            assert wait_for(lambda: served(ids), 15), (seen, {d: cluster.daemons[d].log()[-2000:] for d in ids})
            time.sleep(1.5)
            t_end = time.monotonic()
        rows = answers.snapshot()
        before = analyse(rows, subjects, started + 1.0, t_kill)
        kill = analyse(rows, subjects, t_kill, t_rejoin)
        rejoin = analyse(rows, subjects, t_rejoin, t_end)
        assert not kill.unanswered and not rejoin.unanswered
        # generous bounds (a loaded machine must not fail this); `intentd bench failover` measures
        assert kill.worst_gap[1] < 3.0, kill.max_gap_s
        assert rejoin.worst_gap[1] < 3.0, rejoin.max_gap_s
        assert sum(before.duplicates.values()) == 0 and sum(kill.duplicates.values()) == 0, (before, kill)
        # break before make: a subject moving to the joiner is not answered twice for more than a tick
        assert rejoin.worst_duplicates[1] <= 1, rejoin.duplicates
    finally:
        if publisher is not None:
            publisher.stop()
        if answers is not None:
            answers.close()
        cluster.close()
