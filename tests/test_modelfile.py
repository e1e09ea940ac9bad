"""Model file v1: exact round trip, and each rejection with the field and reason in its message."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from intentd.protocol.modelfile import (
    ModelFileError,
    model_to_json,
    parse_model,
    read_model_file,
    validate_model,
    write_model_file,
)


def dynamics(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """x = [p, v, a, 1], u = next velocity: p' = p + dt u, v' = u, a' = (u - v) / dt."""
    eye = np.eye(3)
    A = np.zeros((10, 10))
    A[0:3, 0:3] = eye
    A[6:9, 3:6] = -eye / dt
    A[9, 9] = 1.0
    B = np.zeros((10, 3))
    B[0:3] = dt * eye
    B[3:6] = eye
    B[6:9] = eye / dt
    return A, B


def inverse_lqr_model(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    dt = 1 / 30
    A, B = dynamics(dt)
    L = rng.normal(size=(13, 13))
    M = L @ L.T / 13  # positive definite, so its action block is too
    F = rng.normal(size=(10, 4))
    Mf = F @ F.T  # rank 4: positive semi-definite, singular on purpose
    return {
        "format": "intentd-model",
        "version": 1,
        "kind": "inverse-lqr",
        "dt": dt,
        "A": A,
        "B": B,
        "M": M,
        "Mf": Mf,
        "horizon": {"mode": "hypotheses", "lengths": [18, 24, 30], "log_prior": [-1.2, -0.5, -1.6]},
        "prior": {"kind": "distance", "beta": 2.5},
        "smoothing": {"window": 5},
        "training": {
            "objective": "goal", "dataset": "synthetic handover", "dataset_hash": "ab" * 32,
            "steps": {"trajectory": 300, "goal": 100}, "final_losses": {"train": 0.123456789012345678, "valid": 1e-17},
            "seed": 7,
        },
    }


def write_text(tmp_path, text: str):
    path = tmp_path / "model.json"
    path.write_text(text)
    return path


def rejected(tmp_path, model_or_text) -> ModelFileError:
    text = model_or_text if isinstance(model_or_text, str) else json.dumps(model_or_text)
    with pytest.raises(ModelFileError) as caught:
        read_model_file(write_text(tmp_path, text))
    return caught.value


def as_json_dict(model: dict) -> dict:
    """The model as plain JSON values (what a foreign writer would produce)."""
    return json.loads(model_to_json(model))


# --------------------------------------------------------------------------------------
# Round trip


def test_round_trip_is_exact(tmp_path):
    model = inverse_lqr_model()
    path = tmp_path / "m.json"
    write_model_file(path, model)
    back = read_model_file(path)
    for name in ("A", "B", "M", "Mf"):
        assert isinstance(back[name], np.ndarray) and back[name].dtype == np.float64
        assert back[name].shape == np.shape(model[name])
        assert back[name].tobytes() == np.asarray(model[name], dtype=np.float64).tobytes(), name
    assert back["dt"] == model["dt"] and type(back["dt"]) is float
    for name in ("horizon", "prior", "smoothing", "training"):
        assert back[name] == model[name]
    assert back["training"]["final_losses"]["train"] == 0.123456789012345678
    # The text is canonical: writing what was read gives the same bytes.
    assert model_to_json(back) == path.read_text()


def test_text_is_stable_and_diff_friendly():
    model = inverse_lqr_model()
    text = model_to_json(model)
    shuffled = {k: model[k] for k in reversed(list(model))}
    shuffled["training"] = {k: model["training"][k] for k in reversed(list(model["training"]))}
    assert model_to_json(shuffled) == text
    keys = list(json.loads(text))
    assert keys[:3] == ["format", "version", "kind"]
    assert keys[3:] == ["dt", "A", "B", "M", "Mf", "horizon", "prior", "smoothing", "training"]
    lines = text.splitlines()
    m_start = lines.index('  "M": [')
    assert lines[m_start + 1].startswith("    [") and lines[m_start + 1].rstrip(",").count(",") == 12  # one row a line
    assert lines[m_start + 14] == "  ],"


def test_other_kinds_keep_their_fields_as_parsed_json(tmp_path):
    model = {"format": "intentd-model", "version": 1, "kind": "grid", "reward": [[0.5, 1.0], [2.0, -3.0]],
             "cell": 0.02, "goals": {"b": 1, "a": 2}}
    path = tmp_path / "grid.json"
    write_model_file(path, model)
    back = read_model_file(path)
    assert back == model and isinstance(back["reward"], list)


def test_numpy_scalars_and_tuples_are_written_as_json(tmp_path):
    model = {"format": "intentd-model", "version": 1, "kind": "medirl",
             "weights": np.arange(3, dtype=np.float32), "n": np.int64(4), "shape": (2, 3)}
    back = parse_model(model_to_json(model))
    assert back["weights"] == [0.0, 1.0, 2.0] and back["n"] == 4 and back["shape"] == [2, 3]


def test_loading_never_executes_code(tmp_path):
    class Boom:
        def __reduce__(self):
            return (print, ("executed",))

    path = tmp_path / "model.json"
    path.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(ModelFileError, match="not UTF-8|malformed JSON"):
        read_model_file(path)


# --------------------------------------------------------------------------------------
# Rejections


def with_field(name: str, value) -> dict:
    model = as_json_dict(inverse_lqr_model())
    model[name] = value
    return model


def test_wrong_format(tmp_path):
    error = rejected(tmp_path, with_field("format", "intentd-dataset"))
    assert error.field == "format" and "expected 'intentd-model', found 'intentd-dataset'" in str(error)


def test_missing_format(tmp_path):
    model = with_field("format", None)
    del model["format"]
    assert "format: missing field" in str(rejected(tmp_path, model))


@pytest.mark.parametrize("version", [2, 0, "1", True, 1.0])
def test_wrong_version(tmp_path, version):
    error = rejected(tmp_path, with_field("version", version))
    assert error.field == "version" and f"unsupported version {version!r}" in str(error)


def test_wrong_kind(tmp_path):
    error = rejected(tmp_path, with_field("kind", "lstm"))
    assert "kind: unknown model kind 'lstm' (expected one of inverse-lqr, grid, medirl, pooled)" in str(error)


def test_error_names_the_file(tmp_path):
    error = rejected(tmp_path, with_field("kind", "lstm"))
    assert str(error).startswith(str(tmp_path / "model.json") + ": kind: ")


@pytest.mark.parametrize("name, value, reason", [
    ("M", np.eye(12).tolist(), "M: expected a 13x13 matrix, found 12 rows"),
    ("B", [[0.0, 0.0]] * 10, "B: expected a 10x3 matrix, row 0 has 2 entries"),
    ("A", "identity", "A: expected a 10x10 matrix (a list of 10 rows), found str"),
    ("Mf", [1.0] * 10, "Mf: expected a 10x10 matrix, row 0 is float, not a list"),
    ("M", [[*r[:-1], "0"] for r in np.eye(13).tolist()], "M: entry [0][12] is not a number ('0')"),
    ("Mf", [[*r[:-1], True] for r in np.eye(10).tolist()], "Mf: entry [0][9] is not a number (True)"),
])
def test_wrong_shapes_and_entries(tmp_path, name, value, reason):
    error = rejected(tmp_path, with_field(name, value))
    assert error.field == name and reason in str(error)


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_entries(tmp_path, token):
    text = model_to_json(inverse_lqr_model())
    lines = text.splitlines()
    row = lines.index('  "Mf": [') + 3  # row 2 of Mf
    first, rest = lines[row].split(",", 1)
    lines[row] = f"    [{token}," + rest
    error = rejected(tmp_path, "\n".join(lines))
    assert error.field == "Mf" and "non-finite entries (1 of 100, first [2][0]" in str(error)


def test_non_finite_dt(tmp_path):
    for dt in (0.0, -0.1, "0.03"):
        assert "dt: expected a finite number of seconds > 0" in str(rejected(tmp_path, with_field("dt", dt)))


def test_asymmetric_M(tmp_path):
    model = as_json_dict(inverse_lqr_model())
    model["M"][1][4] += 1e-3
    error = rejected(tmp_path, model)
    assert error.field == "M" and "not symmetric (|M[1][4] - M[4][1]| = 1.0e-03" in str(error)


def test_symmetry_is_relative(tmp_path):
    model = inverse_lqr_model()
    scale = 1e6
    model["M"] = model["M"] * scale
    model["M"][1, 4] += 1e-7 * scale * 1e-3  # 1e-13 relative: accepted
    assert validate_model(model)["M"][1, 4] == model["M"][1, 4]


def test_indefinite_M(tmp_path):
    model = as_json_dict(inverse_lqr_model())
    M = np.array(model["M"])
    eigenvalues, vectors = np.linalg.eigh(M)
    eigenvalues[0] = -0.32
    model["M"] = ((vectors * eigenvalues) @ vectors.T).tolist()
    model["M"] = (0.5 * (np.array(model["M"]) + np.array(model["M"]).T)).tolist()
    error = rejected(tmp_path, model)
    assert str(error).endswith("M: not positive semi-definite (smallest eigenvalue -3.2e-01)")


def test_singular_action_block(tmp_path):
    model = as_json_dict(inverse_lqr_model())
    M = np.diag([1.0, 0.0, 1.0] + [1.0] * 10)  # PSD, but no cost on u_y: no policy
    model["M"] = M.tolist()
    error = rejected(tmp_path, model)
    assert error.field == "M" and "action block M[:3, :3] not positive definite (smallest eigenvalue 0.0e+00)" in str(error)


def test_indefinite_Mf(tmp_path):
    model = as_json_dict(inverse_lqr_model())
    Mf = np.diag([1.0] * 9 + [-2.0])
    model["Mf"] = Mf.tolist()
    error = rejected(tmp_path, model)
    assert "Mf: not positive semi-definite (smallest eigenvalue -2.0e+00)" in str(error)


def test_psd_within_tolerance_is_accepted():
    model = inverse_lqr_model()
    Mf = np.array(model["Mf"])
    eigenvalues, vectors = np.linalg.eigh(Mf)
    eigenvalues[:6] = -1e-14 * eigenvalues.max()  # round-off below an exact zero eigenvalue
    model["Mf"] = (vectors * eigenvalues) @ vectors.T
    model["Mf"] = 0.5 * (model["Mf"] + model["Mf"].T)
    validate_model(model)


@pytest.mark.parametrize("field", ["dt", "A", "M", "Mf", "horizon", "training"])
def test_missing_inverse_lqr_field(tmp_path, field):
    model = as_json_dict(inverse_lqr_model())
    del model[field]
    assert f"{field}: missing field" in str(rejected(tmp_path, model))


def test_section_must_be_an_object(tmp_path):
    error = rejected(tmp_path, with_field("prior", [1, 2]))
    assert "prior: expected an object, found list" in str(error)


def test_malformed_json(tmp_path):
    text = model_to_json(inverse_lqr_model()).replace('"kind": "inverse-lqr",', '"kind": "inverse-lqr"')
    error = rejected(tmp_path, text)
    assert "malformed JSON: Expecting ',' delimiter at line 5" in str(error)


def test_duplicate_key(tmp_path):
    text = model_to_json(inverse_lqr_model()).replace('"kind": "inverse-lqr",', '"kind": "inverse-lqr",\n  "kind": "grid",')
    assert "kind: duplicate key" in str(rejected(tmp_path, text))


def test_top_level_must_be_an_object(tmp_path):
    assert "expected a JSON object, found list" in str(rejected(tmp_path, "[1, 2, 3]"))


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="cannot read model file"):
        read_model_file(tmp_path / "absent.json")


def test_writer_refuses_invalid_models(tmp_path):
    model = inverse_lqr_model()
    model["Mf"] = -np.eye(10)
    with pytest.raises(ModelFileError, match="Mf: not positive semi-definite"):
        write_model_file(tmp_path / "bad.json", model)
    model = inverse_lqr_model()
    model["training"]["final_losses"]["train"] = float("nan")
    with pytest.raises(ModelFileError, match="training.final_losses.train: non-finite number"):
        write_model_file(tmp_path / "bad.json", model)
    model = {"format": "intentd-model", "version": 1, "kind": "grid", "fn": print}
    with pytest.raises(ModelFileError, match="fn: cannot store a builtin_function_or_method"):
        model_to_json(model)
    assert not (tmp_path / "bad.json").exists()
