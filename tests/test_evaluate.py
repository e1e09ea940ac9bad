"""`intentd eval` end to end on datasets written to disk: JSON shape, Markdown table, PNG plots,
progress on stderr, unavailable and failing methods reported, the causality check, bad input."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from intentd.protocol.dataset import Dataset, Episode, GoalSet, write_dataset
from intentd.tools import evaluate as ev
from intentd.tools import metrics
from intentd.tools.cli import main

GOALS = GoalSet("table", ("a", "b", "c"), np.array([[0.5, -0.3, 0.1], [0.6, 0.0, 0.1], [0.5, 0.3, 0.1]]))
BASELINES = ["nearest_goal", "direction", "logistic_regression", "markov"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def toy_dataset(seed: int, n: int, *, gaze: bool = False, split: str = "", name: str = "toy") -> Dataset:
    """Minimum-jerk reaches at 30 Hz to one of three goals; gaze (60 Hz) rests near the start for
    0.2 s, then fixates the true goal."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n):
        goal = i % 3
        t = np.arange(0.0, rng.uniform(0.8, 1.2), 1 / 30) + rng.uniform(0, 3)
        s = (t - t[0]) / (t[-1] - t[0])
        start = rng.normal(0, 0.01, 3)
        end = GOALS.positions[goal] + rng.normal(0, 0.005, 3) - 0.02
        hand = start + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * (end - start) + rng.normal(0, 0.003, (len(t), 3))
        e = Episode(f"{name}{i}", "table", GOALS.ids[goal], t, hand, subject=f"s{i % 2}", split=split)
        if gaze:
            e.gaze_t = np.arange(t[0], t[-1], 1 / 60)
            looking_at = np.where((e.gaze_t - t[0] < 0.2)[:, None], start, GOALS.positions[goal])
            e.gaze = looking_at + rng.normal(0, 0.002, (len(e.gaze_t), 3))
        episodes.append(e)
    return Dataset(name, {"table": GOALS}, episodes)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    write_dataset(toy_dataset(0, 18, name="train"), root / "train")
    write_dataset(toy_dataset(1, 9, name="test"), root / "test")
    return root


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["eval", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_eval_writes_json_report_and_plots(dirs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    code, stdout, stderr = run_cli(
        capsys, "--train", str(dirs / "train"), "--test", str(dirs / "test"), "--methods", *BASELINES,
        "--json", str(out / "eval.json"), "--report", str(out / "report.md"), "--plots", str(out / "plots"),
    )
    assert code == 0, stderr
    assert "eval: nearest_goal: fitting on 18 episodes" in stderr  # progress on stderr
    doc = json.loads((out / "eval.json").read_text())
    assert doc["dataset"] == "test" and doc["fractions"] == [0.2, 0.4, 0.6, 0.8, 1.0]
    assert list(doc["methods"]) == BASELINES and list(doc["lead_time_s"]) == BASELINES
    for name in BASELINES:
        scores = doc["methods"][name]
        assert set(scores) == set(metrics.MEASURES)
        assert all(len(v) == 5 for v in scores.values())
        assert scores["accuracy"][-1] == 1.0  # separable reaches: right at the end
        assert scores["log_loss"][-1] < scores["log_loss"][0] or scores["log_loss"][0] == 0
        assert 0 <= doc["lead_time_s"][name]["p10"] <= doc["lead_time_s"][name]["median"]
        per_episode = doc["lead_time_per_episode_s"][name]
        assert sorted(per_episode) == sorted(f"test{i}" for i in range(9))
        assert doc["lead_time_s"][name]["median"] == pytest.approx(np.median(list(per_episode.values())))
        assert doc["checks"][name]["causality_max_abs_diff"] == 0.0
    assert doc["unavailable"] == {} and doc["failed"] == {}

    report = (out / "report.md").read_text()
    assert "| Method | Measure | 20% | 40% | 60% | 80% | 100% |" in report
    assert "| nearest_goal | Accuracy (%) |" in report and "| 100.0 |" in report
    assert "|  | Accuracy 95% CI (%) |" in report and "| 100.0-100.0 |" in report
    links = [line[line.index("](") + 2 : -1] for line in report.splitlines() if line.startswith("![")]
    # log loss, accuracy, a reliability diagram per method, one episode's posterior
    assert len(links) == 4 + len(BASELINES)  # and the small multiples
    assert any("accuracy_panels.png" in link for link in links)
    assert sum("reliability_" in link for link in links) == len(BASELINES)
    for link in links:
        png = (out / link).resolve()
        assert png.read_bytes()[:8] == PNG_MAGIC, link
    assert stdout.count("\n") == len(BASELINES)


def test_split_mode_and_gaze_methods(tmp_path, capsys):
    train = toy_dataset(2, 12, gaze=True, split="train", name="tr").episodes
    valid = toy_dataset(3, 3, gaze=True, split="valid", name="va").episodes
    test = toy_dataset(4, 6, gaze=True, split="test", name="te").episodes
    write_dataset(Dataset("gazy", {"table": GOALS}, train + valid + test), tmp_path / "data")
    code, _, stderr = run_cli(
        capsys, "--data", str(tmp_path / "data"), "--split", "--methods", "gaze_only,nearest_goal",
        "--fractions", "0.5,1", "--json", str(tmp_path / "e.json"),
    )
    assert code == 0, stderr
    doc = json.loads((tmp_path / "e.json").read_text())
    assert doc["episodes"] == {"train": 15, "test": 6}
    # the gaze fixates the true goal from 0.2 s on: by half the reach the AFD prior has it
    assert doc["methods"]["gaze_only"]["accuracy"] == [1.0, 1.0]


def test_unavailable_methods_are_reported_not_dropped(dirs, tmp_path, capsys):
    code, stdout, stderr = run_cli(
        capsys, "--train", str(dirs / "train"), "--test", str(dirs / "test"),
        "--methods", "nearest_goal", "gaze_only", "--json", str(tmp_path / "e.json"), "--report", str(tmp_path / "r.md"),
    )
    assert code == 0
    doc = json.loads((tmp_path / "e.json").read_text())
    assert list(doc["methods"]) == ["nearest_goal"]
    assert "gaze" in doc["unavailable"]["gaze_only"]
    assert "`gaze_only`: unavailable" in (tmp_path / "r.md").read_text()
    assert "gaze_only: unavailable" in stderr and "gaze_only" in stdout


class _Leaky:
    """Cheats: every row shows the true goal of the whole episode's last sample."""

    kind = "leaky"

    def predict_proba(self, episode, goals, *, prior=None):
        final = np.linalg.norm(goals.positions - episode.hand[-1], axis=1)
        p = np.zeros((len(episode.t), len(goals.ids)))
        p[:, np.argmin(final)] = 1.0
        return p


class _Broken:
    kind = "broken"

    def predict_proba(self, episode, goals, *, prior=None):
        return np.ones((len(episode.t), len(goals.ids)))  # rows do not sum to one


def test_causality_check_catches_a_predictor_that_sees_the_future_and_failures_are_kept_apart():
    train, test = toy_dataset(0, 6), toy_dataset(1, 6)
    registry = {
        "leaky": ev.Method("leaky", lambda *_, **__: _Leaky(), "sees the future"),
        "broken": ev.Method("broken", lambda *_, **__: _Broken(), "not a distribution"),
        "nearest_goal": ev.METHODS["nearest_goal"],
    }
    result = ev.evaluate(train, train.episodes, test, test.episodes, list(registry), registry=registry)
    assert result.scores["leaky"].causality_gap == 1.0
    # the table is computed on cut episodes, so the cheat gains nothing at 20%...
    leaky, honest = result.scores["leaky"].measures, result.scores["nearest_goal"].measures
    assert leaky["accuracy"][0] == pytest.approx(honest["accuracy"][0])
    # ...while its whole-episode rows (lead time) show the future: right from the first sample
    durations = [e.duration for e in test.episodes]
    np.testing.assert_allclose(result.scores["leaky"].lead_times_s, durations)
    assert "not probability distributions" in result.failed["broken"]
    assert "posterior rows change when later samples are removed" in ev.markdown_report(result, {})


def test_validation_episodes_reach_the_factories():
    train, valid, test = toy_dataset(0, 6), toy_dataset(6, 3), toy_dataset(1, 3)
    seen = {}

    def fit(train_episodes, dataset, seed, valid_episodes=None):
        seen.update(train=len(train_episodes), valid=len(valid_episodes), seed=seed)
        return ev.METHODS["nearest_goal"].fit(train_episodes, dataset, seed, valid_episodes=valid_episodes)

    registry = {"probe": ev.Method("probe", fit, "records its input")}
    result = ev.evaluate(train, train.episodes, test, test.episodes, ["probe"], seed=7,
                         valid_episodes=valid.episodes, registry=registry)
    assert seen == {"train": 6, "valid": 3, "seed": 7}
    assert result.n_train == 9 and list(result.scores) == ["probe"]


def test_average_accuracy_and_lead_time_follow_the_metric_definitions():
    train, test = toy_dataset(0, 9), toy_dataset(5, 9)
    result = ev.evaluate(train, train.episodes, test, test.episodes, ["direction"], fractions=(0.1, 0.333, 0.5, 1.0),
                         keep_posteriors=tuple(e.episode for e in test.episodes))
    s = result.scores["direction"]
    fine_mean_from_half = float(np.mean(s.sensitivity[ev.FINE_FRACTIONS >= 0.5]))
    assert s.measures["average_accuracy"][2] == pytest.approx(fine_mean_from_half)
    assert s.measures["average_accuracy"][3] == pytest.approx(s.measures["accuracy"][3])
    # from a fraction off the 1% grid: the mean over that fraction and the grid points after it
    grid = np.concatenate([[0.333], ev.FINE_FRACTIONS[ev.FINE_FRACTIONS > 0.333]])
    credit = [
        metrics.map_weights(s.posteriors[e.episode][metrics.fraction_rows(e.t, grid)])[:, GOALS.index(e.goal)]
        for e in test.episodes
    ]
    assert s.measures["average_accuracy"][1] == pytest.approx(float(np.mean(credit)))
    for k, e in enumerate(test.episodes):
        posterior = s.posteriors[e.episode]
        assert s.lead_times_s[k] == metrics.lead_time(e.t, posterior, GOALS.index(e.goal), metrics.LEAD_TIME_CONFIDENCE)
    assert s.sensitivity[0] == pytest.approx(1 / 3)  # no movement yet: a three-way tie


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--data", "{train}"], "--data needs --split"),
        (["--train", "{train}", "--test", "{train}"], "same dataset"),
        (["--train", "{train}", "--test", "{test}", "--methods", "psychic"], "unknown methods"),
        (["--train", "{train}", "--test", "{test}", "--fractions", "0.5,0.2"], "strictly increasing"),
        (["--train", "{train}", "--test", "{test}", "--fractions", "0,1"], "(0, 1]"),
        (["--train", "{train}", "--test", "{missing}"], "not a dataset directory"),
        (["--train", "{train}", "--test", "{test}", "--plot-episode", "nope"], "not a test episode"),
    ],
)
def test_bad_input_gets_a_clear_error(dirs, tmp_path, capsys, argv, message):
    paths = {"train": dirs / "train", "test": dirs / "test", "missing": tmp_path / "missing"}
    code, _, stderr = run_cli(capsys, *[a.format(**paths) for a in argv], "--json", str(tmp_path / "x.json"))
    assert code == 2
    assert message in stderr
    assert not (tmp_path / "x.json").exists()


def test_a_corrupt_dataset_is_reported_with_its_file(dirs, tmp_path, capsys):
    broken = tmp_path / "broken"
    write_dataset(toy_dataset(1, 3), broken)
    hand = broken / "hand.csv"
    hand.write_text(hand.read_text().replace("\n", "\nnot,a,number,at,all\n", 1))
    code, _, stderr = run_cli(capsys, "--train", str(dirs / "train"), "--test", str(broken))
    assert code == 2 and "hand.csv" in stderr


def test_help_lists_the_methods(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--help"])
    assert exit_info.value.code == 0
    assert "goal_likelihood+gaze" in capsys.readouterr().out


def test_high_rate_gaze_is_averaged_to_30_hz_before_fixation_detection():
    # 120 Hz gaze on the true goal with 1 cm noise per frame: frame-to-frame speed ~1.7 m/s is
    # above the I-VT threshold, the 4-frame average (~0.2 m/s) is below it (Mitra section 4)
    rng = np.random.default_rng(9)
    e = toy_dataset(0, 1).episodes[0]
    e.gaze_t = np.arange(e.t[0], e.t[-1], 1 / 120)
    e.gaze = GOALS.positions[GOALS.index(e.goal)] + rng.normal(0, 0.01, (len(e.gaze_t), 3))
    averaged = ev.episode_gaze_prior(e, GOALS)
    raw = ev.episode_gaze_prior(e, GOALS, rate_hz=None)
    assert np.argmax(averaged[-1]) == GOALS.index(e.goal) and averaged[-1].max() > 0.8
    np.testing.assert_allclose(raw[-1], 1 / 3)  # no fixation survives the raw noise
    cut = ev.cut_episode(e, e.t[len(e.t) // 2])
    np.testing.assert_allclose(ev.episode_gaze_prior(cut, GOALS), averaged[: len(cut.t)])  # causal


def test_a_gaze_method_reuses_its_fitted_hand_model():
    train, test = toy_dataset(0, 6, gaze=True), toy_dataset(1, 6, gaze=True)
    calls = []

    def fit(train_episodes, dataset, seed, valid_episodes=None):
        calls.append(seed)
        return ev.METHODS["markov"].fit(train_episodes, dataset, seed)

    def fit_fused(*args, **kwargs):
        return ev.GazeFusedPredictor(fit(*args, **kwargs))

    registry = {
        "hand": ev.Method("hand", fit, "a hand model"),
        "hand+gaze": ev.Method("hand+gaze", fit_fused, "fused", needs_gaze=True, hand_method="hand"),
    }
    both = ev.evaluate(train, train.episodes, test, test.episodes, ["hand", "hand+gaze"], registry=registry)
    assert calls == [0]
    alone = ev.evaluate(train, train.episodes, test, test.episodes, ["hand+gaze"], registry=registry)
    assert calls == [0, 0]  # without its hand method in the run, it trains its own
    assert both.scores["hand+gaze"].measures == alone.scores["hand+gaze"].measures
    # the gaze fixates the true goal from 0.2 s: fusing it can only help the log loss at 60%
    assert both.scores["hand+gaze"].measures["log_loss"][2] <= both.scores["hand"].measures["log_loss"][2]


KINECT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "intent-traj-kinect" / "human_kinect.pkl"


@pytest.mark.skipif(not KINECT.exists(), reason="real data absent: ../shared/data/intent-traj-kinect/human_kinect.pkl")
def test_baselines_on_real_kinect_reaches_of_another_person():
    from intentd.tools.import_intent_traj import build_dataset, load_kinect_pickle

    data = build_dataset(load_kinect_pickle(KINECT))
    result = ev.evaluate(data, data.split("train"), data, data.split("test"), BASELINES,
                         valid_episodes=data.split("valid"))
    accuracy = {n: s.measures["accuracy"] for n, s in result.scores.items()}
    assert accuracy["nearest_goal"][-1] >= 0.95  # a reach ends at its goal
    assert accuracy["direction"][1] >= accuracy["nearest_goal"][1] + 0.2  # heading tells before position
    for name, s in result.scores.items():
        assert s.causality_gap == 0.0, name
        assert accuracy[name][-1] >= 0.9, name
        assert s.measures["log_loss"][2] < s.measures["log_loss"][0], name


def four_subject_dataset(tmp_path) -> Path:
    episodes = []
    for k in range(4):  # four people, six reaches each
        for e in toy_dataset(10 + k, 6, name=f"p{k}-").episodes:
            e.subject = f"person{k}"
            episodes.append(e)
    write_dataset(Dataset("people", {"table": GOALS}, episodes), tmp_path / "people")
    return tmp_path / "people"


def test_cv_subject_folds_json_report_and_intervals(tmp_path, capsys):
    data = four_subject_dataset(tmp_path)
    code, stdout, stderr = run_cli(
        capsys, "--data", str(data), "--cv", "subject", "--methods", "nearest_goal,direction",
        "--json", str(tmp_path / "cv.json"), "--report", str(tmp_path / "cv.md"), "--plots", str(tmp_path / "plots"),
    )
    assert code == 0, stderr
    doc = json.loads((tmp_path / "cv.json").read_text())
    folds = doc["folds"]
    assert folds["scheme"] == "leave-one-subject-out" and folds["k"] == 4
    assert [f["test_subjects"] for f in folds["folds"]] == [[f"person{k}"] for k in range(4)]
    for f in folds["folds"]:  # validation on a person of the training side, never the test one
        assert len(f["valid_subjects"]) == 1 and f["valid_subjects"] != f["test_subjects"]
        assert f["episodes"] == {"train": 18, "test": 6}
    assert doc["episodes"]["test"] == 24  # every episode tested exactly once
    assert len(doc["lead_time_per_episode_s"]["direction"]) == 24
    for name in ("nearest_goal", "direction"):
        per_fold = np.array([f["methods"][name]["accuracy"] for f in folds["folds"]])
        np.testing.assert_allclose(doc["methods"][name]["accuracy"], per_fold.mean(axis=0))
        lo, hi = (np.array(folds["ci95"][name]["accuracy"][k], dtype=float) for k in ("low", "high"))
        assert np.all(lo <= per_fold.mean(axis=0) + 1e-12) and np.all(per_fold.mean(axis=0) <= hi + 1e-12)
        # the reliability bins hold every test episode once per fraction
        assert [sum(c) for c in doc["reliability"][name]["count"]] == [24] * 5
        # the pooled ECE is the mean over folds' measure recomputed on all 24, beside its reference
        r = doc["reliability"][name]
        assert np.all(np.array(r["ece_calibrated"]) <= np.array(r["ece_calibrated_q95"]))
        assert np.all(np.array(r["ece_calibrated"]) >= 0) and len(r["ece"]) == 5
        assert len(doc["methods"][name]["ece_calibrated"]) == 5
    report = (tmp_path / "cv.md").read_text()
    assert "## Folds (person-held-out)" in report and "| | mean |" in report
    assert "## Calibration against a calibrated predictor's ECE" in report
    assert (tmp_path / "plots" / "reliability_direction.png").read_bytes()[:8] == PNG_MAGIC


def test_cv_trains_each_fold_without_its_test_subjects(tmp_path):
    from intentd.protocol.dataset import read_dataset

    seen = []

    def spy(train, dataset, seed, valid_episodes=None):
        seen.append(({e.subject for e in train}, {e.subject for e in valid_episodes or []}))
        return ev.BASELINES["nearest_goal"]().fit(train, dataset)

    registry = {"spy": ev.Method("spy", spy, "records what it was trained on")}
    dataset = read_dataset(four_subject_dataset(tmp_path))
    result = ev.cross_validate(dataset, ["spy"], (0.5, 1.0), registry=registry)
    assert len(seen) == 4
    for k, (train_subjects, valid_subjects) in enumerate(seen):
        assert f"person{k}" not in train_subjects | valid_subjects
        assert len(train_subjects) == 2 and len(valid_subjects) == 1
    assert result.n_test == 24 and result.folds is not None


def test_cv_needs_two_subjects_and_sane_folds(tmp_path, capsys):
    one = toy_dataset(5, 6, name="solo")
    for e in one.episodes:
        e.subject = "only"
    write_dataset(one, tmp_path / "solo")
    code, _, stderr = run_cli(capsys, "--data", str(tmp_path / "solo"), "--cv", "subject", "--methods", "nearest_goal")
    assert code == 2 and "at least two subjects" in stderr and "'only'" in stderr
    people = four_subject_dataset(tmp_path)
    code, _, stderr = run_cli(capsys, "--data", str(people), "--cv", "subject", "--folds", "5", "--methods", "nearest_goal")
    assert code == 2 and "--folds must be between 2 and the number of subjects (4)" in stderr
    code, _, stderr = run_cli(capsys, "--data", str(people), "--folds", "2", "--methods", "nearest_goal")
    assert code == 2 and "--folds goes with --cv subject" in stderr
    code, _, stderr = run_cli(capsys, "--data", str(people), "--cv", "subject", "--folds", "2",
                              "--methods", "nearest_goal", "--json", str(tmp_path / "k2.json"))
    assert code == 0, stderr
    doc = json.loads((tmp_path / "k2.json").read_text())
    assert [f["test_subjects"] for f in doc["folds"]["folds"]] == [["person0", "person2"], ["person1", "person3"]]


def test_fold_interval_is_a_t_interval():
    mean, lo, hi = ev.fold_interval([0.5, 0.7, 0.9])
    assert mean == pytest.approx(0.7)
    assert hi - mean == pytest.approx(4.303 * 0.2 / np.sqrt(3))  # t_{0.975, 2} s / sqrt(K)
    assert ev.fold_interval([0.4]) == (0.4, 0.4, 0.4)


def test_eval_scores_an_existing_model_file_without_retraining(dirs, tmp_path, capsys):
    from intentd.tools.bench_zenoh import write_random_model

    model = write_random_model(tmp_path / "m.json", dt=1 / 30)
    code, stdout, stderr = run_cli(capsys, "--train", str(dirs / "train"), "--test", str(dirs / "test"),
                                   "--model", str(model), "--methods", "nearest_goal", "--no-forecast",
                                   "--json", str(tmp_path / "e.json"), "--report", str(tmp_path / "r.md"))
    assert code == 0, stderr
    doc = json.loads((tmp_path / "e.json").read_text())
    assert list(doc["methods"]) == ["nearest_goal", "model"]
    assert "fitting" in stderr and "eval: model: fitted in" in stderr
    assert "the model file m.json, not retrained" in (tmp_path / "r.md").read_text()
    assert "gaze" in doc["unavailable"]["model+gaze"]  # the toy test set has no gaze
    code, _, stderr = run_cli(capsys, "--train", str(dirs / "train"), "--test", str(dirs / "test"),
                              "--model", str(tmp_path / "missing.json"))
    assert code == 2 and "missing.json" in stderr


def test_the_reliability_block_is_computed_once_per_method():
    """The JSON, the plots and the report read one reliability block per method: the calibrated
    reference's resampling runs once, and all three show the same numbers."""
    from intentd.tools.evaluate import MethodScores, reliability_json

    rng = np.random.default_rng(0)
    confidence = rng.uniform(0.3, 1.0, (2, 40))
    scores = MethodScores("m", {}, np.zeros(40), np.zeros(3), 0.0, 0.0, 0.0, {}, confidence,
                          (rng.uniform(size=(2, 40)) < confidence).astype(float))
    first = reliability_json(scores)
    assert len(first["ece"]) == 2 and reliability_json(scores) is first


def test_cv_says_which_folds_scored_a_method_some_folds_cannot_make(tmp_path):
    """A method one fold's model cannot make is averaged over the folds that scored it: the JSON
    (folds.scored_folds) and the report say which, so its mean is not read as the others'."""
    from intentd.protocol.dataset import read_dataset

    calls = []

    def sometimes(train, dataset, seed, valid_episodes=None):
        calls.append(1)
        if len(calls) % 2 == 0:  # the second and fourth folds cannot make it (reported as failed there)
            raise RuntimeError("not in this fold")
        return ev.BASELINES["nearest_goal"]().fit(train, dataset)

    registry = {"always": ev.Method("always", lambda train, dataset, seed, valid_episodes=None:
                                    ev.BASELINES["nearest_goal"]().fit(train, dataset), "every fold"),
                "sometimes": ev.Method("sometimes", sometimes, "odd folds")}
    dataset = read_dataset(four_subject_dataset(tmp_path))
    result = ev.cross_validate(dataset, ["always", "sometimes"], (0.5, 1.0), registry=registry)
    assert result.folds.scored_folds("always") == [1, 2, 3, 4]
    assert result.folds.scored_folds("sometimes") == [1, 3]
    doc = result.folds.to_json()
    assert doc["scored_folds"] == {"sometimes": [1, 3]}
    # the combined accuracy is the mean over folds 1 and 3 alone
    per_fold = [result.folds.evaluations[k].scores["sometimes"].measures["accuracy"] for k in (0, 2)]
    np.testing.assert_allclose(result.scores["sometimes"].measures["accuracy"], np.mean(per_fold, axis=0))
    report = ev.markdown_report(result, {}, registry)
    assert "| sometimes | odd folds (scored in folds 1, 3 of 4 only: its means are over those) |" in report
    assert "| always | every fold |" in report


def test_a_long_scoring_reports_its_progress(monkeypatch):
    """Every PROGRESS_EVERY_S seconds a scoring says how many episodes it has scored (here every
    episode, the interval set to zero), so a slow method is not a silent one."""
    monkeypatch.setattr(ev, "PROGRESS_EVERY_S", 0.0)
    train, test = toy_dataset(1, 8), toy_dataset(2, 3)
    lines: list[str] = []
    ev.evaluate(train, train.episodes, test, test.episodes, methods=["direction"],
                      fractions=np.array([0.5, 1.0]), forecast=False, log=lines.append)
    assert [line for line in lines if "scored 1 of 3" in line or "scored 3 of 3" in line] == [
        "eval: direction: scored 1 of 3 episodes", "eval: direction: scored 3 of 3 episodes"]
