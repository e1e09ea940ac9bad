"""Dataset format v1: exact round trip, and every malformed-file case located by file, line, column."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from intentd.protocol.dataset import (
    Dataset,
    DatasetError,
    Episode,
    GoalSet,
    Problem,
    canonical_files,
    dataset_hash,
    read_dataset,
    write_dataset,
)

# --------------------------------------------------------------------------------------
# A small valid dataset as raw text, so each test can break exactly one thing.

VALID = {
    "dataset.json": '{\n  "format": "intentd-dataset",\n  "version": 1,\n  "name": "tiny",\n  "units": "m"\n}\n',
    "goals.csv": "goal_set,goal,x,y,z\ns,a,0.0,0.0,0.0\ns,b,1.0,0.0,0.0\n",
    "episodes.csv": "episode,goal_set,goal,subject,split\ne1,s,a,p1,train\ne2,s,b,,test\n",
    "hand.csv": "episode,t,x,y,z\ne1,0.0,0.0,0.0,0.0\ne1,0.1,0.1,0.0,0.0\ne2,0.0,0.0,0.0,0.0\ne2,0.1,0.2,0.0,0.0\n",
    "gaze.csv": "episode,t,x,y,z\ne1,0.0,1.0,1.0,1.0\ne1,0.01,,,\ne2,0.0,nan,1.0,1.0\n",
}


def make(tmp_path: Path, **files: str | None) -> Path:
    """VALID with some files replaced (text) or removed (None)."""
    directory = tmp_path / "ds"
    directory.mkdir()
    for name, text in {**VALID, **{k.replace("_", "."): v for k, v in files.items()}}.items():
        if text is not None:
            (directory / name).write_text(text, encoding="utf-8")
    return directory


def problems_of(directory: Path) -> list[Problem]:
    with pytest.raises(DatasetError) as caught:
        read_dataset(directory)
    assert caught.value.problems, "a DatasetError must carry its problems"
    return caught.value.problems


def only_problem(directory: Path) -> Problem:
    problems = problems_of(directory)
    assert len(problems) == 1, "\n".join(map(str, problems))
    return problems[0]


def test_valid_fixture_reads(tmp_path):
    ds = read_dataset(make(tmp_path))
    assert ds.name == "tiny" and ds.units == "m" and ds.description == "" and ds.extra == {}
    assert list(ds.goal_sets) == ["s"]
    assert ds.goal_sets["s"].ids == ("a", "b")
    np.testing.assert_array_equal(ds.goal_sets["s"].positions, [[0, 0, 0], [1, 0, 0]])
    e1, e2 = ds.episodes
    assert (e1.episode, e1.goal, e1.subject, e1.split) == ("e1", "a", "p1", "train")
    assert (e2.episode, e2.goal, e2.subject, e2.split) == ("e2", "b", "", "test")
    np.testing.assert_array_equal(e1.t, [0.0, 0.1])
    np.testing.assert_array_equal(e2.hand[:, 0], [0.0, 0.2])
    assert e1.gaze.shape == (2, 3) and np.isnan(e1.gaze[1]).all() and not np.isnan(e1.gaze[0]).any()
    # One missing coordinate invalidates the whole gaze sample.
    assert e2.gaze.shape == (1, 3) and np.isnan(e2.gaze).all()
    assert ds.goal_position(e2).tolist() == [1.0, 0.0, 0.0]
    assert ds.split("train") == [e1] and ds.split("all") == [e1, e2]


def test_interleaved_rows_are_grouped_keeping_file_order(tmp_path):
    hand = "episode,t,x,y,z,extra\ne2,0.0,0,0,0,q\ne1,0.0,1,0,0,q\ne2,0.5,2,0,0,q\ne1,0.2,3,0,0,q\ne1,0.3,4,0,0,q\n"
    ds = read_dataset(make(tmp_path, hand_csv=hand, gaze_csv=None))
    e1, e2 = ds.episodes
    assert e1.t.tolist() == [0.0, 0.2, 0.3] and e1.hand[:, 0].tolist() == [1, 3, 4]
    assert e2.t.tolist() == [0.0, 0.5] and e2.hand[:, 0].tolist() == [0, 2]
    assert e1.gaze is None and e1.gaze_t is None


def test_episode_without_gaze_rows_has_none(tmp_path):
    ds = read_dataset(make(tmp_path, gaze_csv="episode,t,x,y,z\ne1,0.0,1,1,1\n"))
    assert ds.episodes[0].gaze.shape == (1, 3)
    assert ds.episodes[1].gaze is None and ds.episodes[1].gaze_t is None


# --------------------------------------------------------------------------------------
# Exact round trip


def random_dataset(seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    sets = {
        "near": GoalSet("near", ("a", "b,c", 'q"uote'), rng.normal(size=(3, 3))),
        "far": GoalSet("far", ("x",), np.array([[1e-300, -0.0, 123456789.123456789]])),
    }
    episodes = []
    for i in range(12):
        n = int(rng.integers(1, 40))
        t = np.cumsum(rng.uniform(1e-3, 0.05, n)) + rng.normal()
        hand = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-8, 3)
        gaze_t = gaze = None
        if i % 3:
            m = int(rng.integers(1, 100))
            gaze_t = np.cumsum(rng.uniform(1e-4, 0.01, m))
            gaze = rng.normal(size=(m, 3))
            gaze[rng.random(m) < 0.2] = np.nan
        name = "near" if i % 2 else "far"
        episodes.append(Episode(
            episode=f"ep {i}, ünïcode" if i == 5 else f"e{i:02d}",
            goal_set=name, goal=sets[name].ids[i % len(sets[name].ids)],
            t=t, hand=hand, subject=f"s{i % 4}" if i % 5 else "",
            split=("train", "valid", "test", "")[i % 4], gaze_t=gaze_t, gaze=gaze,
        ))
    return Dataset(
        name="round trip", goal_sets=sets, episodes=episodes, description="several\nlines",
        source="random", extra={"zeta": {"nested": [1, 2.5, None]}, "alpha": "kept in order"},
    )


def bits(array: np.ndarray) -> bytes:
    return np.ascontiguousarray(array, dtype=np.float64).tobytes()


def test_round_trip_is_exact(tmp_path):
    original = random_dataset()
    write_dataset(original, tmp_path / "a" / "b")
    back = read_dataset(tmp_path / "a" / "b")
    assert (back.name, back.description, back.source, back.units) == (
        original.name, original.description, original.source, original.units)
    assert back.extra == original.extra and list(back.extra) == list(original.extra)
    assert list(back.goal_sets) == list(original.goal_sets)
    for name, goal_set in original.goal_sets.items():
        assert back.goal_sets[name].ids == goal_set.ids
        assert bits(back.goal_sets[name].positions) == bits(goal_set.positions)  # -0.0 and 1e-300 too
    assert [e.episode for e in back.episodes] == [e.episode for e in original.episodes]
    for a, b in zip(original.episodes, back.episodes):
        assert (a.goal_set, a.goal, a.subject, a.split) == (b.goal_set, b.goal, b.subject, b.split)
        assert bits(a.t) == bits(b.t) and bits(a.hand) == bits(b.hand)
        if a.gaze is None:
            assert b.gaze is None and b.gaze_t is None
        else:
            assert bits(a.gaze_t) == bits(b.gaze_t)
            assert np.array_equal(np.isnan(a.gaze), np.isnan(b.gaze))
            assert bits(a.gaze) == bits(b.gaze)  # NaN written empty, read back as the same NaN
    # Writing what was read gives the same bytes, and the hash ties the two.
    assert canonical_files(back) == canonical_files(original)
    assert dataset_hash(tmp_path / "a" / "b") == dataset_hash(original)


def test_writer_output_is_canonical_and_gaze_only_when_present(tmp_path):
    ds = random_dataset()
    for e in ds.episodes:
        e.gaze_t = e.gaze = None
    (tmp_path / "gaze.csv").write_text("stale")
    write_dataset(ds, tmp_path)
    assert not (tmp_path / "gaze.csv").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset.json", "episodes.csv", "goals.csv", "hand.csv"]
    header = json.loads((tmp_path / "dataset.json").read_text())
    assert list(header)[:4] == ["format", "version", "name", "units"] and header["version"] == 1
    assert (tmp_path / "hand.csv").read_text().splitlines()[0] == "episode,t,x,y,z"


def test_hash_changes_with_content():
    a, b = random_dataset(), random_dataset()
    assert dataset_hash(a) == dataset_hash(b)
    b.episodes[3].hand[2, 1] = np.nextafter(b.episodes[3].hand[2, 1], np.inf)  # one ulp
    assert dataset_hash(a) != dataset_hash(b)
    b = random_dataset()
    b.episodes[0].split = "valid" if b.episodes[0].split != "valid" else "test"
    assert dataset_hash(a) != dataset_hash(b)


def test_hash_ignores_float_spelling(tmp_path):
    plain = make(tmp_path)
    spelled = tmp_path / "spelled"
    shutil.copytree(plain, spelled)
    (spelled / "goals.csv").write_text("goal_set,goal,x,y,z\ns,a,0,0e0,0.000\ns,b,1.00,0,0\n")
    assert dataset_hash(plain) == dataset_hash(spelled)


def test_writer_refuses_what_the_reader_would_reject(tmp_path):
    ds = random_dataset()
    ds.episodes[0].t = ds.episodes[0].t[::-1].copy() if len(ds.episodes[0].t) > 1 else np.array([0.0, 0.0])
    ds.episodes[1].goal = "nowhere"
    with pytest.raises(DatasetError) as caught:
        write_dataset(ds, tmp_path / "out")
    messages = [str(p) for p in caught.value.problems]
    assert any("strictly increasing" in m for m in messages)
    assert any("unknown goal" in m for m in messages)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------
# Malformed files: one problem each, located exactly.

HAND = VALID["hand.csv"]
EPISODES = VALID["episodes.csv"]
GOALS = VALID["goals.csv"]
GAZE = VALID["gaze.csv"]
JSON_OK = VALID["dataset.json"]

CASES = {
    "unknown goal set": (dict(episodes_csv=EPISODES.replace("e2,s,b", "e2,zz,b")), ("episodes.csv", 3, "goal_set", "unknown goal set 'zz'")),
    "unknown goal": (dict(episodes_csv=EPISODES.replace("e1,s,a", "e1,s,q")), ("episodes.csv", 2, "goal", "unknown goal 'q'")),
    "duplicate episode": (dict(episodes_csv=EPISODES + "e1,s,b,p2,valid\n"), ("episodes.csv", 4, "episode", "duplicate episode 'e1' (first on line 2)")),
    "duplicate goal": (dict(goals_csv=GOALS + "s,a,5,5,5\n"), ("goals.csv", 4, "goal", "duplicate goal 'a'")),
    "empty episode id": (dict(episodes_csv=EPISODES + ",s,a,,\n"), ("episodes.csv", 4, "episode", "empty id")),
    "time goes back": (dict(hand_csv=HAND.replace("e1,0.1,", "e1,-0.1,")), ("hand.csv", 3, "t", "not after")),
    "time stands still": (dict(hand_csv=HAND.replace("e2,0.1,", "e2,0.0,")), ("hand.csv", 5, "t", "not after")),
    "gaze time stands still": (dict(gaze_csv=GAZE.replace("e1,0.01,", "e1,0.0,")), ("gaze.csv", 3, "t", "not after")),
    "missing column": (dict(hand_csv=HAND.replace("episode,t,x,y,z", "episode,t,x,y,w")), ("hand.csv", 1, "z", "missing column")),
    "duplicated column": (dict(goals_csv=GOALS.replace("goal_set,goal,x,y,z", "goal_set,goal,x,y,z,x").replace(".0\n", ".0,9\n")), ("goals.csv", 1, "x", "appears 2 times")),
    "missing hand file": (dict(hand_csv=None), ("hand.csv", 0, "", "missing file")),
    "missing goals file": (dict(goals_csv=None), ("goals.csv", 0, "", "missing file")),
    "missing json": (dict(dataset_json=None), ("dataset.json", 0, "", "missing file")),
    "empty csv": (dict(episodes_csv=""), ("episodes.csv", 1, "", "empty file")),
    "non-numeric": (dict(hand_csv=HAND.replace("e2,0.0,0.0,", "e2,0.0,abc,")), ("hand.csv", 4, "x", "not a number: 'abc'")),
    "empty number": (dict(hand_csv=HAND.replace("e1,0.1,0.1,0.0,0.0", "e1,0.1,0.1,,0.0")), ("hand.csv", 3, "y", "empty value")),
    "nan in hand": (dict(hand_csv=HAND.replace("e2,0.1,0.2,0.0,0.0", "e2,0.1,0.2,0.0,nan")), ("hand.csv", 5, "z", "non-finite value 'nan'")),
    "inf in hand": (dict(hand_csv=HAND.replace("e2,0.1,0.2,", "e2,0.1,inf,")), ("hand.csv", 5, "x", "non-finite")),
    "overflow in hand": (dict(hand_csv=HAND.replace("e2,0.1,0.2,", "e2,0.1,1e999,")), ("hand.csv", 5, "x", "non-finite")),
    "nan time": (dict(hand_csv=HAND.replace("e2,0.1,", "e2,nan,")), ("hand.csv", 5, "t", "non-finite")),
    "inf in gaze": (dict(gaze_csv=GAZE.replace("e1,0.0,1.0,", "e1,0.0,-inf,")), ("gaze.csv", 2, "x", "non-finite")),
    "nan gaze time": (dict(gaze_csv=GAZE.replace("e2,0.0,nan", "e2,nan,nan")), ("gaze.csv", 4, "t", "non-finite")),
    "nan goal": (dict(goals_csv=GOALS.replace("s,b,1.0,0.0,0.0", "s,b,1.0,NaN,0.0")), ("goals.csv", 3, "y", "non-finite")),
    "episode without hand": (dict(hand_csv="episode,t,x,y,z\ne1,0.0,0,0,0\n"), ("episodes.csv", 3, "episode", "episode 'e2' has no hand samples")),
    "hand of unknown episode": (dict(hand_csv=HAND + "e9,0.0,0,0,0\n"), ("hand.csv", 6, "episode", "unknown episode 'e9'")),
    "gaze of unknown episode": (dict(gaze_csv=GAZE + "e7,0.0,1,1,1\ne7,0.1,1,1,1\n"), ("gaze.csv", 5, "episode", "unknown episode 'e7' (2 rows, lines 5-6)")),
    "bad split": (dict(episodes_csv=EPISODES.replace("p1,train", "p1,training")), ("episodes.csv", 2, "split", "bad split 'training'")),
    "short row": (dict(hand_csv=HAND + "e1,0.2,0,0\n"), ("hand.csv", 6, "", "row has 4 fields, the header has 5")),
    "wrong format": (dict(dataset_json=JSON_OK.replace("intentd-dataset", "other")), ("dataset.json", 2, "format", "expected 'intentd-dataset'")),
    "wrong version": (dict(dataset_json=JSON_OK.replace('"version": 1', '"version": 2')), ("dataset.json", 3, "version", "unsupported version 2")),
    "version as text": (dict(dataset_json=JSON_OK.replace('"version": 1', '"version": "1"')), ("dataset.json", 3, "version", "unsupported version '1'")),
    "version as bool": (dict(dataset_json=JSON_OK.replace('"version": 1', '"version": true')), ("dataset.json", 3, "version", "unsupported version True")),
    "wrong units": (dict(dataset_json=JSON_OK.replace('"units": "m"', '"units": "cm"')), ("dataset.json", 5, "units", "expected 'm' (metres), found 'cm'")),
    "missing name": (dict(dataset_json=JSON_OK.replace('  "name": "tiny",\n', "")), ("dataset.json", 1, "name", "missing key")),
    "name not text": (dict(dataset_json=JSON_OK.replace('"tiny"', "3")), ("dataset.json", 4, "name", "expected a string")),
    "malformed json": (dict(dataset_json=JSON_OK.replace('"version": 1,', '"version": 1')), ("dataset.json", 4, "", "malformed JSON")),
    "json not an object": (dict(dataset_json="[1, 2]\n"), ("dataset.json", 1, "", "expected a JSON object")),
    "not utf-8": (dict(episodes_csv=EPISODES.replace("p1", "p\udcff1")), ("episodes.csv", 0, "", "not UTF-8")),
}


@pytest.mark.parametrize("case", list(CASES))
def test_malformed_file_is_located(tmp_path, case):
    files, (file, line, column, message) = CASES[case]
    if case == "not utf-8":
        directory = make(tmp_path)
        (directory / "episodes.csv").write_bytes(EPISODES.replace("p1", "p\xff1").encode("latin-1"))
    else:
        directory = make(tmp_path, **files)
    problem = only_problem(directory)
    assert (problem.file, problem.line, problem.column) == (file, line, column), str(problem)
    assert message in problem.message, str(problem)


def test_line_numbers_follow_quoted_newlines(tmp_path):
    episodes = 'episode,goal_set,goal,subject,split\ne1,s,a,"two\nlines",train\ne2,s,b,,tset\n'
    problem = only_problem(make(tmp_path, episodes_csv=episodes))
    assert (problem.file, problem.line, problem.column) == ("episodes.csv", 4, "split")


def test_blank_lines_are_skipped_but_counted(tmp_path):
    hand = "episode,t,x,y,z\ne1,0.0,0,0,0\n\ne1,0.1,0,0,0\ne2,0.0,0,0,0\ne2,x,0,0,0\n"
    problem = only_problem(make(tmp_path, hand_csv=hand))
    assert (problem.file, problem.line, problem.column) == ("hand.csv", 6, "t")


def test_not_a_directory(tmp_path):
    with pytest.raises(DatasetError, match="not a dataset directory"):
        read_dataset(tmp_path / "nowhere")


def test_every_problem_is_reported(tmp_path):
    directory = make(
        tmp_path,
        dataset_json=JSON_OK.replace('"units": "m"', '"units": "mm"').replace("intentd-dataset", "x"),
        goals_csv=GOALS + "s,b,2,2,2\n",
        episodes_csv=EPISODES.replace("p1,train", "p1,nope") + "e3,s,c,,\ne4,s,a,,\n",
        hand_csv=HAND.replace("e2,0.1,0.2", "e2,0.0,zz") + "e5,0,0,0,0\ne3,0.0,0,0,0\n",
        gaze_csv=GAZE.replace("e1,0.01,,,", "e1,0.01,inf,,"),
    )
    problems = problems_of(directory)
    found = {(p.file, p.line, p.column) for p in problems}
    expected = {
        ("dataset.json", 2, "format"),
        ("dataset.json", 5, "units"),
        ("goals.csv", 4, "goal"),
        ("episodes.csv", 2, "split"),
        ("episodes.csv", 4, "goal"),
        ("episodes.csv", 5, "episode"),  # e4 has no hand samples
        ("hand.csv", 5, "t"),
        ("hand.csv", 5, "x"),
        ("hand.csv", 6, "episode"),
        ("gaze.csv", 3, "x"),
    }
    assert found == expected, "\n".join(map(str, problems))
    assert len(problems) == len(expected)
    with pytest.raises(DatasetError) as caught:
        read_dataset(directory)
    text = str(caught.value)
    assert text.splitlines()[0].startswith(f"{len(expected)} problems in ")
    for p in problems:
        assert f"{p.file}:{p.line}: {p.column}: {p.message}" in text


def test_message_is_capped_but_problems_are_complete(tmp_path):
    from intentd.protocol.dataset import MAX_PROBLEMS_SHOWN

    rows = "".join(f"e1,{i},x,0,0\n" for i in range(MAX_PROBLEMS_SHOWN + 20))
    problems = problems_of(make(tmp_path, hand_csv="episode,t,x,y,z\ne2,0,0,0,0\n" + rows))
    assert len(problems) == MAX_PROBLEMS_SHOWN + 20
    with pytest.raises(DatasetError) as caught:
        read_dataset(tmp_path / "ds")
    lines = str(caught.value).splitlines()
    assert len(lines) == MAX_PROBLEMS_SHOWN + 2 and lines[-1] == "... and 20 more (all in .problems)"


def test_samples_are_checked_even_without_usable_episodes(tmp_path):
    directory = make(tmp_path, episodes_csv=None, hand_csv=HAND.replace("e2,0.1,0.2", "e2,-1.0,oops"))
    found = {(p.file, p.line, p.column) for p in problems_of(directory)}
    assert found == {("episodes.csv", 0, ""), ("hand.csv", 5, "t"), ("hand.csv", 5, "x")}
