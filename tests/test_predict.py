"""`intentd predict` against an independent, loop-by-loop implementation of the equations."""
import csv

import numpy as np
import pytest

from conftest import random_psd
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.lqr import InverseLQR
from intentd.daemon.model.posterior import Horizon
from intentd.protocol.dataset import Dataset, Episode, GoalSet, write_dataset
from intentd.protocol.modelfile import write_model_file
from intentd.tools.cli import main

DT = 1 / 30


def reference_posterior(M, Mf, positions, goals):
    """Soft Riccati + policy product written out again, plainly (inverse-LQR reference)."""
    n, m = 10, 3
    A = np.eye(n)
    B = np.zeros((n, m))
    A[3:6, 3:6] = 0
    A[6:9, 6:9] = 0
    B[0:3] = DT * np.eye(3)
    B[3:6] = np.eye(3)
    A[6:9, 3:6] = -np.eye(3) / DT
    B[6:9] = np.eye(3) / DT
    T = len(positions)
    P = Mf
    K, H = {}, {}
    for k in range(1, T):
        Huu = M[:3, :3] + B.T @ P @ B
        Hux = M[:3, 3:] + B.T @ P @ A
        K[k] = np.linalg.solve(Huu, Hux)
        H[k] = Huu
        P = M[3:, 3:] + A.T @ P @ A - Hux.T @ K[k]
    X = []
    v_prev = np.zeros(3)
    for i, p in enumerate(positions):
        v = np.zeros(3) if i == 0 else (p - positions[i - 1]) / DT
        a = np.zeros(3) if i == 0 else (v - v_prev) / DT
        X.append(np.concatenate([p, v, a, [1.0]]))
        v_prev = v
    out = []
    for t in range(1, T + 1):
        ll = []
        for g in goals:
            total = 0.0
            for tau in range(t - 1):
                z = X[tau] - np.concatenate([g, np.zeros(7)])
                u = X[tau + 1][3:6]
                k = T - 1 - tau
                r = u + K[k] @ z
                total += -r @ H[k] @ r + 0.5 * np.linalg.slogdet(H[k])[1] - 1.5 * np.log(np.pi)
            ll.append(total)
        ll = np.array(ll)
        p = np.exp(ll - ll.max())
        out.append(p / p.sum())
    return np.array(out)


@pytest.fixture
def setup(tmp_path, rng):
    goals = np.array([[0.3, 0.5, 0.0], [-0.2, 0.45, 0.05], [0.05, 0.6, -0.1]])
    gs = GoalSet("g", ("a", "b", "c"), goals)
    episodes = []
    for i, (T, gi) in enumerate(((10, 0), (14, 2), (8, 1))):
        s = np.linspace(0, 1, T)[:, None]
        p = (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5) * goals[gi] + rng.normal(scale=0.003, size=(T, 3))
        episodes.append(Episode(f"e{i}", "g", gs.ids[gi], 2.0 + DT * np.arange(T), p, split="test"))
    write_dataset(Dataset("exact", {"g": gs}, episodes), tmp_path / "data")
    M, Mf = random_psd(rng, 13, 0.5), random_psd(rng, 10, 2.0)
    model = InverseLQRPredictor(InverseLQR(M, Mf, DT), Horizon.from_durations([8, 10, 14]))
    write_model_file(tmp_path / "model.json", model.to_dict())
    return tmp_path, M, Mf, goals, episodes


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_predict_equals_the_equations(setup):
    tmp, M, Mf, goals, episodes = setup
    out = tmp / "post.csv"
    assert main(["predict", "--model", str(tmp / "model.json"), "--data", str(tmp / "data"), "--out", str(out),
                 "--horizon", "known", "--smoothing", "none", "--prior", "uniform", "--episodes", "all"]) == 0
    rows = read_rows(out)
    assert list(rows[0]) == ["episode", "t", "fraction", "goal", "probability"]
    assert len(rows) == sum(len(e.t) for e in episodes) * 3
    for e in episodes:
        ref = reference_posterior(M, Mf, e.hand, goals)
        mine = np.array([float(r["probability"]) for r in rows if r["episode"] == e.episode]).reshape(-1, 3)
        np.testing.assert_allclose(mine, ref, rtol=1e-9, atol=1e-12)
        frac = np.array([float(r["fraction"]) for r in rows if r["episode"] == e.episode])[::3]
        np.testing.assert_allclose(frac, (e.t - e.t[0]) / (e.t[-1] - e.t[0]))
        np.testing.assert_allclose(mine[0], 1 / 3)  # first sample: the prior


def test_predict_options_change_the_answer(setup):
    tmp, *_ = setup
    base = ["predict", "--model", str(tmp / "model.json"), "--data", str(tmp / "data"), "--episodes", "all"]
    main(base + ["--out", str(tmp / "a.csv"), "--horizon", "known", "--smoothing", "none"])
    main(base + ["--out", str(tmp / "b.csv")])
    a = [float(r["probability"]) for r in read_rows(tmp / "a.csv")]
    b = [float(r["probability"]) for r in read_rows(tmp / "b.csv")]
    assert len(a) == len(b) and not np.allclose(a, b)
    with pytest.raises(SystemExit, match="beta"):
        main(base + ["--out", str(tmp / "c.csv"), "--prior", "distance"])


def test_predict_refuses_an_invalid_dataset_with_the_file_line_message_alone(setup, capsys):
    tmp, *_ = setup
    hand_csv = next((tmp / "data").rglob("hand.csv"))
    hand_csv.write_text(hand_csv.read_text() + "not,a,row,of,numbers\n")
    rc = main(["predict", "--model", str(tmp / "model.json"), "--data", str(tmp / "data"), "--out", str(tmp / "o.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "hand.csv:" in err and "Traceback" not in err


def test_predict_refuses_a_goal_beyond_the_position_bound(tmp_path, setup, capsys):
    tmp, _, _, goals, episodes = setup
    far = GoalSet("g", ("a", "b", "c"), np.array([[1e308, 0.0, 0.0], *goals[1:]]))
    write_dataset(Dataset("far", {"g": far}, episodes), tmp_path / "far")
    rc = main(["predict", "--model", str(tmp / "model.json"), "--data", str(tmp_path / "far"), "--out", str(tmp_path / "o.csv")])
    assert rc == 2 and "beyond 100 m" in capsys.readouterr().err


def test_predict_csv_ids_cannot_start_a_spreadsheet_formula(tmp_path, setup):
    tmp, _, _, goals, episodes = setup
    gs = GoalSet("g", ("=1+1", "b", "@c"), goals)
    eps = [Episode("=HYPERLINK(1)", "g", "=1+1", episodes[0].t, episodes[0].hand, split="test")]
    write_dataset(Dataset("inj", {"g": gs}, eps), tmp_path / "inj")
    assert main(["predict", "--model", str(tmp / "model.json"), "--data", str(tmp_path / "inj"),
                 "--out", str(tmp_path / "o.csv")]) == 0
    rows = read_rows(tmp_path / "o.csv")
    assert {r["episode"] for r in rows} == {"'=HYPERLINK(1)"} and {r["goal"] for r in rows} == {"'=1+1", "b", "'@c"}


def test_predict_fuses_the_gaze_prior_when_asked(tmp_path):
    from intentd.protocol.dataset import write_dataset
    from intentd.tools.cli import main
    from intentd.tools.evaluate import episode_gaze_prior
    from intentd.tools.synth import synthesise
    from intentd.daemon.model.loader import default_model_path, load_model

    data = synthesise("handover", 12, 2, 4)
    write_dataset(data, tmp_path / "d")
    assert main(["predict", "--data", str(tmp_path / "d"), "--episodes", "all", "--gaze", "--out", str(tmp_path / "g.csv")]) == 0
    assert main(["predict", "--data", str(tmp_path / "d"), "--episodes", "all", "--out", str(tmp_path / "h.csv")]) == 0
    import csv

    rows = list(csv.DictReader(open(tmp_path / "g.csv")))
    model = load_model(default_model_path())
    e = data.episodes[0]
    goals = data.goal_sets[e.goal_set]
    want = model.predict_proba(e, goals, prior=episode_gaze_prior(e, goals))
    got = np.array([float(r["probability"]) for r in rows if r["episode"] == e.episode]).reshape(-1, len(goals.ids))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    hand = list(csv.DictReader(open(tmp_path / "h.csv")))
    assert any(a["probability"] != b["probability"] for a, b in zip(rows, hand))  # the gaze changed them
    assert main(["predict", "--data", str(tmp_path / "d"), "--gaze-viewpoint", "1,2", "--out", "-"]) == 2
