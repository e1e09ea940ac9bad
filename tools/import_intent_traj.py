"""``intentd import intent-traj PATH OUT``: the Intent_Traj Kinect card-making set as dataset v1.

Source: ``data/human_kinect.pkl`` of ``intelligent-control-lab/Intent_Traj_Prediction``
("Adaptable Human Intention and Trajectory Prediction for Human-Robot Collaboration",
arXiv:1909.05089): Kinect V2 right-wrist positions of a card-making task, 12 actions.

The file is a joblib pickle: a dict ``{"train"|"valid"|"test": {"traj": [(T, 3) float32], "speed",
"feature", "action": [int], "id": [str]}}`` whose arrays are joblib ``NumpyArrayWrapper`` records,
each followed in the stream by the array's raw bytes. Unpickling can run code, so it is read by
``load_kinect_pickle``: the pure-Python unpickler with ``find_class`` restricted to exactly the
three globals the file names (found with ``pickletools``: ``joblib.numpy_pickle.NumpyArrayWrapper``,
``numpy.ndarray``, ``numpy.dtype``). The wrapper and ``numpy.ndarray`` resolve to inert markers
(neither can be called), ``numpy.dtype`` to itself; any other global (``os.system``, ...),
persistent id or extension code is refused with ``UnsafePickleError``. The raw array bytes that
follow each wrapper are read here (joblib itself is not needed); object arrays, which joblib
stores as nested pickles, are refused.

Mapping to dataset v1:

* Goals: the six reach-to-take actions 0 take card, 1 take red sharpie, 3 take Baymax card,
  4 take scissors, 6 take glue stick, 9 take black sharpie (0-indexed upstream list). Items sit at
  fixed positions, so each goal's position is the mean endpoint (last sample) of actor A's
  *training* trajectories of that action. Only these actions become episodes; the others (draw,
  cut, glue, stick, write, bring back) have no reach goal.
* Splits: ``train`` and ``valid`` are actor A (subject "A"), ``test`` is actor B (subject "B"),
  as upstream.
* Units: the file is in centimetres, as the upstream README suggests, checked on the data: the
  right wrist's start-to-goal distances are 20.6-35.4 file units (metres would be 20-35 m reaches,
  millimetres 2-3.5 cm ones) and goal endpoints scatter by about 1 unit. Positions are scaled by
  0.01 to metres (``--units`` overrides), then ``--calibration`` is applied if given.
* Time: the file has no per-sample timestamps (ids carry only the episode's start in unix
  seconds). ``t = i / rate`` with the rate 20 Hz of the upstream README ("approximate frequency of
  20Hz"; ``--rate`` overrides). Checks on the data: consecutive episode starts are at least
  0.14 s per sample apart (so the rate is at least 7 Hz), and at 20 Hz the reaches last a median
  1.5 s with median peak wrist speed 0.5 m/s, ordinary for 20-35 cm reaches.
* Episode ids: the upstream id without its ``.p.detect3`` suffix (``<action>_<unix time>``).
"""
from __future__ import annotations

import argparse
import io
import math
import pickle
import sys
from pathlib import Path

import numpy as np

from intentd.protocol.calibration import AffineMap, CalibrationError, read_calibration
from intentd.protocol.dataset import Dataset, DatasetError, Episode, GoalSet, write_dataset

FILE_NAME = "human_kinect.pkl"
GOAL_SET = "card-making"
# reach-to-take action -> goal id
GOALS: dict[int, str] = {
    0: "card",
    1: "red_sharpie",
    3: "baymax_card",
    4: "scissors",
    6: "glue_stick",
    9: "black_sharpie",
}
SUBJECTS = {"train": "A", "valid": "A", "test": "B"}
UNIT_SCALE = {"cm": 0.01, "mm": 0.001, "m": 1.0}
DEFAULT_RATE_HZ = 20.0


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle asks for something the restricted reader does not admit."""


class _JoblibArrayRecord:
    """Inert stand-in for joblib's NumpyArrayWrapper: BUILD fills its __dict__ with the metadata."""


class _NdarrayMarker:
    """Stands for ``numpy.ndarray`` where the wrapper names it as the array's class; not callable."""


_NDARRAY = _NdarrayMarker()
_ALLOWED = {
    ("joblib.numpy_pickle", "NumpyArrayWrapper"): _JoblibArrayRecord,
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): np.dtype,
}
_MAX_PADDING = 64  # joblib aligns array data to at most 16 bytes


class _RestrictedUnpickler(pickle._Unpickler):
    """Pure-Python unpickler (the C one reads ahead and cannot hand over the raw array bytes)."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, file_size: int):
        super().__init__(file)
        self._file_size = file_size

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(f"refused global {module}.{name}: only numpy arrays are admitted") from None

    def persistent_load(self, pid):
        raise UnsafePickleError("refused persistent id")

    def _load_build_with_array(self):
        pickle._Unpickler.load_build(self)
        if isinstance(self.stack[-1], _JoblibArrayRecord):
            self.stack[-1] = self._read_array(self.stack[-1].__dict__)

    dispatch[pickle.BUILD[0]] = _load_build_with_array

    def _read_array(self, meta: dict) -> np.ndarray:
        """The array whose raw bytes follow a joblib wrapper (joblib's NumpyArrayWrapper.read_array)."""
        dtype, shape, order = meta.get("dtype"), meta.get("shape"), meta.get("order", "C")
        if meta.get("subclass") is not _NDARRAY:
            raise UnsafePickleError(f"array class must be numpy.ndarray, found {meta.get('subclass')!r}")
        if not isinstance(dtype, np.dtype) or dtype.hasobject:
            raise UnsafePickleError(f"only plain numeric arrays are admitted, found dtype {dtype!r}")
        if not (isinstance(shape, tuple) and all(isinstance(n, int) and n >= 0 for n in shape)):
            raise pickle.UnpicklingError(f"bad array shape {shape!r}")
        if order not in ("C", "F"):
            raise pickle.UnpicklingError(f"bad array order {order!r}")
        if meta.get("numpy_array_alignment_bytes") is not None:  # joblib >= 1.2 pads to alignment
            padding = self.read(1)
            if len(padding) != 1 or padding[0] > _MAX_PADDING:
                raise pickle.UnpicklingError("bad array alignment padding")
            self.read(padding[0])
        size = math.prod(shape) * dtype.itemsize  # exact integers: a crafted shape cannot overflow
        if size > self._file_size:
            raise pickle.UnpicklingError(f"array of {size} bytes is larger than the file")
        data = self.read(size)
        if len(data) != size:
            raise pickle.UnpicklingError(f"file ends inside an array of {size} bytes")
        array = np.frombuffer(data, dtype=dtype).copy()
        array = array.reshape(shape[::-1]).T if order == "F" else array.reshape(shape)
        return array.astype(dtype.newbyteorder("="), copy=False)


def load_kinect_pickle(source) -> object:
    """Unpickle a joblib/pickle file of plain containers and numeric arrays without running its code.

    ``source`` is a path or bytes. Raises ``UnsafePickleError`` for anything beyond that, and
    ``pickle.UnpicklingError`` for a damaged file.
    """
    data = source if isinstance(source, (bytes, bytearray)) else Path(source).read_bytes()
    handle = io.BytesIO(data)
    try:
        result = _RestrictedUnpickler(handle, len(data)).load()
    except pickle.UnpicklingError:
        raise
    except (EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError, MemoryError, OverflowError) as error:
        raise pickle.UnpicklingError(f"damaged or unsupported pickle: {type(error).__name__}: {error}") from None
    if handle.read(1):
        raise pickle.UnpicklingError("trailing bytes after the pickle's end")
    return result


def _split_records(data, split: str) -> list[tuple[str, int, np.ndarray]]:
    """(id, action, trajectory) of one split, checked."""
    if not isinstance(data, dict) or not isinstance(data.get(split), dict):
        raise ValueError(f"expected a dict with key {split!r} holding a dict")
    part = data[split]
    for key in ("traj", "action", "id"):
        if not isinstance(part.get(key), list):
            raise ValueError(f"{split}: key {key!r} must be a list")
    n = len(part["traj"])
    if len(part["action"]) != n or len(part["id"]) != n:
        raise ValueError(f"{split}: traj, action and id lists differ in length")
    records = []
    for i, (traj, action, name) in enumerate(zip(part["traj"], part["action"], part["id"])):
        where = f"{split}[{i}]"
        if not isinstance(traj, np.ndarray) or traj.ndim != 2 or traj.shape[1] != 3 or len(traj) < 2:
            raise ValueError(f"{where}: traj must be a (T >= 2, 3) array, found {getattr(traj, 'shape', type(traj))}")
        if not np.isfinite(traj).all():
            raise ValueError(f"{where}: traj has non-finite values")
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"{where}: action must be an integer, found {action!r}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{where}: id must be a non-empty string, found {name!r}")
        records.append((name.removesuffix(".p.detect3"), int(action), traj.astype(np.float64)))
    return records


def build_dataset(
    data,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    units: str = "cm",
    calibration: AffineMap | None = None,
) -> Dataset:
    """Dataset v1 from the unpickled dict (see the module docstring for every choice)."""
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate must be positive, got {rate_hz!r}")
    scale = UNIT_SCALE[units]
    records = {split: _split_records(data, split) for split in SUBJECTS}

    def to_metres(traj: np.ndarray) -> np.ndarray:
        positions = traj * scale
        return calibration.apply(positions) if calibration is not None else positions

    goal_positions = []
    for action in GOALS:
        ends = [to_metres(traj)[-1] for _, a, traj in records["train"] if a == action]
        if not ends:
            raise ValueError(f"train split has no trajectory of action {action} ({GOALS[action]}): no goal position")
        goal_positions.append(np.mean(ends, axis=0))
    goal_set = GoalSet(GOAL_SET, tuple(GOALS.values()), np.array(goal_positions))

    episodes, seen = [], set()
    for split, items in records.items():
        for name, action, traj in items:
            if action not in GOALS:
                continue
            if name in seen:
                raise ValueError(f"{split}: duplicate episode id {name!r}")
            seen.add(name)
            episodes.append(Episode(
                episode=name, goal_set=GOAL_SET, goal=GOALS[action],
                t=np.arange(len(traj)) / rate_hz, hand=to_metres(traj),
                subject=SUBJECTS[split], split=split,
            ))
    extra = {
        "rate_hz": rate_hz,
        "source_units": units,
        "goal_actions": {goal: action for action, goal in GOALS.items()},
    }
    if calibration is not None:
        extra["calibration"] = {"A": calibration.A.tolist(), "b": calibration.b.tolist()}
    return Dataset(
        name="intent-traj-kinect",
        goal_sets={GOAL_SET: goal_set},
        episodes=episodes,
        description=(
            "Kinect V2 right-wrist reaches of a card-making task, six reach-to-take goals at fixed item "
            "positions (mean training endpoints); actor A train/valid, actor B test. No timestamps in the "
            f"source: t = sample index / {rate_hz:g} Hz. No gaze."
        ),
        source="intelligent-control-lab/Intent_Traj_Prediction data/human_kinect.pkl (arXiv:1909.05089)",
        extra=extra,
    )


def reach_sanity(dataset: Dataset) -> float:
    """Median start-to-goal distance (m): a unit check, 0.05-1.5 m for human reaches."""
    goals = dataset.goal_sets[GOAL_SET]
    return float(np.median([np.linalg.norm(e.hand[0] - goals.positions[goals.index(e.goal)]) for e in dataset.episodes]))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="PATH", help=f"{FILE_NAME}, or the folder holding it")
    parser.add_argument("out", metavar="OUT", help="dataset v1 directory to write")
    parser.add_argument("--calibration", metavar="T.json", help="affine map (intentd calibrate) applied to positions in metres")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"sample rate for t = index / rate (default {DEFAULT_RATE_HZ:g}, the upstream README's)")
    parser.add_argument("--units", choices=sorted(UNIT_SCALE), default="cm", help="units of the file (default cm)")


def run(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if path.is_dir():
        path = path / FILE_NAME
    try:
        calibration = read_calibration(args.calibration) if args.calibration else None
        data = load_kinect_pickle(path)
        dataset = build_dataset(data, rate_hz=args.rate, units=args.units, calibration=calibration)
        write_dataset(dataset, args.out)
    except OSError as error:
        print(f"intentd import intent-traj: {error.filename or path}: {error.strerror or error}", file=sys.stderr)
        return 2
    except (pickle.UnpicklingError, CalibrationError, DatasetError, ValueError) as error:
        print(f"intentd import intent-traj: {path}: {error}", file=sys.stderr)
        return 2
    counts = {split: sum(e.split == split for e in dataset.episodes) for split in SUBJECTS}
    reach = reach_sanity(dataset)
    if not 0.05 <= reach <= 1.5:
        print(f"intentd import intent-traj: warning: median reach {reach:.3f} m is implausible; check --units",
              file=sys.stderr)
    print(f"wrote {args.out}: {len(dataset.episodes)} episodes ({', '.join(f'{k} {v}' for k, v in counts.items())}), "
          f"{len(GOALS)} goals, median reach {reach:.3f} m")
    return 0
