"""Dataset format v1: a directory of CSV files (see README, "Data and model formats").

| file           | columns / content                                                          |
|----------------|----------------------------------------------------------------------------|
| dataset.json   | {"format": "intentd-dataset", "version": 1, "name", "units": "m"} (+ description, source) |
| goals.csv      | goal_set,goal,x,y,z                                                        |
| episodes.csv   | episode,goal_set,goal,subject,split                                        |
| hand.csv       | episode,t,x,y,z   (t in seconds, strictly increasing within an episode)    |
| gaze.csv       | episode,t,x,y,z   (optional; empty or NaN coordinates = invalid sample)    |

Ids are strings; extra columns are ignored. The reader reports every problem with file,
line and column and never guesses; the writer round-trips exactly (floats are written with
`repr`, the shortest string that reads back to the same double).

Reading rules, precisely:

- Line numbers are those of the file (the header is line 1); a problem that concerns a whole
  file has line 0. The column of a problem is the CSV column name (for dataset.json, the key).
- Rows of hand.csv and gaze.csv may come in any order across episodes: they are grouped by
  episode and keep file order within one. Time must then be strictly increasing.
- Blank lines are skipped; a row with more or fewer fields than the header is a problem.
- A gaze row with any empty or NaN coordinate is an invalid sample and is stored as a row of
  NaN (a blink, a lost pupil). Infinite values are errors everywhere; NaN is an error
  everywhere except in gaze coordinates.
- An episode with no row in gaze.csv has ``gaze_t = gaze = None``.
- Rows that name an unknown episode are reported once per unknown id (first line, row count).
- Extra keys of dataset.json are kept, in file order, in `Dataset.extra`.

`dataset_hash` is the SHA-256 of the canonical serialisation (the exact bytes the writer
produces), so a dataset and the directory it was written to, or any directory that reads
back to the same values, hash alike.
"""
from __future__ import annotations

import csv
import gc
import hashlib
import io
import json
import os
import re
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

FORMAT = "intentd-dataset"
VERSION = 1
SPLITS = ("train", "valid", "test", "")

DATASET_JSON = "dataset.json"
GOALS_CSV = "goals.csv"
EPISODES_CSV = "episodes.csv"
HAND_CSV = "hand.csv"
GAZE_CSV = "gaze.csv"

GOALS_COLUMNS = ("goal_set", "goal", "x", "y", "z")
EPISODES_COLUMNS = ("episode", "goal_set", "goal", "subject", "split")
SAMPLES_COLUMNS = ("episode", "t", "x", "y", "z")
_RESERVED_KEYS = ("format", "version", "name", "units", "description", "source")


@dataclass(frozen=True)
class GoalSet:
    """Candidate goals of one scene: ids in file order and their positions (G, 3) in metres."""

    name: str
    ids: tuple[str, ...]
    positions: np.ndarray

    def index(self, goal_id: str) -> int:
        return self.ids.index(goal_id)

    def position(self, goal_id: str) -> np.ndarray:
        """The (3,) position of one goal."""
        return self.positions[self.index(goal_id)]


@dataclass
class Episode:
    """One reach from movement onset to its end, with its true goal."""

    episode: str
    goal_set: str
    goal: str
    t: np.ndarray  # (T,) seconds, strictly increasing
    hand: np.ndarray  # (T, 3) metres
    subject: str = ""
    split: str = ""
    gaze_t: np.ndarray | None = None  # (Tg,) seconds
    gaze: np.ndarray | None = None  # (Tg, 3) metres; rows of NaN are invalid samples
    # the last hand sample is known to be the reach's end, as a sample marked reach "end" is to
    # the daemon: set where a whole reach is scored (intentd eval), never by the reader, so a
    # training never sees it; a reach cut short is not ended
    ended: bool = False

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def whole(self) -> "Episode":
        """This episode as a whole reach: its last sample the known end (``ended``)."""
        return self if self.ended else replace(self, ended=True)


@dataclass
class Dataset:
    name: str
    goal_sets: dict[str, GoalSet]
    episodes: list[Episode]
    description: str = ""
    source: str = ""
    units: str = "m"
    extra: dict = field(default_factory=dict)  # other keys of dataset.json, kept on round trip

    def split(self, *names: str) -> list[Episode]:
        """Episodes whose split is one of `names` ("all" selects every episode)."""
        if "all" in names:
            return list(self.episodes)
        return [e for e in self.episodes if e.split in names]

    def goals_of(self, episode: Episode) -> GoalSet:
        return self.goal_sets[episode.goal_set]

    def goal_position(self, episode: Episode) -> np.ndarray:
        """The (3,) position of an episode's true goal."""
        return self.goals_of(episode).position(episode.goal)


# --------------------------------------------------------------------------------------
# Problems


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset: where (file, 1-based line, column name) and what."""

    file: str
    line: int
    column: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.column}: {self.message}"


MAX_PROBLEMS_SHOWN = 500  # in the message; `.problems` always holds every one


class DatasetError(ValueError):
    """A dataset that cannot be read (or written) as it is; `.problems` lists every problem."""

    def __init__(self, problems: list[Problem], path: str | os.PathLike | None = None):
        self.problems = list(problems)
        self.path = None if path is None else str(path)
        where = f" in {self.path}" if self.path else ""
        head = f"{len(self.problems)} problem{'s' if len(self.problems) != 1 else ''}{where}:"
        shown = [str(p) for p in self.problems[:MAX_PROBLEMS_SHOWN]]
        if len(self.problems) > MAX_PROBLEMS_SHOWN:
            shown.append(f"... and {len(self.problems) - MAX_PROBLEMS_SHOWN} more (all in .problems)")
        super().__init__("\n".join([head, *shown]))


# --------------------------------------------------------------------------------------
# Reading


@dataclass
class _Table:
    """The wanted columns of one CSV file as tuples of strings, with each row's line number."""

    columns: dict[str, tuple[str, ...]]
    lines: np.ndarray  # (R,) int64

    def __len__(self) -> int:
        return len(self.lines)


def _read_table(
    directory: Path, file: str, wanted: tuple[str, ...], problems: list[Problem], *, required: bool = True
) -> _Table | None:
    """Rows of a CSV file whose width matches its header; None when it cannot be used."""
    path = directory / file
    if not path.is_file():
        if required:
            problems.append(Problem(file, 0, "", "missing file"))
        return None
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle, strict=True)
            header = next(reader, None)
            rows: list[list[str]] = list(reader)
        if header is None or reader.line_num == len(rows) + 1:
            lines = range(2, len(rows) + 2)  # one record a line: no need to track them
        else:  # a quoted field spans lines: read again, noting where each record ends
            with open(path, newline="", encoding="utf-8-sig") as handle:
                reader = csv.reader(handle, strict=True)
                next(reader)
                rows, lines = [], []
                for row in reader:
                    rows.append(row)
                    lines.append(reader.line_num)
    except UnicodeDecodeError as error:
        problems.append(Problem(file, 0, "", f"not UTF-8 text ({error.reason} at byte {error.start})"))
        return None
    except csv.Error as error:
        problems.append(Problem(file, reader.line_num, "", f"malformed CSV: {error}"))
        return None
    if header is None:
        problems.append(Problem(file, 1, "", "empty file (no header)"))
        return None
    header = [name.strip() for name in header]
    index: dict[str, int] = {}
    usable = True
    for name in wanted:
        count = header.count(name)
        if count == 0:
            problems.append(Problem(file, 1, name, "missing column"))
            usable = False
        elif count > 1:
            problems.append(Problem(file, 1, name, f"column appears {count} times in the header"))
            usable = False
        else:
            index[name] = header.index(name)
    if not usable:
        return None
    width = len(header)
    widths = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    if (widths == width).all():
        good_rows, good_lines = rows, np.asarray(lines, dtype=np.int64)
    else:
        good_rows, good_lines = [], []
        for row, line in zip(rows, lines):
            if len(row) == width:
                good_rows.append(row)
                good_lines.append(line)
            elif row:  # blank lines are skipped
                problems.append(Problem(file, line, "", f"row has {len(row)} fields, the header has {width}"))
    if good_rows:
        transposed = list(zip(*good_rows))
        columns = {name: transposed[i] for name, i in index.items()}
    else:
        columns = {name: () for name in wanted}
    return _Table(columns, np.asarray(good_lines, dtype=np.int64))


def _floats(
    table: _Table,
    file: str,
    column: str,
    problems: list[Problem],
    *,
    allow_nan: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A column as float64 and a mask of the rows whose value is valid.

    With ``allow_nan`` an empty cell reads as NaN and NaN is valid; infinities never are.
    """
    values = table.columns[column]
    if allow_nan and "" in values:
        values = ["nan" if v == "" else v for v in values]
    try:
        array = np.array(values, dtype=np.float64)
        parsed = np.ones(len(array), dtype=bool)
    except ValueError:  # find the culprits one by one
        array = np.full(len(values), np.nan)
        parsed = np.zeros(len(values), dtype=bool)
        for i, text in enumerate(values):
            try:
                array[i] = float("nan" if allow_nan and not text.strip() else text)
                parsed[i] = True
            except ValueError:
                message = f"not a number: {text!r}" if text.strip() else "empty value"
                problems.append(Problem(file, int(table.lines[i]), column, message))
    finite = np.isfinite(array)
    bad = parsed & ~finite & ~(allow_nan & np.isnan(array))
    for i in np.flatnonzero(bad):
        problems.append(Problem(file, int(table.lines[i]), column, f"non-finite value {values[i]!r}"))
    valid = parsed & ~bad
    return array, valid


def _ids(table: _Table, file: str, column: str, problems: list[Problem]) -> tuple[str, ...]:
    values = table.columns[column]
    for i, value in enumerate(values):
        if not value:
            problems.append(Problem(file, int(table.lines[i]), column, "empty id"))
    return values


def _json_line(text: str, key: str) -> int:
    """Line of the first occurrence of `"key":` in a JSON text (1 if not found)."""
    match = re.search(r'"' + re.escape(key) + r'"\s*:', text)
    return text.count("\n", 0, match.start()) + 1 if match else 1


def _read_header(directory: Path, problems: list[Problem]) -> dict | None:
    path = directory / DATASET_JSON
    if not path.is_file():
        problems.append(Problem(DATASET_JSON, 0, "", "missing file"))
        return None
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as error:
        problems.append(Problem(DATASET_JSON, 0, "", f"not UTF-8 text ({error.reason} at byte {error.start})"))
        return None
    try:
        header = json.loads(text)
    except json.JSONDecodeError as error:
        problems.append(Problem(DATASET_JSON, error.lineno, "", f"malformed JSON: {error.msg} (column {error.colno})"))
        return None
    if not isinstance(header, dict):
        problems.append(Problem(DATASET_JSON, 1, "", f"expected a JSON object, found {type(header).__name__}"))
        return None
    start = len(problems)

    def bad(key: str, message: str) -> None:
        problems.append(Problem(DATASET_JSON, _json_line(text, key), key, message))

    if header.get("format") != FORMAT:
        bad("format", f"expected {FORMAT!r}, found {header.get('format')!r}" if "format" in header else "missing key")
    version = header.get("version")
    if "version" not in header:
        bad("version", "missing key")
    elif not (type(version) is int and version == VERSION):  # bool is an int: exclude it
        bad("version", f"unsupported version {version!r} (this reader reads version {VERSION})")
    if "name" not in header:
        bad("name", "missing key")
    elif not isinstance(header["name"], str):
        bad("name", f"expected a string, found {type(header['name']).__name__}")
    if "units" not in header:
        bad("units", "missing key")
    elif header["units"] != "m":
        bad("units", f"expected 'm' (metres), found {header['units']!r}")
    for key in ("description", "source"):
        if key in header and not isinstance(header[key], str):
            bad(key, f"expected a string, found {type(header[key]).__name__}")
    return header if len(problems) == start else None


def _read_goals(directory: Path, problems: list[Problem]) -> dict[str, GoalSet] | None:
    """Goal sets in file order; None when goals.csv cannot be used (already reported)."""
    table = _read_table(directory, GOALS_CSV, GOALS_COLUMNS, problems)
    if table is None:
        return None
    sets = _ids(table, GOALS_CSV, "goal_set", problems)
    goals = _ids(table, GOALS_CSV, "goal", problems)
    xyz = np.column_stack([_floats(table, GOALS_CSV, c, problems)[0] for c in "xyz"]) if len(table) else np.zeros((0, 3))
    members: dict[str, list[int]] = {}
    seen: dict[tuple[str, str], int] = {}
    for i, key in enumerate(zip(sets, goals)):
        line = int(table.lines[i])
        if key in seen:
            problems.append(Problem(GOALS_CSV, line, "goal", f"duplicate goal {key[1]!r} in goal set {key[0]!r} (first on line {seen[key]})"))
            continue
        seen[key] = line
        members.setdefault(key[0], []).append(i)
    return {
        name: GoalSet(name, tuple(goals[i] for i in rows), np.ascontiguousarray(xyz[rows]))
        for name, rows in members.items()
    }


def _group_samples(
    directory: Path,
    file: str,
    known: dict[str, int] | None,
    problems: list[Problem],
    *,
    gaze: bool,
) -> tuple[list[np.ndarray | None], list[np.ndarray | None]] | None:
    """Per-episode (times, positions) of hand.csv or gaze.csv, in the order of `known`.

    With ``known`` None (episodes.csv unusable) the rows are still checked, grouped by the ids
    they name, but no episode can be called unknown.
    """
    table = _read_table(directory, file, SAMPLES_COLUMNS, problems, required=not gaze)
    if table is None:
        return None
    ids = _ids(table, file, "episode", problems)
    t, t_ok = _floats(table, file, "t", problems)
    xyz = np.empty((len(table), 3))
    for k, c in enumerate("xyz"):
        xyz[:, k] = _floats(table, file, c, problems, allow_nan=gaze)[0]
    if gaze:  # one missing coordinate makes the whole sample invalid
        xyz[np.isnan(xyz).any(axis=1)] = np.nan

    if known is None:
        known = {}
        for e in ids:
            known.setdefault(e, len(known))
    codes = np.fromiter((known.get(e, -1) for e in ids), dtype=np.int64, count=len(ids))
    unknown: dict[str, list[int]] = {}
    for i in np.flatnonzero(codes < 0):
        if ids[i]:  # empty ids are already reported
            unknown.setdefault(ids[i], []).append(int(table.lines[i]))
    for name, lines in unknown.items():
        rows = f" ({len(lines)} rows, lines {lines[0]}-{lines[-1]})" if len(lines) > 1 else ""
        problems.append(Problem(file, lines[0], "episode", f"unknown episode {name!r}{rows}"))

    order = np.argsort(codes, kind="stable")  # groups episodes, keeps file order within one
    codes_sorted = codes[order]
    t_sorted = t[order]
    lines_sorted = table.lines[order]
    # Strictly increasing time inside each episode (only between rows whose times parsed).
    step_ok = t_ok[order][1:] & t_ok[order][:-1]
    same = (codes_sorted[1:] == codes_sorted[:-1]) & (codes_sorted[1:] >= 0) & step_ok
    for j in np.flatnonzero(same & ~(t_sorted[1:] > t_sorted[:-1])):
        problems.append(Problem(
            file, int(lines_sorted[j + 1]), "t",
            f"time {t_sorted[j + 1]!r} is not after the previous sample's {t_sorted[j]!r} (line "
            f"{int(lines_sorted[j])}) in episode {ids[order[j]]!r}",
        ))

    counts = np.bincount(codes_sorted[codes_sorted >= 0], minlength=len(known))
    starts = np.searchsorted(codes_sorted, np.arange(len(known)))
    times: list[np.ndarray | None] = []
    positions: list[np.ndarray | None] = []
    for code in range(len(known)):
        if counts[code] == 0:
            times.append(None)
            positions.append(None)
            continue
        rows = order[starts[code]: starts[code] + counts[code]]
        times.append(t[rows])
        positions.append(xyz[rows])
    return times, positions


@contextmanager
def _collector_paused():
    """Pause the cyclic garbage collector: parsing makes ~10^6 acyclic lists and tuples, and the
    collector's passes over them cost as much as the parsing itself."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def read_dataset(path: str | os.PathLike) -> Dataset:
    """Read and validate a v1 dataset directory; raise `DatasetError` listing every problem."""
    with _collector_paused():
        return _read_dataset(Path(path))


def _read_dataset(directory: Path) -> Dataset:
    if not directory.is_dir():
        raise DatasetError([Problem(str(directory), 0, "", "not a dataset directory")], directory)
    problems: list[Problem] = []
    header = _read_header(directory, problems)
    goal_sets = _read_goals(directory, problems)

    episodes_table = _read_table(directory, EPISODES_CSV, EPISODES_COLUMNS, problems)
    records: list[tuple[str, str, str, str, str, int]] = []
    known: dict[str, int] = {}
    if episodes_table is not None:
        cols = episodes_table.columns
        names = _ids(episodes_table, EPISODES_CSV, "episode", problems)
        for i, name in enumerate(names):
            line = int(episodes_table.lines[i])
            goal_set, goal, subject, split = (cols[c][i] for c in ("goal_set", "goal", "subject", "split"))
            if not goal_set:
                problems.append(Problem(EPISODES_CSV, line, "goal_set", "empty id"))
            elif goal_sets is None:
                pass  # goals.csv is unusable, and that is reported already
            elif goal_set not in goal_sets:
                problems.append(Problem(EPISODES_CSV, line, "goal_set", f"unknown goal set {goal_set!r}"))
            elif goal not in goal_sets[goal_set].ids:
                what = "empty id" if not goal else f"unknown goal {goal!r} in goal set {goal_set!r}"
                problems.append(Problem(EPISODES_CSV, line, "goal", what))
            if split not in SPLITS:
                problems.append(Problem(EPISODES_CSV, line, "split", f"bad split {split!r} (expected train, valid, test or empty)"))
            if name in known:
                first = records[known[name]][5]
                problems.append(Problem(EPISODES_CSV, line, "episode", f"duplicate episode {name!r} (first on line {first})"))
                continue
            if name:
                known[name] = len(records)
                records.append((name, goal_set, goal, subject, split, line))

    usable = known if episodes_table is not None else None
    hand = _group_samples(directory, HAND_CSV, usable, problems, gaze=False)
    gaze = _group_samples(directory, GAZE_CSV, usable, problems, gaze=True)
    if hand is not None and episodes_table is not None:
        for code, record in enumerate(records):
            if hand[0][code] is None:
                problems.append(Problem(EPISODES_CSV, record[5], "episode", f"episode {record[0]!r} has no hand samples in {HAND_CSV}"))

    if problems:
        raise DatasetError(problems, directory)
    assert header is not None and hand is not None and goal_sets is not None
    episodes = []
    for code, (name, goal_set, goal, subject, split, _line) in enumerate(records):
        episodes.append(Episode(
            episode=name, goal_set=goal_set, goal=goal, t=hand[0][code], hand=hand[1][code],
            subject=subject, split=split,
            gaze_t=None if gaze is None else gaze[0][code],
            gaze=None if gaze is None else gaze[1][code],
        ))
    return Dataset(
        name=header["name"],
        goal_sets=goal_sets,
        episodes=episodes,
        description=header.get("description", ""),
        source=header.get("source", ""),
        units=header["units"],
        extra={k: v for k, v in header.items() if k not in _RESERVED_KEYS},
    )


# --------------------------------------------------------------------------------------
# Writing


def _check_for_writing(dataset: Dataset) -> None:
    """Refuse to write what the reader would reject (problems refer to the files to be written)."""
    problems: list[Problem] = []

    def bad(file: str, column: str, message: str) -> None:
        problems.append(Problem(file, 0, column, message))

    if not isinstance(dataset.name, str) or not isinstance(dataset.description, str) or not isinstance(dataset.source, str):
        bad(DATASET_JSON, "name", "name, description and source must be strings")
    if dataset.units != "m":
        bad(DATASET_JSON, "units", f"expected 'm', found {dataset.units!r}")
    for key in dataset.extra:
        if key in _RESERVED_KEYS:
            bad(DATASET_JSON, key, "reserved key in Dataset.extra")
    for name, goal_set in dataset.goal_sets.items():
        positions = np.asarray(goal_set.positions)
        if name != goal_set.name:
            bad(GOALS_CSV, "goal_set", f"goal set stored under {name!r} is named {goal_set.name!r}")
        if positions.shape != (len(goal_set.ids), 3):
            bad(GOALS_CSV, "x", f"goal set {name!r}: positions shape {positions.shape}, expected ({len(goal_set.ids)}, 3)")
        elif not np.isfinite(positions).all():
            bad(GOALS_CSV, "x", f"goal set {name!r}: non-finite position")
        if len(set(goal_set.ids)) != len(goal_set.ids) or "" in goal_set.ids:
            bad(GOALS_CSV, "goal", f"goal set {name!r}: empty or duplicate goal ids")
    seen: set[str] = set()
    for e in dataset.episodes:
        if not e.episode or e.episode in seen:
            bad(EPISODES_CSV, "episode", f"empty or duplicate episode id {e.episode!r}")
        seen.add(e.episode)
        if e.goal_set not in dataset.goal_sets or e.goal not in dataset.goal_sets[e.goal_set].ids:
            bad(EPISODES_CSV, "goal", f"episode {e.episode!r}: unknown goal {e.goal_set!r}/{e.goal!r}")
        if e.split not in SPLITS:
            bad(EPISODES_CSV, "split", f"episode {e.episode!r}: bad split {e.split!r}")
        for file, t, xyz, nan_ok in ((HAND_CSV, e.t, e.hand, False), (GAZE_CSV, e.gaze_t, e.gaze, True)):
            if t is None and xyz is None and nan_ok:
                continue
            if t is None or xyz is None:
                bad(file, "t", f"episode {e.episode!r}: times and positions must both be given")
                continue
            t, xyz = np.asarray(t), np.asarray(xyz)
            if t.ndim != 1 or xyz.shape != (len(t), 3) or (len(t) == 0 and not nan_ok):
                bad(file, "t", f"episode {e.episode!r}: shapes {t.shape} and {xyz.shape}, expected (T,) and (T, 3), T > 0")
                continue
            if not np.isfinite(t).all() or not (np.diff(t) > 0).all():
                bad(file, "t", f"episode {e.episode!r}: times must be finite and strictly increasing")
            if np.isinf(xyz).any() or (not nan_ok and np.isnan(xyz).any()):
                bad(file, "x", f"episode {e.episode!r}: non-finite position")
    if problems:
        raise DatasetError(problems)


def _csv_bytes(header: tuple[str, ...], rows) -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue().encode("utf-8")


def _sample_rows(episode: str, t: np.ndarray, xyz: np.ndarray):
    """Rows of one episode; `tolist` gives Python floats, whose repr is the shortest round trip."""
    name = [episode]
    for time, (x, y, z) in zip(np.asarray(t, dtype=np.float64).tolist(), np.asarray(xyz, dtype=np.float64).tolist()):
        if x != x or y != y or z != z:  # NaN: an invalid (gaze) sample is written as empty cells
            yield name + [repr(time), "", "", ""]
        else:
            yield name + [repr(time), repr(x), repr(y), repr(z)]


def canonical_files(dataset: Dataset) -> dict[str, bytes]:
    """The exact bytes of every file `write_dataset` writes, by file name."""
    _check_for_writing(dataset)
    header: dict = {"format": FORMAT, "version": VERSION, "name": dataset.name, "units": dataset.units}
    if dataset.description:
        header["description"] = dataset.description
    if dataset.source:
        header["source"] = dataset.source
    header.update(dataset.extra)
    files = {DATASET_JSON: (json.dumps(header, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode("utf-8")}
    files[GOALS_CSV] = _csv_bytes(GOALS_COLUMNS, (
        [name, goal, *map(repr, position)]
        for name, goal_set in dataset.goal_sets.items()
        for goal, position in zip(goal_set.ids, np.asarray(goal_set.positions, dtype=np.float64).tolist())
    ))
    files[EPISODES_CSV] = _csv_bytes(EPISODES_COLUMNS, (
        [e.episode, e.goal_set, e.goal, e.subject, e.split] for e in dataset.episodes
    ))
    files[HAND_CSV] = _csv_bytes(SAMPLES_COLUMNS, (
        row for e in dataset.episodes for row in _sample_rows(e.episode, e.t, e.hand)
    ))
    if any(e.gaze_t is not None and len(e.gaze_t) for e in dataset.episodes):
        files[GAZE_CSV] = _csv_bytes(SAMPLES_COLUMNS, (
            row for e in dataset.episodes if e.gaze_t is not None
            for row in _sample_rows(e.episode, e.gaze_t, e.gaze)
        ))
    return files


def write_dataset(dataset: Dataset, path: str | os.PathLike) -> None:
    """Write `dataset` as a v1 directory (created if needed; a stale gaze.csv is removed).

    Floats are written with `repr`, so reading back gives bitwise-equal arrays. A gaze sample
    with any NaN coordinate is written as empty cells (and reads back as a row of NaN).
    """
    files = canonical_files(dataset)
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        partial = directory / (name + ".partial")
        partial.write_bytes(data)
        os.replace(partial, directory / name)  # a crash never leaves a half-written file
    if GAZE_CSV not in files and (directory / GAZE_CSV).exists():
        (directory / GAZE_CSV).unlink()


def dataset_hash(path_or_dataset: str | os.PathLike | Dataset) -> str:
    """SHA-256 (hex) of a dataset's canonical file bytes; a directory is read (and validated) first."""
    dataset = path_or_dataset if isinstance(path_or_dataset, Dataset) else read_dataset(path_or_dataset)
    digest = hashlib.sha256()
    for name, data in sorted(canonical_files(dataset).items()):
        digest.update(f"{name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()
