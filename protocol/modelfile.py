"""Model file v1: one JSON document per learnt goal model (generic part).

Header, common to every kind::

    {"format": "intentd-model", "version": 1, "kind": "inverse-lqr" | "grid" | "medirl" | "pooled", ...}

Kind ``inverse-lqr`` (the continuous model of docs "Inverse LQR goal prediction"; Gaurav eq. 1-3,
13-15) stores, beside the header:

| field       | content                                                                        |
|-------------|--------------------------------------------------------------------------------|
| `dt`        | sample period in seconds, a number > 0                                         |
| `A`         | 10x10 dynamics, x = [p, v, a, 1] (Gaurav eq. 13-14)                            |
| `B`         | 10x3 control matrix, u = the next velocity                                     |
| `M`         | 13x13 running cost of w = [u; z] (u the action, z = x - x_g; Gaurav eq. 2)     |
| `Mf`        | 10x10 final cost of z_T (Gaurav eq. 3)                                         |
| `horizon`   | object: how the unknown total length is handled (the model's own code reads it) |
| `prior`     | object: goal prior settings (Gaurav eq. 17, Mitra eq. 1)                       |
| `smoothing` | object: hand-position smoothing before differencing                            |
| `training`  | object: objective, dataset name and hash, steps, final losses, seed            |
| `evidence`  | object (optional): evidence temperature, the horizon tail, `goal_spread` and `spread_hedge` (optional: `weight`, `spreads` in metres), and `cues` (optional: the kinematic cues' weights `model_weight`, `model_weight_travelled`, `features`, `coef`, `daemon/model/cues.py`) |
| `forecast_spread` | object (optional): the forecast covariance's calibration (`daemon/model/spread.py`) |
| `forecast_path` | object (optional): `kind`, the forecast's mean path, `closed_loop` (when absent) or `minimum_jerk` (`daemon/model/paths.py`) |

Kind ``pooled`` (a base model stacked with the learnt reach shape, ``daemon/model/pooled.py``)
stores `base` (a whole model of kind inverse-lqr, grid or medirl, header included, validated as
such), `reach_shape` (the moments, `daemon/model/reach_shape_model.py`), `pool` (`knots`,
`log_weights`, `components`) and `training`.

Reading validates what makes the soft policy a distribution (docs, "Costs and the soft policy"):
M and Mf symmetric to 1e-9 relative, M positive semi-definite with its action block
M[:3, :3] positive definite (so every Huu = Muu + B^T P B is invertible), Mf positive
semi-definite; definiteness is judged by `numpy.linalg.eigvalsh` with a tolerance of 1e-9
relative to the largest eigenvalue magnitude. The sections are checked to be objects only: their
contents belong to the model's own code. Other kinds get the header checked and the rest
returned as parsed JSON for their own code to validate.

Writing gives diff-friendly text: keys in a fixed order (header, then the kind's documented
fields, then any others sorted; nested objects sorted), two-space indentation, one matrix row per
line, floats as `repr` (the shortest text that reads back to the same double). Only JSON is ever
parsed; nothing in a model file is executed.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "intentd-model"
VERSION = 1
KINDS = ("inverse-lqr", "grid", "medirl", "pooled")
#: The kinds a pooled model's ``base`` may be (a pool is not nested in a pool).
POOL_BASE_KINDS = ("inverse-lqr", "grid", "medirl")

STATE_DIM = 10  # x = [p, v, a, 1]
ACTION_DIM = 3  # u = next velocity
INVERSE_LQR_MATRICES = {
    "A": (STATE_DIM, STATE_DIM),
    "B": (STATE_DIM, ACTION_DIM),
    "M": (ACTION_DIM + STATE_DIM, ACTION_DIM + STATE_DIM),
    "Mf": (STATE_DIM, STATE_DIM),
}
INVERSE_LQR_SECTIONS = ("horizon", "prior", "smoothing", "training")
INVERSE_LQR_FIELDS = ("dt", *INVERSE_LQR_MATRICES, *INVERSE_LQR_SECTIONS)
HEADER_FIELDS = ("format", "version", "kind")

SYMMETRY_RTOL = 1e-9
EIGEN_RTOL = 1e-9


class ModelFileError(ValueError):
    """A model file (or model dict) that is not a valid v1 model; the message names the field."""

    def __init__(self, field: str, reason: str, path: str | os.PathLike | None = None):
        self.field = field
        self.reason = reason
        self.path = None if path is None else str(path)
        text = f"{field}: {reason}" if field else reason
        super().__init__(f"{self.path}: {text}" if self.path else text)


# --------------------------------------------------------------------------------------
# Validation


def _matrix(name: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    """A float64 (rows, cols) array from nested lists of JSON numbers (or an array), or an error."""
    rows, cols = shape
    want = f"a {rows}x{cols} matrix"
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise ModelFileError(name, f"expected {want} of numbers, found an array of dtype {value.dtype}")
        array = np.array(value, dtype=np.float64)
        if array.shape != shape:
            raise ModelFileError(name, f"expected {want}, found shape {array.shape}")
    else:
        if not isinstance(value, list):
            raise ModelFileError(name, f"expected {want} (a list of {rows} rows), found {type(value).__name__}")
        if len(value) != rows:
            raise ModelFileError(name, f"expected {want}, found {len(value)} rows")
        for i, row in enumerate(value):
            if not isinstance(row, list):
                raise ModelFileError(name, f"expected {want}, row {i} is {type(row).__name__}, not a list")
            if len(row) != cols:
                raise ModelFileError(name, f"expected {want}, row {i} has {len(row)} entries")
            for j, entry in enumerate(row):
                if type(entry) not in (int, float):  # bool is an int subclass: excluded on purpose
                    raise ModelFileError(name, f"entry [{i}][{j}] is not a number ({entry!r})")
        array = np.array(value, dtype=np.float64)
    bad = ~np.isfinite(array)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ModelFileError(name, f"non-finite entries ({int(bad.sum())} of {array.size}, first [{i}][{j}] = {array[i, j]})")
    return array


def _symmetric(name: str, array: np.ndarray) -> None:
    scale = float(np.max(np.abs(array)))
    asymmetry = float(np.max(np.abs(array - array.T)))
    if asymmetry > SYMMETRY_RTOL * scale:
        i, j = np.unravel_index(np.argmax(np.abs(array - array.T)), array.shape)
        raise ModelFileError(name, f"not symmetric (|{name}[{i}][{j}] - {name}[{j}][{i}]| = {asymmetry:.1e}, "
                                   f"{asymmetry / scale:.1e} relative, tolerance {SYMMETRY_RTOL:.0e})")


def _smallest_eigenvalue(array: np.ndarray) -> tuple[float, float]:
    """Smallest eigenvalue of the symmetric part and the tolerance below which it counts as <= 0."""
    eigenvalues = np.linalg.eigvalsh(0.5 * (array + array.T))
    return float(eigenvalues[0]), EIGEN_RTOL * float(np.max(np.abs(eigenvalues)))


def validate_inverse_lqr(model: dict) -> dict:
    """The inverse-lqr fields of `model`, checked, with matrices as float64 arrays (a new dict)."""
    out = dict(model)
    for name in INVERSE_LQR_FIELDS:
        if name not in model:
            raise ModelFileError(name, "missing field")
    dt = model["dt"]
    if isinstance(dt, np.generic):
        dt = dt.item()
    if type(dt) not in (int, float) or not math.isfinite(dt) or dt <= 0:
        raise ModelFileError("dt", f"expected a finite number of seconds > 0, found {dt!r}")
    out["dt"] = float(dt)
    for name, shape in INVERSE_LQR_MATRICES.items():
        out[name] = _matrix(name, model[name], shape)
    M, Mf = out["M"], out["Mf"]
    _symmetric("M", M)
    _symmetric("Mf", Mf)
    # Well-posedness of the soft Riccati recursion: M PSD with Muu PD, Mf PSD.
    smallest, tol = _smallest_eigenvalue(M)
    if smallest < -tol:
        raise ModelFileError("M", f"not positive semi-definite (smallest eigenvalue {smallest:.1e})")
    m = ACTION_DIM
    smallest_uu = float(np.linalg.eigvalsh(0.5 * (M[:m, :m] + M[:m, :m].T))[0])
    if smallest_uu <= tol:
        raise ModelFileError("M", f"action block M[:3, :3] not positive definite (smallest eigenvalue {smallest_uu:.1e}): "
                                  "the policy covariance (2 Huu)^-1 would not exist")
    smallest, tol = _smallest_eigenvalue(Mf)
    if smallest < -tol:
        raise ModelFileError("Mf", f"not positive semi-definite (smallest eigenvalue {smallest:.1e})")
    for name in INVERSE_LQR_SECTIONS:
        if not isinstance(model[name], dict):
            raise ModelFileError(name, f"expected an object, found {type(model[name]).__name__}")
    return out


def validate_model(model: Any) -> dict:
    """Check a parsed model: header for every kind, and every field for inverse-lqr.

    Returns a new dict; for inverse-lqr the matrices are float64 numpy arrays and `dt` a float.
    """
    if not isinstance(model, dict):
        raise ModelFileError("", f"expected a JSON object, found {type(model).__name__}")
    if "format" not in model:
        raise ModelFileError("format", f"missing field (expected {FORMAT!r})")
    if model["format"] != FORMAT:
        raise ModelFileError("format", f"expected {FORMAT!r}, found {model['format']!r}")
    version = model.get("version")
    if "version" not in model:
        raise ModelFileError("version", "missing field")
    if not (type(version) is int and version == VERSION):
        raise ModelFileError("version", f"unsupported version {version!r} (this reader reads version {VERSION})")
    kind = model.get("kind")
    if kind not in KINDS:
        found = "missing field" if "kind" not in model else f"unknown model kind {kind!r}"
        raise ModelFileError("kind", f"{found} (expected one of {', '.join(KINDS)})")
    if kind == "inverse-lqr":
        return validate_inverse_lqr(model)
    if kind == "pooled":
        return validate_pooled(model)
    return dict(model)


def validate_pooled(model: dict) -> dict:
    """A pooled model's sections checked to be objects, and its ``base`` validated as a model of
    its own (one of :data:`POOL_BASE_KINDS`); the reach shape's and the pool's fields belong to
    their own code (``daemon/model/reach_shape_model.py``, ``daemon/model/pooled.py``)."""
    out = dict(model)
    for name in ("base", "reach_shape", "pool"):
        if name not in model:
            raise ModelFileError(name, "missing field")
        if not isinstance(model[name], dict):
            raise ModelFileError(name, f"expected an object, found {type(model[name]).__name__}")
    if model["base"].get("kind") not in POOL_BASE_KINDS:
        raise ModelFileError("base.kind", f"expected one of {', '.join(POOL_BASE_KINDS)}, found {model['base'].get('kind')!r}")
    try:
        out["base"] = validate_model(model["base"])
    except ModelFileError as error:
        raise ModelFileError(f"base.{error.field}" if error.field else "base", error.reason) from None
    return out


# --------------------------------------------------------------------------------------
# Reading


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise ModelFileError(key, "duplicate key in one JSON object")
        out[key] = value
    return out


def parse_model(text: str | bytes) -> dict:
    """A model from JSON text, validated (see `validate_model`)."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as error:
            raise ModelFileError("", f"not UTF-8 JSON text ({error.reason} at byte {error.start})") from None
    try:
        model = json.loads(text, object_pairs_hook=_reject_duplicates)
    except json.JSONDecodeError as error:
        raise ModelFileError("", f"malformed JSON: {error.msg} at line {error.lineno} column {error.colno}") from None
    return validate_model(model)


def read_model_file(path: str | os.PathLike) -> dict:
    """Parse and validate a model file; every failure is a `ModelFileError` naming the field."""
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise ModelFileError("", f"cannot read model file: {error.strerror}", path) from None
    try:
        return parse_model(data)
    except ModelFileError as error:
        raise ModelFileError(error.field, error.reason, path) from None


# --------------------------------------------------------------------------------------
# Writing


def _plain(value: Any, where: str) -> Any:
    """JSON-ready Python values: arrays to nested lists, numpy scalars to Python ones."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), where)
    if isinstance(value, np.generic):
        return _plain(value.item(), where)
    if isinstance(value, dict):
        for key in value:
            if not isinstance(key, str):
                raise ModelFileError(where, f"object keys must be strings, found {key!r}")
        return {key: _plain(v, f"{where}.{key}" if where else key) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, where) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        raise ModelFileError(where, f"non-finite number {value!r} cannot be written as JSON")
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ModelFileError(where, f"cannot store a {type(value).__name__} in a model file")


def _scalar(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)  # shortest round-trip text; finite floats only (checked in _plain)
    return json.dumps(value, ensure_ascii=False)


def _dump(value: Any, level: int) -> str:
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(k, ensure_ascii=False)}: {_dump(v, level + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list):
        if all(not isinstance(v, (list, dict)) for v in value):  # a vector (or a matrix row): one line
            return "[" + ", ".join(_scalar(v) for v in value) + "]"
        return "[\n" + ",\n".join(inner + _dump(v, level + 1) for v in value) + "\n" + pad + "]"
    return _scalar(value)


def _sorted_nested(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _sorted_nested(value[k]) for k in sorted(value)}
    if isinstance(value, list):
        return [_sorted_nested(v) for v in value]
    return value


def model_to_json(model: dict) -> str:
    """The canonical JSON text of a model (validated first; arrays become nested lists)."""
    validate_model(model)
    plain = _plain(model, "")
    kind_fields = INVERSE_LQR_FIELDS if plain["kind"] == "inverse-lqr" else ()
    first = [k for k in (*HEADER_FIELDS, *kind_fields) if k in plain]
    ordered = {k: _sorted_nested(plain[k]) for k in first}
    ordered.update({k: _sorted_nested(plain[k]) for k in sorted(plain) if k not in ordered})
    return _dump(ordered, 0) + "\n"


def write_model_file(path: str | os.PathLike, model: dict) -> None:
    """Write `model` as canonical JSON (see `model_to_json`), atomically."""
    text = model_to_json(model)
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, path)
