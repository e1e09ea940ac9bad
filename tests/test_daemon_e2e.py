"""`intentd run` in its own process over real Zenoh (unix sockets), driven from this process.

The daemon gets a notify socket of the test's own, WATCHDOG_USEC and WATCHDOG_PID (its own PID);
samples are published from a separate session; what comes back is decoded and compared with the
offline path on the same model file.
"""
from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from intentd.daemon.model.loader import load_model
from intentd.protocol import keys
from intentd.protocol import messages as m
from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir, write_random_model

GOALS = np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]])
PREFIX = "e2e"


def reach(goal, t0, rate=90.0, duration=0.6, seed=0):
    rng = np.random.default_rng(seed)
    n = int(duration * rate)
    t = t0 + np.arange(n) / rate + rng.uniform(-0.002, 0.002, n)
    t[0] = t0
    s = np.clip((t - t0) / duration, 0, 1)[:, None]
    start = np.array([0.1, 0.0, 0.2])
    return t, start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5) + rng.normal(0, 0.001, (n, 3))


class Client:
    """A peer session connected to the daemon, collecting its predictions and error reports."""

    def __init__(self, endpoint: str):
        self.session = zenoh.open(client_config([endpoint]))
        self.lock = threading.RLock()
        self.predictions: list[m.Prediction] = []
        self.errors: list[m.ErrorReport] = []
        self.statuses: list[m.Status] = []

        def keep(decoder, into):
            def on_sample(sample):
                msg = decoder(sample.payload.to_bytes())
                assert not isinstance(msg, m.DecodeError), msg
                with self.lock:
                    into.append(msg)

            return on_sample

        self.subs = [
            self.session.declare_subscriber(keys.prediction_selector(PREFIX), keep(m.decode_prediction, self.predictions)),
            self.session.declare_subscriber(keys.errors_selector(PREFIX), keep(m.decode_error, self.errors)),
            self.session.declare_subscriber(keys.status_selector(PREFIX), keep(m.decode_status, self.statuses)),
        ]
        self.pubs: dict[str, object] = {}

    def publisher(self, key: str):
        if key not in self.pubs:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            assert pub.matching_status.matching, f"the daemon never subscribed to {key}"
            self.pubs[key] = pub
        return self.pubs[key]

    def put(self, key: str, payload: bytes) -> None:
        self.publisher(key).put(payload)

    def send_reach(self, subject: str, t, p, seq0: int = 0, markers: bool = True, end: bool = False) -> None:
        key = keys.hand_key(PREFIX, subject)
        for i in range(len(t)):
            marker = "start" if markers and i == 0 else ("end" if end and i == len(t) - 1 else None)
            sample = m.HandSample(t=float(t[i]), seq=seq0 + i, p=tuple(map(float, p[i])), reach=marker)
            self.put(key, m.encode_hand(sample))

    def query(self, key: str, timeout: float = 5.0):
        replies = list(self.session.get(key, timeout=timeout))
        return replies

    def status(self) -> m.Status:
        replies = self.query(keys.status_key(PREFIX, "d1"))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        return m.decode_status(replies[0].ok.payload.to_bytes())

    def wait(self, predicate, timeout: float = 15.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return True
            time.sleep(0.01)
        with self.lock:
            return predicate()

    def of(self, subject: str, state: str = "reaching") -> list[m.Prediction]:
        with self.lock:
            return [p for p in self.predictions if p.subject == subject and p.state == state]

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def workdir():
    path = short_tempdir("intentd-e2e-")
    yield path
    for child in sorted(path.rglob("*"), reverse=True):
        child.unlink() if not child.is_dir() else child.rmdir()
    path.rmdir()


@pytest.fixture(scope="module")
def model_file(workdir):
    return write_random_model(workdir / "model.json", dt=1 / 60)


def start_daemon(workdir: Path, model_path: Path, name: str, extra: list[str] = (), watchdog_usec=400_000):
    endpoint = f"unixsock-stream/{workdir}/{name}.sock"
    config = workdir / f"{name}.toml"
    config.write_text(f'[daemon]\nmodel = "{model_path}"\nid = "d1"\nprefix = "{PREFIX}"\nstatus_period_s = 0.2\n'
                      '[goal_sets.table]\nids = ["left", "centre", "right"]\n'
                      "positions = [[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]]\n")
    daemon = DaemonProcess(["--config", str(config), "--listen", endpoint, *extra], workdir, watchdog_usec=watchdog_usec)
    daemon.wait_ready()
    return daemon, endpoint, config


@pytest.fixture(scope="module")
def running(workdir, model_file):
    daemon, endpoint, config = start_daemon(workdir, model_file, "main")
    client = Client(endpoint)
    try:
        yield daemon, client
    finally:
        client.close()
        daemon.stop()


def test_ready_watchdog_and_status_lines(running):
    daemon, client = running
    assert daemon.notify.lines("READY=1")
    assert daemon.notify.wait_for("WATCHDOG=1", count=2, timeout=10), daemon.log()
    assert daemon.notify.wait_for("STATUS=", count=1, timeout=10)


def test_predictions_equal_the_offline_path(running, model_file, offline):
    daemon, client = running
    model = load_model(model_file)
    episodes = [reach(GOALS[g], t0=100.0 + 10 * k, seed=k) for k, g in enumerate([0, 2])]
    for k, (t, p) in enumerate(episodes):
        client.send_reach("alice", t, p, seq0=1000 * k)
    total = sum(len(t) for t, _ in episodes)
    assert client.wait(lambda: len(client.of("alice")) >= total), daemon.log()
    got = {(p.seq): p for p in client.of("alice")}
    for k, (t, p) in enumerate(episodes):
        want = offline(model, t, p, GOALS)
        rows = np.array([got[1000 * k + i].prob for i in range(len(t))])
        np.testing.assert_allclose(rows, want, rtol=0, atol=1e-9)
    assert all(p.ids == ("left", "centre", "right") for p in got.values())


def test_goal_set_change_mid_stream(running, model_file, offline):
    daemon, client = running
    model = load_model(model_file)
    t, p = reach(GOALS[1], t0=200.0, seed=7)
    half = len(t) // 2
    client.send_reach("carol", t[:half], p[:half])
    assert client.wait(lambda: len(client.of("carol")) >= half)
    shelf = np.array([[0.3, 0.3, 0.2], [0.6, 0.0, 0.1]])
    change = m.GoalSetMsg(t=200.0, seq=0, name="shelf", ids=("top", "bottom"), positions=shelf)
    client.put(keys.goals_key(PREFIX, "carol"), m.encode_goal_set(change))
    key = keys.hand_key(PREFIX, "carol")
    for i in range(half, len(t)):
        client.put(key, m.encode_hand(m.HandSample(t=float(t[i]), seq=i, p=tuple(map(float, p[i])))))
    assert client.wait(lambda: any(x.goal_set == "shelf" and x.seq == len(t) - 1 for x in client.of("carol")))
    after = {x.seq: x for x in client.of("carol") if x.goal_set == "shelf"}
    assert all(x.ids == ("top", "bottom") for x in after.values())
    want = offline(model, t, p, shelf)
    np.testing.assert_allclose([after[i].prob for i in range(half, len(t))], want[half:], atol=1e-9, rtol=0)


def test_late_joiner_gets_the_last_prediction_and_subjects_declare_nothing(running):
    """A late joiner asks for the last prediction (a get on the subject's prediction key); the
    daemon declares nothing per subject (no publisher, no cache, no liveliness token), so a
    subject's cost does not grow with the subjects that came before."""
    daemon, client = running
    t, p = reach(GOALS[0], t0=300.0, seed=3)
    client.send_reach("dave", t, p)
    assert client.wait(lambda: len(client.of("dave")) >= len(t))
    last = client.of("dave")[-1]
    replies = list(client.session.get(keys.prediction_key(PREFIX, "dave"), timeout=5))
    got = [m.decode_prediction(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    # the last prediction (or, once the hand went stale, the idle one that followed it for the
    # same sample)
    assert len(got) == 1 and got[0].seq == last.seq
    with client.lock:
        published = [x for x in client.predictions if x.subject == "dave" and x.seq == last.seq]
    assert any(np.array_equal(got[0].prob, x.prob) and got[0].state == x.state for x in published)
    unknown = list(client.session.get(keys.prediction_key(PREFIX, "nobody-yet"), timeout=5))
    assert len(unknown) == 1 and unknown[0].err is not None
    # an advanced publisher's token would live at {prefix}/{subject}/prediction/@adv/pub/...
    tokens = [str(r.ok.key_expr) for r in client.session.liveliness().get(f"{PREFIX}/*/prediction/@adv/**", timeout=5)
              if r.ok is not None]
    assert tokens == [], tokens


def test_belief_and_status_queryables_and_liveliness(running):
    daemon, client = running
    t, p = reach(GOALS[2], t0=400.0, seed=4)
    client.send_reach("erin", t, p)
    assert client.wait(lambda: len(client.of("erin")) >= len(t))
    replies = client.query(keys.belief_key(PREFIX, "erin"))
    assert len(replies) == 1 and replies[0].ok is not None
    belief = m.decode_belief(replies[0].ok.payload.to_bytes())
    assert isinstance(belief, m.Belief)
    last = client.of("erin")[-1]
    assert belief.seq == last.seq and np.array_equal(belief.prob, last.prob)
    assert belief.steps == len(t)
    unknown = client.query(keys.belief_key(PREFIX, "nobody"))
    assert len(unknown) == 1 and unknown[0].err is not None
    status = client.status()
    assert status.daemon == "d1" and "erin" in status.subjects and status.samples >= len(t)
    assert client.wait(lambda: len(client.statuses) >= 1)  # the periodic put too
    alive = list(client.session.liveliness().get(keys.alive_selector(PREFIX), timeout=5))
    assert [str(r.ok.key_expr) for r in alive if r.ok is not None] == [keys.alive_key(PREFIX, "d1")]


def test_bad_input_is_reported_and_the_stream_keeps_flowing(running):
    daemon, client = running
    before = client.status()
    key = keys.hand_key(PREFIX, "frank")
    client.put(key, b"\xc1\xc1 not msgpack")
    client.put(key, m.msgpack.packb({"v": 1, "kind": "hand", "t": 1.0, "seq": 0, "p": [float("inf"), 0, 0]}))
    client.put(keys.gaze_key(PREFIX, "frank"), b"")
    assert client.wait(lambda: len([e for e in client.errors if e.key.startswith(f"{PREFIX}/frank")]) >= 3)
    reasons = sorted(e.reason for e in client.errors if e.key.startswith(f"{PREFIX}/frank"))
    assert reasons == ["malformed-msgpack", "malformed-msgpack", "not-finite"]
    t, p = reach(GOALS[0], t0=500.0, seed=5)
    client.send_reach("frank", t, p)
    assert client.wait(lambda: len(client.of("frank")) >= len(t))
    after = client.status()
    assert after.malformed - before.malformed == 3
    assert after.samples - before.samples == 3 + len(t)


def test_sighup_with_a_corrupt_model_keeps_serving(workdir, model_file):
    corrupt = workdir / "model-reload.json"
    corrupt.write_bytes(model_file.read_bytes())
    daemon, endpoint, config = start_daemon(workdir, corrupt, "reload", watchdog_usec=None)
    client = Client(endpoint)
    try:
        corrupt.write_text('{"format": "intentd-model", "version": 1, "kind": "inverse-lqr", "dt": ')
        daemon.signal(signal.SIGHUP)
        assert daemon.notify.wait_for("RELOADING=1", timeout=10)
        assert daemon.notify.wait_for("READY=1", count=2, timeout=10)
        t, p = reach(GOALS[0], t0=600.0, seed=6)
        client.send_reach("gina", t, p)
        assert client.wait(lambda: len(client.of("gina")) >= len(t)), daemon.log()
        assert "reload refused" in daemon.log()
        # a valid model again: the reload is taken
        corrupt.write_bytes(model_file.read_bytes())
        daemon.signal(signal.SIGHUP)
        assert daemon.notify.wait_for("READY=1", count=3, timeout=10)
        assert client.wait(lambda: client.status().model["runtime.reloads"] == 1)
    finally:
        client.close()
        rc = daemon.stop()
    assert rc == 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_stop_cleanly_with_stopping(workdir, model_file, sig):
    daemon, endpoint, config = start_daemon(workdir, model_file, f"term{int(sig)}")
    daemon.signal(sig)
    rc = daemon.proc.wait(timeout=10)
    assert rc == 0, daemon.log()
    assert daemon.notify.wait_for("STOPPING=1", timeout=2)
    daemon.stop()


def test_invalid_config_exits_2_naming_the_key(workdir, model_file):
    bad = workdir / "bad.toml"
    bad.write_text("[daemon]\nbudget_ms = 'soon'\n")
    daemon = DaemonProcess(["--config", str(bad)], workdir, watchdog_usec=None)
    assert daemon.proc.wait(timeout=30) == 2
    assert "daemon.budget_ms" in daemon.log()
    daemon.stop()


def test_client_mode_through_a_router(workdir, model_file):
    router_ep = f"unixsock-stream/{workdir}/router.sock"
    router = zenoh.open(client_config([], [router_ep], mode="router"))
    daemon = None
    try:
        daemon, _, _ = start_daemon(workdir, model_file, "client-mode",
                                    ["--mode", "client", "--connect", router_ep], watchdog_usec=None)
        client = Client(router_ep)
        try:
            t, p = reach(GOALS[1], t0=700.0, seed=8)
            client.send_reach("hank", t, p)
            assert client.wait(lambda: len(client.of("hank")) >= len(t)), daemon.log()
        finally:
            client.close()
    finally:
        if daemon is not None:
            assert daemon.stop() == 0
        router.close()


def test_zenoh_json5_file_replaces_the_session_settings(workdir, model_file):
    endpoint = f"unixsock-stream/{workdir}/json5.sock"
    zconf = workdir / "zenoh.json5"
    # JSON5: comments and unquoted keys
    zconf.write_text("{ mode: 'peer', // a comment\n listen: { endpoints: ['" + endpoint + "'] },\n"
                     " scouting: { multicast: { enabled: false } } }\n")
    daemon, _, _ = start_daemon(workdir, model_file, "json5-ignored", ["--zenoh-config", str(zconf)],
                                watchdog_usec=None)
    client = Client(endpoint)
    try:
        t, p = reach(GOALS[2], t0=800.0, seed=9)
        client.send_reach("ivy", t, p)
        assert client.wait(lambda: len(client.of("ivy")) >= len(t)), daemon.log()
        assert not (workdir / "json5-ignored.sock").exists()  # the [zenoh] / --listen keys were not used
    finally:
        client.close()
        assert daemon.stop() == 0


def served_by_the_packaged_model(workdir, subject: str, t, p, end: bool = False) -> np.ndarray:
    """(T, G) what a daemon serving the packaged model (the default: no model in its config)
    publishes for one marked reach of ``subject`` over the three goals (``end``: its last sample
    marked reach "end" too)."""
    endpoint = f"unixsock-stream/{workdir}/{subject}.sock"
    config = workdir / f"{subject}.toml"
    config.write_text(f'[daemon]\nid = "d1"\nprefix = "{PREFIX}"\n'
                      '[goal_sets.table]\nids = ["left", "centre", "right"]\n'
                      "positions = [[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]]\n")
    daemon = DaemonProcess(["--config", str(config), "--listen", endpoint], workdir, watchdog_usec=None)
    daemon.wait_ready()
    client = Client(endpoint)
    try:
        client.send_reach(subject, t, p, end=end)
        assert client.wait(lambda: len(client.of(subject)) >= len(t)), daemon.log()
        got = {x.seq: x.prob for x in client.of(subject)}
        return np.array([got[i] for i in range(len(t))])
    finally:
        client.close()
        assert daemon.stop() == 0


def packaged_model():
    from intentd.daemon.model.loader import default_model_path

    if not default_model_path().exists():
        pytest.skip("no packaged default model in this tree")
    return load_model(default_model_path())


def test_packaged_model_serves_predictions_equal_to_offline(workdir, offline):
    model = packaged_model()
    t, p = reach(GOALS[0], t0=900.0, seed=10)
    np.testing.assert_allclose(served_by_the_packaged_model(workdir, "jo", t, p), offline(model, t, p, GOALS),
                               atol=1e-9, rtol=0)


def test_a_reach_that_stops_at_a_goal_and_leaves_is_held_over_zenoh_as_offline(workdir, offline):
    """The packaged model's arrival (cues.Arrival): a reach to the left goal, a rest there, then
    the hand leaving for the right goal, one marked reach. The daemon publishes the held belief
    exactly as the offline path does."""
    model = packaged_model()
    assert model.evidence.cues is not None and model.evidence.cues.arrival is not None
    t, p = reach(GOALS[0], t0=950.0, seed=11)
    rest_t = t[-1] + np.arange(1, 28) / 90.0
    heading = (GOALS[2] - p[-1]) / np.linalg.norm(GOALS[2] - p[-1])
    leave_t = rest_t[-1] + np.arange(1, 37) / 90.0
    leave_p = p[-1] + 0.3 * (leave_t - rest_t[-1])[:, None] * heading
    t = np.concatenate([t, rest_t, leave_t])
    p = np.concatenate([p, np.repeat(p[-1:], len(rest_t), axis=0), leave_p])
    want = offline(model, t, p, GOALS)
    held = np.flatnonzero(np.all(want == want[-1], axis=1))
    assert len(held) > len(leave_t) and np.argmax(want[-1]) == 0  # held from the rest on, at the left goal
    np.testing.assert_allclose(served_by_the_packaged_model(workdir, "ida", t, p), want, atol=1e-9, rtol=0)


def test_a_marked_end_reached_on_the_move_is_read_where_the_hand_is_as_offline(workdir, offline):
    """A reach to the left goal whose marked end comes while the hand still moves (a grasp on the
    move: 85% of a minimum-jerk reach, a quarter of the peak speed): the arrival's speed rule
    has not fired, and the end marker alone tells the daemon the reach ended there. Its answer
    to the marked sample is the offline path with the known end, and not the one without."""
    model = packaged_model()
    t, p = reach(GOALS[0], t0=980.0, seed=12)
    n = int(0.85 * len(t))
    t, p = t[:n], p[:n]
    unmarked, marked = offline(model, t, p, GOALS), offline(model, t, p, GOALS, ended=True)
    np.testing.assert_array_equal(marked[:-1], unmarked[:-1])  # only the end's answer moves
    # the model is sure of the left goal either way; the stopping point, 2 cm from it and 25 cm
    # or more from the others, makes the others' probabilities smaller by orders of magnitude
    assert np.all(marked[-1, 1:] < 1e-6 * unmarked[-1, 1:])
    served = served_by_the_packaged_model(workdir, "una", t, p, end=True)
    np.testing.assert_allclose(served, marked, atol=1e-9, rtol=0)
    np.testing.assert_allclose(served[-1], marked[-1], rtol=1e-6, atol=0)  # the small ones too


def test_interleaved_subjects_keep_separate_beliefs(running, model_file, offline):
    daemon, client = running
    model = load_model(model_file)
    (ta, pa), (tb, pb) = reach(GOALS[0], t0=1000.0, seed=11), reach(GOALS[2], t0=2000.0, seed=12)
    ka, kb = keys.hand_key(PREFIX, "ann"), keys.hand_key(PREFIX, "ben")
    for i in range(len(ta)):
        for key, t, p in ((ka, ta, pa), (kb, tb, pb)):
            client.put(key, m.encode_hand(m.HandSample(t=float(t[i]), seq=i, p=tuple(map(float, p[i])),
                                                       reach="start" if i == 0 else None)))
    assert client.wait(lambda: len(client.of("ann")) >= len(ta) and len(client.of("ben")) >= len(tb))
    for name, t, p in (("ann", ta, pa), ("ben", tb, pb)):
        got = {x.seq: x.prob for x in client.of(name)}
        np.testing.assert_allclose([got[i] for i in range(len(t))], offline(model, t, p, GOALS), atol=1e-9, rtol=0)


def test_a_grid_model_is_served_over_zenoh_and_equals_predict_proba(workdir, small_medirl):
    """``intentd run --model`` with a MEDIRL model (kinematic cues pooled in): per-sample posteriors
    equal the predictor's own ``predict_proba`` on the same episodes, and the forecasts it publishes are the offline
    posterior's; the status names the kind."""
    import dataclasses

    from intentd.daemon.model.grid_predictor import ServedGridModel
    from intentd.daemon.model.predictor import running_rests
    from intentd.protocol.modelfile import write_model_file
    from tests.test_detour_anchor import resting_elsewhere

    from intentd.daemon.model.cues import CUE_FEATURES, CueWeights
    from intentd.daemon.model.grid_predictor import GridGoalModel

    dataset, goal_set, grid = small_medirl
    assert grid.anchor == "person"
    # served with kinematic cues pooled into its evidence, as a trained model is by default
    cues = CueWeights(model_weight=0.8, coef=tuple(np.linspace(-1.0, 1.0, len(CUE_FEATURES))))
    grid = GridGoalModel.from_dict({**grid.to_dict(), "cues": cues.to_dict()})
    path = workdir / "medirl.json"
    write_model_file(path, grid.to_dict())
    daemon, endpoint, _ = start_daemon(workdir, path, "grid")
    client = Client(endpoint)
    try:
        msg = m.GoalSetMsg(t=1.0, seq=0, name="handover", ids=goal_set.ids, positions=goal_set.positions)
        client.put(keys.goals_key(PREFIX, "gina"), m.encode_goal_set(msg))
        assert client.wait(lambda: client.status().model.get("runtime.goal_set_changes", 0) >= 1), daemon.log()
        # one person whose reaches start in different cells: the detour is measured from the mean
        # first sample of their reaches so far (the person anchor), which the daemon keeps
        lateral = grid.spec.cell_size[0] * grid.spec.lateral
        episodes = [dataclasses.replace(resting_elsewhere(e, n * lateral), t=e.t - e.t[0] + 100.0 + 5 * k,
                                        subject="gina")
                    for k, (e, n) in enumerate(zip(dataset.episodes[:3], (0, 3, -2)))]
        rests = running_rests(episodes)
        for k, e in enumerate(episodes):
            client.send_reach("gina", e.t, e.hand, seq0=1000 * k)
        total = sum(len(e.t) for e in episodes)
        assert client.wait(lambda: len(client.of("gina")) >= total), daemon.log()
        got = {p.seq: p for p in client.of("gina")}
        served = ServedGridModel(grid)
        offline = served.new_posterior(goal_set.positions)  # one person: their rest carries over
        moved = 0.0
        for k, e in enumerate(episodes):
            rows = np.array([got[1000 * k + i].prob for i in range(len(e.t))])
            want = grid.predict_proba(e, goal_set, rest=rests[k])
            np.testing.assert_allclose(rows, want, rtol=0, atol=1e-9)
            moved = max(moved, float(np.abs(want - grid.predict_proba(e, goal_set)).max()))
            # a forecast the budget allowed equals the offline posterior's (the budget, not
            # this test, decides how many there are on a loaded machine)
            offline.reset()
            for i in range(len(e.t)):
                offline.update((e.t[i], tuple(e.hand[i])))
                answer = got[1000 * k + i]
                if answer.forecast is not None:
                    want = offline.forecast(answer.forecast.mean.shape[1], weights=np.asarray(answer.prob))
                    np.testing.assert_allclose(answer.forecast.mean, want.means, rtol=0, atol=1e-9)
                    np.testing.assert_allclose(answer.forecast.mixture, want.mixture, rtol=0, atol=1e-9)
        assert moved > 1e-3  # the person's rest, not each reach's own start, is what was served
        assert all(p.ids == goal_set.ids for p in got.values())
        status = client.status()
        assert status.model["kind"] == "medirl" and status.errors.get("internal-error", 0) == 0
    finally:
        client.close()
        assert daemon.stop() == 0


# -- online adaptation ------------------------------------------------------------------------------


def prequential_offline(model, episodes, offline):
    """The offline prequential path (``tools.prequential``): each reach predicted on the clock
    learnt from the reaches before it, then taught."""
    from intentd.daemon.model.adaptation import TimeScale, teach_reach

    scale, out = TimeScale(), []
    for t, p in episodes:
        out.append(offline(model, scale.warp(t, t[0]), p, GOALS))
        assert teach_reach(scale, model, t[0], t[-1], p[0], p[-1], GOALS)
    return out, scale


def slow_reaches(goals, t0, seed0):
    """Reaches of 1.1 s, a timing the random model's hypotheses do not expect."""
    return [reach(GOALS[g], t0=t0 + 10 * k, duration=1.1, seed=seed0 + k) for k, g in enumerate(goals)]


def send_reaches(client, subject, episodes, seq0=0):
    for k, (t, p) in enumerate(episodes):
        client.send_reach(subject, t, p, seq0=seq0 + 1000 * k, end=True)


def all_answered(client, subject, episodes, seq0=0):
    """Whether every sample of ``episodes`` (sent by ``send_reaches`` from ``seq0``) has its answer:
    waiting for a count instead lets an extra answer stand in for a late one."""
    got = {p.seq for p in client.of(subject)}
    return all(seq0 + 1000 * k + i in got for k, (t, _) in enumerate(episodes) for i in range(len(t)))


def rows_of(client, subject, t, seq0):
    got = {p.seq: p for p in client.of(subject)}
    return np.array([got[seq0 + i].prob for i in range(len(t) - 1)])  # the end-marked answer aside


def test_predictions_after_n_reaches_equal_the_offline_prequential_path(running, model_file, offline):
    daemon, client = running
    model = load_model(model_file)
    episodes = slow_reaches([0, 2, 1], 1000.0, 20)
    send_reaches(client, "zoe", episodes)
    total = sum(len(t) - 1 for t, _ in episodes)
    assert client.wait(lambda: len(client.of("zoe")) >= total and all_answered(client, "zoe", episodes)), daemon.log()
    want, scale = prequential_offline(model, episodes, offline)
    assert abs(np.log(scale.factor)) > 0.2  # they did adapt: this person's timing is not the model's
    for k, (t, _) in enumerate(episodes):
        np.testing.assert_allclose(rows_of(client, "zoe", t, 1000 * k), want[k][:-1], rtol=0, atol=1e-9)
    # the adapted rows differ from the model as trained: the test sees the adaptation
    assert np.max(np.abs(offline(model, *episodes[2], GOALS) - want[2])) > 1e-3
    assert client.wait(lambda: client.status().model.get("runtime.reaches_taught", 0) >= 3), daemon.log()


def test_adaptation_state_survives_a_restart_and_a_corrupt_file_is_survived(workdir, model_file, offline):
    state = workdir / "adaptation-state"
    state.mkdir(exist_ok=True)
    (state / "mallory.json").write_text('{"log_ratio_sum": 1e308, "reaches": 1}')  # not a state
    config_extra = f'\n[adaptation]\nstate_dir = "{state}"\n'
    model = load_model(model_file)
    episodes = slow_reaches([1, 0, 2], 2000.0, 40)
    want, _ = prequential_offline(model, episodes, offline)
    for run, chunk in ((0, episodes[:2]), (1, episodes[2:])):
        daemon, endpoint, config = start_daemon(workdir, model_file, f"adapt{run}")
        config.write_text(config.read_text() + config_extra)
        daemon.stop()
        daemon, endpoint, _ = restart_with(workdir, config, endpoint)
        client = Client(endpoint)
        try:
            send_reaches(client, "yuri", chunk, seq0=10_000 * run)
            n = sum(len(t) - 1 for t, _ in chunk)
            assert client.wait(lambda: len(client.of("yuri")) >= n
                               and all_answered(client, "yuri", chunk, 10_000 * run)), daemon.log()
            for k, (t, _) in enumerate(chunk):
                np.testing.assert_allclose(rows_of(client, "yuri", t, 10_000 * run + 1000 * k),
                                           want[2 * run + k][:-1], rtol=0, atol=1e-9)
            assert client.wait(lambda: client.status().model.get("runtime.adaptation_saved", 0) >= len(chunk))
            if run == 0:  # the corrupt file is read when its subject appears: reported, not fatal
                t, p = reach(GOALS[0], t0=2500.0, seed=9)
                client.send_reach("mallory", t, p)
                assert client.wait(lambda: client.status().model.get("runtime.adaptation_corrupt", 0) == 1)
                assert client.wait(lambda: len(client.of("mallory")) >= len(t)), daemon.log()
        finally:
            client.close()
            daemon.stop()
    assert (state / "yuri.json").is_file()


def restart_with(workdir, config, endpoint):
    daemon = DaemonProcess(["--config", str(config), "--listen", endpoint], workdir, watchdog_usec=400_000)
    daemon.wait_ready()
    return daemon, endpoint, config


def label(client, subject, t, seq, goal=None, reset=False):
    client.put(keys.label_key(PREFIX, subject), m.encode_label(m.Label(t=float(t), seq=seq, goal=goal, reset=reset)))


def test_labels_teach_where_the_hand_stopped_near_no_goal_and_a_reset_forgets(running, model_file, offline):
    """Reaches that stop between goals teach nothing by themselves; labels name their goals (one
    during the reach, one after it): the status counts them per subject and the next reach is
    predicted on the labelled clock, equal to the offline path; a reset label returns the subject
    to the model as trained."""
    from intentd.daemon.model.adaptation import TimeScale, reach_lesson

    daemon, client = running
    model = load_model(model_file)
    stop = np.array([0.3, 0.125, 0.05])  # 0.19 m from the nearest goal: beyond the 0.15 m stop radius
    a, b = [reach(stop, t0=3000.0 + 10 * k, duration=1.1, seed=60 + k) for k in range(2)]
    label(client, "lena", a[0][5], 0, goal="left")  # refused: lena has no reach yet
    client.send_reach("lena", *a, seq0=0, end=True)
    assert client.wait(lambda: len(client.of("lena")) >= len(a[0]) - 1), daemon.log()
    label(client, "lena", a[0][-1] + 1.0, 1, goal="left")  # after the reach: labels it
    assert client.wait(lambda: (client.status().taught or {}).get("lena") == 1), daemon.log()
    client.send_reach("lena", b[0][:10], b[1][:10], seq0=1000)
    assert client.wait(lambda: len([p for p in client.of("lena") if p.seq >= 1000]) >= 10), daemon.log()
    label(client, "lena", b[0][9], 2, goal="centre")  # during the reach: taught at its end
    client.send_reach("lena", b[0][10:], b[1][10:], seq0=1010, markers=False, end=True)
    assert client.wait(lambda: (client.status().taught or {}).get("lena") == 2), daemon.log()
    # the same lessons offline
    scale = TimeScale()
    for (t, p), goal in ((a, 0), (b, 1)):
        assert reach_lesson(scale, model, t[0], t[-1], p[0], p[-1], GOALS, goal=None) is None  # no stop rule
        scale.add(reach_lesson(scale, model, t[0], t[-1], p[0], p[-1], GOALS, goal=goal))
    c = reach(GOALS[2], t0=3100.0, duration=1.1, seed=70)
    client.send_reach("lena", *c, seq0=2000, end=True)
    assert client.wait(lambda: all_answered(client, "lena", [c], 2000)), daemon.log()
    want = offline(model, scale.warp(c[0], c[0][0]), c[1], GOALS)
    np.testing.assert_allclose(rows_of(client, "lena", c[0], 2000), want[:-1], rtol=0, atol=1e-9)
    status = client.status()
    assert status.errors.get("label-unused", 0) == 1 and status.model["runtime.labels_applied"] >= 2
    # a reset: the next reach is predicted by the model as trained
    label(client, "lena", c[0][-1] + 100.0, 3, reset=True)
    assert client.wait(lambda: "lena" not in (client.status().taught or {})), daemon.log()
    d = reach(GOALS[1], t0=3200.0, duration=1.1, seed=71)
    client.send_reach("lena", *d, seq0=3000)
    assert client.wait(lambda: all_answered(client, "lena", [d], 3000)), daemon.log()
    got = {p.seq: p for p in client.of("lena")}
    rows = np.array([got[3000 + i].prob for i in range(len(d[0]))])
    np.testing.assert_allclose(rows, offline(model, d[0], d[1], GOALS), rtol=0, atol=1e-9)


def test_a_grid_model_with_gaze_over_zenoh_equals_predict_proba_with_the_gaze_prior(workdir, small_medirl):
    """Mitra's system end to end over Zenoh: gaze and hand samples of one subject interleaved in
    time from one session, a MEDIRL model in the daemon; every answer equals the predictor's own
    ``predict_proba`` with the AFD prior (Mitra eq. 1) of the gaze seen so far as its prior (eq. 2)."""
    from intentd.protocol.modelfile import write_model_file
    from tests.test_runtime import encoded, misleading_gaze_stream

    dataset, goal_set, grid = small_medirl
    path = workdir / "medirl-gaze.json"
    write_model_file(path, grid.to_dict())
    daemon, endpoint, config = start_daemon(workdir, path, "grid-gaze")
    daemon.stop()
    config.write_text(config.read_text() + "\n[posterior]\ngaze_average_frames = 1\n")
    daemon, endpoint, _ = restart_with(workdir, config, endpoint)
    client = Client(endpoint)
    try:
        msg = m.GoalSetMsg(t=1.0, seq=0, name="handover", ids=goal_set.ids, positions=goal_set.positions)
        client.put(keys.goals_key(PREFIX, "gwen"), m.encode_goal_set(msg))
        assert client.wait(lambda: client.status().model.get("runtime.goal_set_changes", 0) >= 1), daemon.log()
        episode, inputs, priors = misleading_gaze_stream(dataset.episodes[2], goal_set)
        for kind, sample in inputs:
            client.put(keys.subject_key(PREFIX, "gwen", kind), encoded(kind, sample))
            time.sleep(0.001)  # paced: a stream, not a burst
        t = episode.t
        assert client.wait(lambda: len(client.of("gwen")) >= len(t)), daemon.log()
        got = {p.seq: p for p in client.of("gwen") if p.state == "reaching"}
        rows = np.array([got[i].prob for i in range(len(t))])
        want = grid.predict_proba(episode, goal_set, prior=priors)
        np.testing.assert_allclose(rows, want, rtol=0, atol=1e-9)
        assert np.abs(want - grid.predict_proba(episode, goal_set)).max() > 0.05  # the gaze moved it
        status = client.status()
        assert status.model["kind"] == "medirl" and status.errors.get("internal-error", 0) == 0
    finally:
        client.close()
        assert daemon.stop() == 0


def test_a_person_s_end_point_offsets_are_learnt_live_as_offline(workdir, model_file, offline):
    """A person whose hand stops 3 cm beside the goals, against training people who stopped on
    them: after each reach the subject is served with the spread and the stopping points its
    offsets taught (the model's spread hedge kept beside them), over Zenoh exactly as the offline
    prequential path serves it."""
    import json
    from dataclasses import replace

    from intentd.daemon.model.adaptation import TimeScale, teach_reach
    from intentd.daemon.model.served import served_model

    d = json.loads(Path(model_file).read_text())
    d.setdefault("training", {})["end_offset"] = {"mean_square_per_axis_m2": 1e-6}
    d.setdefault("evidence", {"temperature": 1.0, "tail": "stationary"})["spread_hedge"] = {
        "weight": 0.1, "spreads": [0.02, 0.04]}
    path = workdir / "offset-model.json"
    path.write_text(json.dumps(d))
    model = load_model(path)
    assert model.evidence.spread_hedge == 0.1 and model.evidence.hedge_spreads == (0.02, 0.04)
    reference = served_model(model).end_offset_reference
    assert reference == (model.evidence.goal_spread, 1e-6)
    offset = np.array([0.0, 0.03, 0.0])
    episodes = [reach(GOALS[g] + offset, t0=2000.0 + 10 * k, duration=1.1, seed=60 + k)
                for k, g in enumerate([1, 0, 1, 2])]
    ids = ("left", "centre", "right")
    daemon, endpoint, _ = start_daemon(workdir, path, "offset")
    client = Client(endpoint)
    try:
        send_reaches(client, "olga", episodes)
        total = sum(len(t) - 1 for t, _ in episodes)
        assert client.wait(lambda: len(client.of("olga")) >= total and all_answered(client, "olga", episodes)), daemon.log()
        scale, spreads = TimeScale(), []
        for k, (t, p) in enumerate(episodes):
            sigma = scale.goal_spread(*reference)
            spreads.append(sigma)
            served = model.with_settings(evidence=replace(model.evidence, goal_spread=sigma))
            offsets = scale.goal_offsets_for("table", ids)
            goals = GOALS if offsets is None else GOALS + offsets
            want = offline(served, scale.warp(t, t[0]), p, goals)
            np.testing.assert_allclose(rows_of(client, "olga", t, 1000 * k), want[:-1], rtol=0, atol=1e-9)
            assert teach_reach(scale, model, t[0], t[-1], p[0], p[-1], GOALS, "table", ids)
        assert spreads[0] == reference[0] and spreads[2] > spreads[1] > 0.005  # the offsets widened it
        # the centre goal, stopped at twice, is read 2/3 of the way to where this person stops
        learnt = scale.goal_offsets_for("table", ids)
        np.testing.assert_allclose(learnt[1], 2 * offset / 3, atol=0.004)
    finally:
        client.close()
        assert daemon.stop() == 0


def test_a_pooled_model_is_served_over_zenoh_as_offline(workdir, offline):
    """``intentd run`` with a pooled model (the packaged model stacked with a reach shape): two
    interleaved subjects' per-sample posteriors equal the offline pool's, and the status names
    the kind."""
    from intentd.daemon.model.pooled import PooledGoalModel
    from intentd.daemon.model.served import served_model
    from intentd.protocol.modelfile import write_model_file
    from tests.test_pooled_serving import SHAPE

    pooled = PooledGoalModel(packaged_model(), SHAPE, log_weights=(0.0, -0.7, -0.3, 0.4))
    path = workdir / "pooled.json"
    write_model_file(path, pooled.to_dict())
    served = served_model(load_model(path))
    daemon, endpoint, _ = start_daemon(workdir, path, "pooled")
    client = Client(endpoint)
    try:
        (ta, pa), (tb, pb) = reach(GOALS[0], t0=3000.0, seed=21), reach(GOALS[2], t0=4000.0, seed=22)
        for i in range(len(ta)):
            for name, t, p in (("pia", ta, pa), ("pal", tb, pb)):
                client.put(keys.hand_key(PREFIX, name), m.encode_hand(m.HandSample(
                    t=float(t[i]), seq=i, p=tuple(map(float, p[i])), reach="start" if i == 0 else None)))
        assert client.wait(lambda: len(client.of("pia")) >= len(ta) and len(client.of("pal")) >= len(tb)), daemon.log()
        for name, t, p in (("pia", ta, pa), ("pal", tb, pb)):
            got = {x.seq: x.prob for x in client.of(name)}
            want = offline(served, t, p, GOALS)
            np.testing.assert_allclose([got[i] for i in range(len(t))], want, atol=1e-9, rtol=0)
            assert np.abs(want - offline(pooled.base, t, p, GOALS)).max() > 1e-3  # the shape moved it
        assert client.status().model.get("kind") == "pooled", client.status().model
        # at the default budget the daemon says that a pooled model needs a larger one
        assert "is pooled with the reach shape" in daemon.log() and "--budget-ms 10" in daemon.log()
    finally:
        client.close()
        daemon.stop()
