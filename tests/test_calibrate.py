"""Affine calibration: recover a known map from noisy pairs, residuals, degenerate input, file format."""
from __future__ import annotations

import json

import numpy as np
import pytest

from intentd.protocol.calibration import (
    AffineMap,
    CalibrationError,
    apply_affine,
    read_calibration,
    write_calibration,
)
from intentd.tools.calibrate import PairsError, fit_affine, read_pairs
from intentd.tools.cli import main


def known_map():
    angle = np.radians(30.0)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    shear_scale = np.array([[1.05, 0.02, 0.0], [0.0, 0.97, 0.01], [0.0, 0.0, 1.01]])
    return rotation @ shear_scale, np.array([0.4, -0.2, 0.75])


def write_pairs(path, camera, world, header="cx,cy,cz,wx,wy,wz"):
    lines = [header] + [",".join(repr(v) for v in np.concatenate([c, w]).tolist()) for c, w in zip(camera, world)]
    path.write_text("\n".join(lines) + "\n")


def test_recovers_known_map_from_noisy_pairs():
    rng = np.random.default_rng(0)
    A, b = known_map()
    camera = rng.uniform(-0.5, 0.5, (60, 3))
    noise = 0.001
    world = camera @ A.T + b + noise * rng.standard_normal((60, 3))
    fit = fit_affine(camera, world)
    assert np.abs(fit.A - A).max() < 0.01 and np.abs(fit.b - b).max() < 0.003
    # reported residuals are those of the fitted map; rms near the noise (3 axes, 12 of 180 dof used)
    residuals = np.linalg.norm(fit.apply(camera) - world, axis=1)
    assert fit.rms_m == pytest.approx(np.sqrt(np.mean(residuals**2)))
    assert fit.max_m == pytest.approx(residuals.max())
    assert fit.rms_m == pytest.approx(noise * np.sqrt(3 * (180 - 12) / 180), rel=0.25)
    assert fit.n == 60
    # exact pairs: exact map, zero residual; four points in general position suffice
    exact = fit_affine(camera[:4], camera[:4] @ A.T + b)
    assert np.allclose(exact.A, A) and np.allclose(exact.b, b) and exact.max_m < 1e-12


def test_degenerate_input_is_refused():
    A, b = known_map()
    cube = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    with pytest.raises(PairsError, match="at least 4"):
        fit_affine(cube[:3], cube[:3] @ A.T + b)
    plane = np.random.default_rng(1).uniform(-1, 1, (20, 3))
    plane[:, 2] = 0.3  # all on z = 0.3
    with pytest.raises(PairsError, match="coplanar"):
        fit_affine(plane, plane @ A.T + b)
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(PairsError, match="coplanar"):
        fit_affine(line, line @ A.T + b)
    with pytest.raises(PairsError, match="finite"):
        fit_affine(np.vstack([cube, [np.nan, 0, 0]]), np.vstack([cube, [0, 0, 0]]))


def test_cli_writes_a_file_the_reader_accepts(tmp_path, capsys):
    rng = np.random.default_rng(2)
    A, b = known_map()
    camera = rng.uniform(-0.5, 0.5, (12, 3))
    world = camera @ A.T + b + 0.0005 * rng.standard_normal((12, 3))
    pairs, out = tmp_path / "pairs.csv", tmp_path / "T.json"
    write_pairs(pairs, camera, world)
    assert main(["calibrate", "--pairs", str(pairs), "--out", str(out)]) == 0
    assert "rms residual" in capsys.readouterr().out
    document = json.loads(out.read_text())
    assert document["format"] == "intentd-calibration" and document["version"] == 1 and document["n"] == 12
    loaded = read_calibration(out)
    direct = fit_affine(camera, world)
    assert np.array_equal(loaded.A, direct.A) and np.array_equal(loaded.b, direct.b)  # exact round trip
    assert loaded.rms_m == direct.rms_m and loaded.max_m == direct.max_m
    # NaN rows (invalid samples) stay NaN under the map
    mapped = loaded.apply(np.array([[0.1, 0.2, 0.3], [np.nan, np.nan, np.nan]]))
    assert np.allclose(mapped[0], A @ [0.1, 0.2, 0.3] + b, atol=0.005) and np.isnan(mapped[1]).all()


def test_pairs_columns_in_any_order_and_bad_rows(tmp_path, capsys):
    camera = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    world = camera + 1.0
    path = tmp_path / "pairs.csv"
    path.write_text("wx,wy,wz,note,cx,cy,cz\n" + "\n".join(
        ",".join(map(str, [*w, "p", *c])) for c, w in zip(camera, world)) + "\n\n")
    c, w = read_pairs(path)
    assert np.array_equal(c, camera) and np.array_equal(w, world)
    path.write_text("cx,cy,cz,wx,wy,wz\n0,0,0,1,1,1\n1,0,zero,2,1,1\n")
    with pytest.raises(PairsError, match="line 3 column cz"):
        read_pairs(path)
    path.write_text("cx,cy,cz,wx,wy\n")
    with pytest.raises(PairsError, match="missing column"):
        read_pairs(path)
    out = tmp_path / "T.json"
    path.write_text("cx,cy,cz,wx,wy,wz\n0,0,0,1,1,1\n1,0,0,2,1,1\n0,1,0,1,2,1\n")
    assert main(["calibrate", "--pairs", str(path), "--out", str(out)]) == 2
    assert "at least 4" in capsys.readouterr().err and not out.exists()


def test_reader_rejects_bad_files_with_the_key(tmp_path):
    A, b = known_map()
    good = AffineMap(A, b, 0.001, 0.002, 8)
    path = tmp_path / "T.json"
    write_calibration(good, path)
    document = json.loads(path.read_text())
    cases = [
        ({**document, "format": "something"}, "'format'"),
        ({**document, "version": 2}, "'version'"),
        ({**document, "A": [[1, 0], [0, 1]]}, "'A'"),
        ({**document, "A": [[1, 0, 0], [0, 1, 0], [0, 0, "x"]]}, r"'A'\[2\]\[2\]"),
        ({**document, "A": [[1, 0, 0], [0, 1, 0], [0, 0, 0]]}, "singular"),
        ({**document, "b": [0, 0]}, "'b'"),
        ({k: v for k, v in document.items() if k != "rms_m"}, "'rms_m'"),
        ({**document, "n": 3}, "'n'"),
    ]
    for data, message in cases:
        path.write_text(json.dumps(data))
        with pytest.raises(CalibrationError, match=message):
            read_calibration(path)
    path.write_text(json.dumps(document).replace("0.001", "NaN"))
    with pytest.raises(CalibrationError, match="rms_m"):
        read_calibration(path)
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="invalid JSON"):
        read_calibration(path)
    with pytest.raises(CalibrationError, match="cannot read"):
        read_calibration(tmp_path / "absent.json")


def test_apply_affine_is_the_equation():
    A, b = known_map()
    points = np.random.default_rng(3).normal(size=(5, 3))
    assert np.allclose(apply_affine(A, b, points), np.array([A @ p + b for p in points]))
