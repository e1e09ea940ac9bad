import numpy as np
import pytest


def random_psd(rng, n, scale=1.0, ridge=0.2):
    L = rng.normal(size=(n, n))
    return scale * (L @ L.T / n + ridge * np.eye(n))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def _offline(model, t, p, goals, ended=False):
    """The `intentd predict` loop: a fresh track and posterior, every sample pushed (the sample
    itself, then its states), the posterior recorded after each (T, G); ``ended``: the last
    sample is the reach's known end (a sample marked reach "end")."""
    track, post = model.new_track(), model.new_posterior(goals)
    rows = []
    for i in range(len(t)):
        post.observe(float(t[i]), p[i])
        for _, x in track.push(float(t[i]), p[i]):
            post.update(x)
        if ended and i == len(t) - 1:
            post.end_reach()
        rows.append(post.probabilities.copy())
    return np.array(rows)


@pytest.fixture(scope="session")
def offline():
    """``offline(model, t, p, goals)``: what the daemon must publish for these samples."""
    return _offline


@pytest.fixture(scope="session")
def rrd_column():
    """``rrd_column(path, entity, component)``: every value a rerun recording holds for it."""
    rr = pytest.importorskip("rerun")

    def column(path, entity: str, name: str) -> list:
        values = []
        for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
            if chunk.entity_path == entity:
                batch = chunk.to_record_batch()
                if name in batch.schema.names:
                    values += batch.column(name).to_pylist()
        return values

    return column


@pytest.fixture(scope="session")
def small_medirl():
    """(dataset, its goal set, an untrained MEDIRL model of it): a grid model to serve."""
    synth = pytest.importorskip("intentd.tools.synth", reason="needs the synthetic data generator")
    from intentd.tools.train_grid import GridOptions, initial_model, split_for_training

    dataset = synth.synthesise("handover", 12, 2, 0)
    train, _ = split_for_training(dataset)
    model = initial_model("medirl", dataset, train, GridOptions(resolution=(12, 12), extent=None, hidden=(8, 8),
                                                                progress=False))
    return dataset, dataset.goal_sets["handover"], model


def _first_predictions(values) -> dict[int, dict]:
    """The first prediction per answered hand sequence number (a later one is the reach's idle end)."""
    out: dict[int, dict] = {}
    for value in values:
        out.setdefault(value["seq"], value)
    return out


@pytest.fixture(scope="session")
def replay_through_fresh_daemon():
    """``replay(recording) -> forecasts compared``: ``intentd replay`` of an MCAP recording
    into a new daemon (its own process, another prefix) must give every recorded prediction again:
    same states and MAP goals, probabilities, entropies and forecast mixtures within 1e-9 (a forecast
    may miss its budget on either run, so mixtures are compared where both have one)."""
    import shutil
    import subprocess
    import sys
    import time

    import msgpack
    import zenoh

    from intentd.protocol import keys
    from intentd.tools.bench_zenoh import DaemonProcess, client_config, short_tempdir
    from intentd.tools.mcap_log import read_recording

    def replay(path) -> int:
        workdir = short_tempdir("replay-")  # unix socket paths are limited to 107 bytes
        recording = read_recording(path)
        daemon_ids = {k.split("/@daemon/")[1].split("/")[0] for k in (m.key for m in recording.of("status"))}
        assert len(daemon_ids) == 1, daemon_ids
        recorded = _first_predictions(v for _, v in recording.decoded("prediction"))
        assert recorded
        sock = f"unixsock-stream/{workdir / 'replay-daemon.sock'}"
        daemon = DaemonProcess(["--prefix", "replayed", "--daemon-id", "again", "--listen", sock], workdir,
                               watchdog_usec=None)
        got: list[dict] = []
        try:
            daemon.wait_ready(60)
            with zenoh.open(client_config([sock])) as session:
                session.declare_subscriber(keys.prediction_selector("replayed"),
                                           lambda sample: got.append(msgpack.unpackb(sample.payload.to_bytes())))
                # a reply on the same link comes after our subscriber's declaration: the daemon knows it
                deadline = time.monotonic() + 30
                while not any(r.ok for r in session.get(keys.status_key("replayed", "again"), timeout=2)):
                    assert time.monotonic() < deadline, daemon.log()
                done = subprocess.run([sys.executable, "-m", "intentd.tools.cli", "replay", str(path),
                                       "--prefix", "replayed", "--connect", sock],
                                      capture_output=True, text=True, timeout=300)
                assert done.returncode == 0, done.stderr
                assert "inputs republished under replayed" in done.stderr
                deadline = time.monotonic() + 20
                while len(_first_predictions(list(got))) < len(recorded):
                    assert time.monotonic() < deadline, (len(got), len(recorded))
                    time.sleep(0.05)
        finally:
            daemon.stop()
            shutil.rmtree(workdir, ignore_errors=True)
        again = _first_predictions(got)
        assert set(again) == set(recorded)
        forecasts = 0
        for seq, before in recorded.items():
            after = again[seq]
            assert after["subject"] == before["subject"] and after["t"] == before["t"]
            assert after["state"] == before["state"] and after["map"] == before["map"], seq
            np.testing.assert_allclose(after["prob"], before["prob"], rtol=0, atol=1e-9)
            assert abs(after["entropy"] - before["entropy"]) <= 1e-9
            if "forecast" in before and "forecast" in after:
                a, b = (np.frombuffer(x["forecast"]["mixture"]["data"], "<f8") for x in (after, before))
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
                forecasts += 1
        return forecasts

    return replay


@pytest.fixture(scope="session")
def ros2_typestore():
    """A rosbags type store (ROS 2 Jazzy) with the shipped ``intentd_msgs`` .msg files registered:
    an independent CDR serialiser and RIHS01 hasher for the [ros2] output's bytes."""
    typesys = pytest.importorskip("rosbags.typesys", reason="rosbags (dev dependency) is the independent CDR reference")
    from importlib import resources

    from intentd.protocol import ros2_msgs

    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    folder = resources.files("intentd.protocol").joinpath(ros2_msgs.MSG_DIR)
    types = {}
    for name in ("Forecast", "Prediction"):
        types.update(typesys.get_types_from_msg(folder.joinpath(f"{name}.msg").read_text(), f"intentd_msgs/msg/{name}"))
    store.register(types)
    return store
@pytest.fixture(scope="session")
def small_inverse_lqr():
    """(dataset, a small inverse-LQR model trained on it): synthetic handover reaches, trajectory
    likelihood only (under a second)."""
    from intentd.tools.synth import synthesise
    from intentd.tools.train import fit_inverse_lqr, split_for_training

    data = synthesise("handover", 60, 2, 1)
    train, valid = split_for_training(data)
    model = fit_inverse_lqr(train, data, objective="trajectory", seed=0, valid_episodes=valid,
                            steps_trajectory=30, steps_goal=0, progress=False)
    return data, model
