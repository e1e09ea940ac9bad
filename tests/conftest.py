import numpy as np
import pytest


def random_psd(rng, n, scale=1.0, ridge=0.2):
    L = rng.normal(size=(n, n))
    return scale * (L @ L.T / n + ridge * np.eye(n))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def _offline(model, t, p, goals):
    """The `intentd predict` loop: a fresh track and posterior, every sample pushed, the posterior
    recorded after each (T, G)."""
    track, post = model.new_track(), model.new_posterior(goals)
    rows = []
    for i in range(len(t)):
        for _, x in track.push(float(t[i]), p[i]):
            post.update(x)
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
