"""``intentd import jov PATH OUT [--mode cube]``: the JoV 2024 VR recordings as dataset v1.

Source: ``ischtz/jov2023-vr-objects`` ``data/`` (Schuetz, Baltaretu & Fiehler, "Where was this
thing again?", J. Vision 24(7):10, 2024; MIT licence): memory-guided placing and pointing in two
VR scenes (kitchen K01, office O02) with head, controllers and 3D eye gaze at 90 Hz.

Layout read (``PATH`` is the repository folder or its ``data/``)::

    data/<scene>_<mode>/<participant>/<session>/trial_results.csv
    data/<scene>_<mode>/<participant>/<session>/trackers/VR_move_T###.csv, Eye_gaze_T###.csv

Mapping to dataset v1 (units are metres, the world frame of the recordings, y up):

* Goal sets: one per scene, named by the scene code, holding the scene's 10 target locations
  (``target`` id, ``target_pos_x/y/z``) gathered from every session of the mode; a target listed
  at two different positions is an error.
* Episodes: one per trial, from ``t_response_start`` to the last sample with ``grab`` true in the
  response (``t_response_start <= time <= t_response_end``) of the VR_move file: the moment the
  cube (or object) is let go at its remembered place. A trial without a grab sample in its
  response is skipped (reported). Times are the files' clock minus ``t_response_start``, rounded
  to 1 us (the source clock ticks in 10 us).
* Hand: the right controller position ``right_pos_x/y/z``. Gaze: the 3D gaze hit point
  ``gaze_x/y/z`` over the same window; -99999 (no hit, lost tracking) becomes a NaN row.
  The eye-tracker's ``ori``/``dir`` columns are in a head-local frame and are not imported.
* Subject: the participant number. Only sessions that have a ``trackers/`` folder produce
  episodes; the others are counted on stderr (the public subset ships trial tables only for them).
* Splits (``--test-subjects``): ``auto`` (default) puts, per scene, the participant with the
  highest number among those with episodes into ``test`` and the others into ``train`` (a scene
  with a single participant is all ``train``): a cross-participant test. A comma-separated list
  names the test participants explicitly; ``none`` leaves every split empty, for
  leave-one-subject-out evaluation by the subject field.
* ``--calibration T.json`` maps hand, gaze and goal positions alike.
* Samples whose time does not exceed the previous one are dropped (counted on stderr).
"""
from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from intentd.protocol.calibration import AffineMap, CalibrationError, read_calibration
from intentd.protocol.dataset import Dataset, DatasetError, Episode, GoalSet, write_dataset

# folder suffix -> response_mode value in trial_results.csv
MODES = {"cube": "cube", "object": "object", "fixed": "stick", "laser": "laser"}
INVALID_GAZE = -99999.0
NOMINAL_RATE_HZ = 90.0
TRIAL_COLUMNS = (
    "ppid", "session_num", "trial_num", "scene", "target", "response_mode",
    "target_pos_x", "target_pos_y", "target_pos_z", "t_response_start", "t_response_end",
    "VR_move_location_0", "Eye_gaze_location_0",
)
POSITION_TOLERANCE_M = 1e-6
TIME_DECIMALS = 6


class JovFormatError(ValueError):
    """A source file that does not read as documented; the message names file, line and column."""


@dataclass
class ImportReport:
    """What was read and what was left out, and why."""

    sessions: int = 0
    sessions_not_selected: int = 0  # left out by the participants filter
    sessions_without_trackers: list[str] = field(default_factory=list)
    trials: int = 0
    skipped_trials: Counter = field(default_factory=Counter)  # reason -> count
    dropped_samples: int = 0  # rows whose time did not increase

    def lines(self) -> list[str]:
        out = [f"{self.sessions} session(s) of the mode found"]
        if self.sessions_not_selected:
            out.append(f"left out {self.sessions_not_selected} session(s) of participants not selected")
        if self.sessions_without_trackers:
            out.append(
                f"skipped {len(self.sessions_without_trackers)} of {self.sessions} session(s): no trackers/ folder "
                "(per-frame recordings absent; trial table only)"
            )
        for reason, count in sorted(self.skipped_trials.items()):
            out.append(f"skipped {count} of {self.trials} trial(s): {reason}")
        if self.dropped_samples:
            out.append(f"dropped {self.dropped_samples} sample(s) whose time did not increase")
        return out


def data_root(path: str | Path) -> Path:
    path = Path(path)
    return path / "data" if (path / "data").is_dir() else path


def find_sessions(root: Path, mode: str) -> list[Path]:
    """Session folders of one response mode, ordered by scene, participant number and session."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; one of {', '.join(MODES)}")
    sessions = [p.parent for p in root.glob(f"*_{mode}/*/*/trial_results.csv")]

    def key(session: Path):
        participant = session.parent.name
        return (session.parent.parent.name, int(participant) if participant.isdigit() else 1 << 30, participant, session.name)

    return sorted(sessions, key=key)


def _float(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise JovFormatError(f"{where}: not a number: {text!r}") from None
    return value


def read_trials(path: Path) -> list[dict]:
    """Rows of a trial_results.csv with the columns used here, numbers parsed."""
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in TRIAL_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise JovFormatError(f"{path}: line 1: missing column(s) {', '.join(missing)}")
        trials = []
        for row in reader:
            line = reader.line_num
            if None in row or any(v is None for v in row.values()):
                raise JovFormatError(f"{path}: line {line}: field count differs from the header")
            trial = {c: row[c] for c in TRIAL_COLUMNS}
            for column in ("target_pos_x", "target_pos_y", "target_pos_z", "t_response_start", "t_response_end"):
                trial[column] = _float(row[column], f"{path}: line {line} column {column}")
                if not np.isfinite(trial[column]):
                    raise JovFormatError(f"{path}: line {line} column {column}: not finite")
            if not row["trial_num"].isdigit():
                raise JovFormatError(f"{path}: line {line} column trial_num: not a trial number: {row['trial_num']!r}")
            trial["line"] = line
            trials.append(trial)
    return trials


def read_tracker(path: Path, columns: tuple[str, ...], flags: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Numeric ``columns`` (float arrays) and boolean ``flags`` (True/False) of a tracker CSV."""
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        header = next(reader, None) or []
        missing = [c for c in columns + flags if c not in header]
        if missing:
            raise JovFormatError(f"{path}: line 1: missing column(s) {', '.join(missing)}")
        where = [header.index(c) for c in columns]
        flag_where = [header.index(c) for c in flags]
        values, flag_values = [], []
        for row in reader:
            if not row:
                continue
            if len(row) != len(header):
                raise JovFormatError(f"{path}: line {reader.line_num}: {len(row)} fields, header has {len(header)}")
            try:
                values.append([float(row[i]) for i in where])
            except ValueError:
                bad = next(c for c, i in zip(columns, where) if not _is_float(row[i]))
                raise JovFormatError(f"{path}: line {reader.line_num} column {bad}: not a number: {row[header.index(bad)]!r}") from None
            flag_row = []
            for c, i in zip(flags, flag_where):
                if row[i] not in ("True", "False"):
                    raise JovFormatError(f"{path}: line {reader.line_num} column {c}: expected True or False, found {row[i]!r}")
                flag_row.append(row[i] == "True")
            flag_values.append(flag_row)
    numbers = np.array(values, dtype=float).reshape(-1, len(columns))
    out = {c: numbers[:, k] for k, c in enumerate(columns)}
    if flags:
        booleans = np.array(flag_values, dtype=bool).reshape(-1, len(flags))
        out.update({c: booleans[:, k] for k, c in enumerate(flags)})
    return out


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _increasing(t: np.ndarray) -> np.ndarray:
    """Mask keeping the samples whose time exceeds every earlier kept one."""
    return np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]]) if len(t) else np.zeros(0, bool)


def _relative(t: np.ndarray, start: float) -> np.ndarray:
    """Seconds since ``start``, rounded to 1 us: the source clock has 10 us steps, so the rounding
    removes only the binary noise of the subtraction and keeps every step (strictly increasing)."""
    return np.round(t - start, TIME_DECIMALS)


def goal_sets_of(sessions: list[Path]) -> dict[str, GoalSet]:
    """Each scene's targets and positions from the sessions' trial tables (checked consistent)."""
    positions: dict[str, dict[str, np.ndarray]] = {}
    for session in sessions:
        path = session / "trial_results.csv"
        for trial in read_trials(path):
            scene, target = trial["scene"], trial["target"]
            position = np.array([trial["target_pos_x"], trial["target_pos_y"], trial["target_pos_z"]])
            known = positions.setdefault(scene, {}).setdefault(target, position)
            if np.abs(known - position).max() > POSITION_TOLERANCE_M:
                raise JovFormatError(
                    f"{path}: line {trial['line']}: target {target} at {position.tolist()}, elsewhere at {known.tolist()}"
                )
    return {
        scene: GoalSet(scene, tuple(sorted(targets)), np.array([targets[t] for t in sorted(targets)]))
        for scene, targets in sorted(positions.items())
    }


def _episode(session: Path, trial: dict, mode: str, report: ImportReport) -> Episode | None:
    trackers = session / "trackers"
    move_path = trackers / Path(trial["VR_move_location_0"]).name
    gaze_path = trackers / Path(trial["Eye_gaze_location_0"]).name
    if not move_path.is_file() or not gaze_path.is_file():
        report.skipped_trials["tracker file missing"] += 1
        return None
    move = read_tracker(move_path, ("time", "right_pos_x", "right_pos_y", "right_pos_z"), ("grab",))
    gaze = read_tracker(gaze_path, ("time", "gaze_x", "gaze_y", "gaze_z"))
    start, response_end = trial["t_response_start"], trial["t_response_end"]
    grabbing = move["grab"] & (move["time"] >= start) & (move["time"] <= response_end)
    if not grabbing.any():
        report.skipped_trials["no grab sample in the response"] += 1
        return None
    end = move["time"][grabbing].max()
    keep = (move["time"] >= start) & (move["time"] <= end)
    t = move["time"][keep]
    hand = np.column_stack([move["right_pos_x"], move["right_pos_y"], move["right_pos_z"]])[keep]
    increasing = _increasing(t)
    report.dropped_samples += int((~increasing).sum())
    t, hand = t[increasing], hand[increasing]
    if len(t) < 2 or not np.isfinite(hand).all():
        report.skipped_trials["fewer than 2 finite hand samples in the response"] += 1
        return None
    keep = (gaze["time"] >= start) & (gaze["time"] <= end)
    gaze_t = gaze["time"][keep]
    points = np.column_stack([gaze["gaze_x"], gaze["gaze_y"], gaze["gaze_z"]])[keep]
    points[np.any(points == INVALID_GAZE, axis=1) | ~np.isfinite(points).all(axis=1)] = np.nan
    increasing = _increasing(gaze_t)
    report.dropped_samples += int((~increasing).sum())
    gaze_t, points = gaze_t[increasing], points[increasing]
    scene, participant = trial["scene"], trial["ppid"]
    return Episode(
        episode=f"{scene}-{mode}-{participant}-{session.name}-T{int(trial['trial_num']):03d}",
        goal_set=scene, goal=trial["target"], t=_relative(t, start), hand=hand, subject=participant,
        gaze_t=_relative(gaze_t, start) if len(gaze_t) else None, gaze=points if len(gaze_t) else None,
    )


def _assign_splits(episodes: list[Episode], test_subjects: str) -> str:
    """Set each episode's split by the rule; returns the rule in words (for dataset.json)."""
    if test_subjects == "none":
        return "none: splits empty; evaluate leave-one-subject-out by the subject field"
    if test_subjects == "auto":
        test = set()
        for scene in sorted({e.goal_set for e in episodes}):
            subjects = sorted({e.subject for e in episodes if e.goal_set == scene}, key=lambda s: (len(s), s))
            if len(subjects) > 1:
                test.add((scene, subjects[-1]))
        for e in episodes:
            e.split = "test" if (e.goal_set, e.subject) in test else "train"
        return "auto: per scene, the highest-numbered participant is test, the others train"
    names = {s.strip() for s in test_subjects.split(",") if s.strip()}
    for e in episodes:
        e.split = "test" if e.subject in names else "train"
    return f"test participants {','.join(sorted(names))}, others train"


def build_dataset(
    path: str | Path,
    *,
    mode: str = "cube",
    participants: set[str] | None = None,
    test_subjects: str = "auto",
    calibration: AffineMap | None = None,
) -> tuple[Dataset, ImportReport]:
    """Dataset v1 from the recordings under ``path`` (see the module docstring), and a report."""
    root = data_root(path)
    sessions = find_sessions(root, mode)
    if not sessions:
        raise JovFormatError(f"{root}: no */*_{mode}/*/*/trial_results.csv found")
    report = ImportReport(sessions=len(sessions))
    goal_sets = goal_sets_of(sessions)
    episodes: list[Episode] = []
    for session in sessions:
        if participants is not None and session.parent.name not in participants:
            report.sessions_not_selected += 1
            continue
        if not (session / "trackers").is_dir():
            report.sessions_without_trackers.append(str(session.relative_to(root)))
            continue
        for trial in read_trials(session / "trial_results.csv"):
            report.trials += 1
            if trial["response_mode"] != MODES[mode]:
                report.skipped_trials[f"response_mode is not {MODES[mode]!r}"] += 1
                continue
            episode = _episode(session, trial, mode, report)
            if episode is not None:
                episodes.append(episode)
    if not episodes:
        raise JovFormatError(f"{root}: no episode: " + "; ".join(report.lines()))
    used = {e.goal_set for e in episodes}
    goal_sets = {name: g for name, g in goal_sets.items() if name in used}
    if calibration is not None:
        goal_sets = {n: GoalSet(n, g.ids, calibration.apply(g.positions)) for n, g in goal_sets.items()}
        for e in episodes:
            e.hand = calibration.apply(e.hand)
            if e.gaze is not None:
                e.gaze = calibration.apply(e.gaze)
    rule = _assign_splits(episodes, test_subjects)
    extra = {"mode": mode, "nominal_rate_hz": NOMINAL_RATE_HZ, "split_rule": rule}
    if calibration is not None:
        extra["calibration"] = {"A": calibration.A.tolist(), "b": calibration.b.tolist()}
    dataset = Dataset(
        name=f"jov2023-vr-{mode}",
        goal_sets=goal_sets,
        episodes=episodes,
        description=(
            f"VR memory-guided {mode} responses: right controller as hand, 3D gaze hit points as gaze, from "
            "t_response_start to the last grab sample; 10 targets per scene; subject = participant."
        ),
        source="ischtz/jov2023-vr-objects data/ (Schuetz, Baltaretu & Fiehler 2024, J. Vision 24(7):10; MIT)",
        extra=extra,
    )
    return dataset, report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="PATH", help="the recordings: the repository folder or its data/ folder")
    parser.add_argument("out", metavar="OUT", help="dataset v1 directory to write")
    parser.add_argument("--mode", choices=sorted(MODES), default="cube", help="response mode folders to read (default cube)")
    parser.add_argument("--participants", metavar="LIST", help="comma-separated participant numbers to import (default all)")
    parser.add_argument("--test-subjects", default="auto", metavar="auto|none|LIST",
                        help="split rule: auto (per scene the highest-numbered participant is test), none, "
                             "or comma-separated test participants")
    parser.add_argument("--calibration", metavar="T.json", help="affine map (intentd calibrate) applied to all positions")


def run(args: argparse.Namespace) -> int:
    participants = None
    if args.participants:
        participants = {p.strip() for p in args.participants.split(",") if p.strip()}
    try:
        calibration = read_calibration(args.calibration) if args.calibration else None
        dataset, report = build_dataset(
            args.path, mode=args.mode, participants=participants, test_subjects=args.test_subjects, calibration=calibration
        )
        write_dataset(dataset, args.out)
    except OSError as error:
        print(f"intentd import jov: {error.filename or args.path}: {error.strerror or error}", file=sys.stderr)
        return 2
    except (JovFormatError, CalibrationError, DatasetError, ValueError) as error:
        print(f"intentd import jov: {error}", file=sys.stderr)
        return 2
    for line in report.lines():
        print(f"intentd import jov: {line}", file=sys.stderr)
    splits = Counter(e.split or "(none)" for e in dataset.episodes)
    print(f"wrote {args.out}: {len(dataset.episodes)} episodes ({', '.join(f'{k} {v}' for k, v in sorted(splits.items()))}), "
          f"{len({e.subject for e in dataset.episodes})} participants, goal sets {', '.join(dataset.goal_sets)}")
    return 0
