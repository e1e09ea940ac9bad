"""``intentd calibrate``: fit the camera-to-workspace affine map x_w = A x_c + b from point pairs.

Least squares over N >= 4 non-coplanar correspondences (Mitra Sec. 3 maps MediaPipe camera
coordinates onto an AprilTag workspace frame "using linear regression"): with the design matrix
X = [x_c^T 1] (N, 4) and targets W = x_w^T (N, 3),

    theta = argmin ||X theta - W||_F^2,   A = theta[:3]^T,  b = theta[3],

solved by ``numpy.linalg.lstsq`` (SVD). The residual of pair i is r_i = ||A x_c,i + b - x_w,i||
(metres); the file records rms = sqrt(mean r_i^2) and max r_i. An affine map in 3D has 12
unknowns, so 4 points in general position determine it exactly (zero residual) and more points
average the noise; coplanar camera points leave the out-of-plane column of A undetermined and
are refused.

Input CSV: a header naming cx,cy,cz,wx,wy,wz (any order; extra columns ignored), one pair per
row, metres. Blank lines are skipped.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from intentd.protocol.calibration import AffineMap, CalibrationError, write_calibration

COLUMNS = ("cx", "cy", "cz", "wx", "wy", "wz")
# thinnest / widest extent of the centred camera points below which they count as coplanar
COPLANAR_RATIO = 1e-3


class PairsError(ValueError):
    """Point pairs that cannot determine a map; the message says why (and where)."""


def fit_affine(camera, world) -> AffineMap:
    """Least-squares affine map from camera points (N, 3) to workspace points (N, 3), with residuals."""
    camera = np.asarray(camera, dtype=float)
    world = np.asarray(world, dtype=float)
    if camera.ndim != 2 or camera.shape[1] != 3 or camera.shape != world.shape:
        raise PairsError(f"need camera and workspace points of equal shape (N, 3), got {camera.shape} and {world.shape}")
    if not (np.isfinite(camera).all() and np.isfinite(world).all()):
        raise PairsError("point pairs must be finite")
    n = len(camera)
    if n < 4:
        raise PairsError(f"need at least 4 non-coplanar point pairs for a 3D affine map (12 unknowns), got {n}")
    # coplanarity: singular values of the centred camera points are their extents along principal axes
    extents = np.linalg.svd(camera - camera.mean(axis=0), compute_uv=False) / np.sqrt(n)
    if extents[-1] <= COPLANAR_RATIO * extents[0]:
        raise PairsError(
            "camera points are coplanar (or collinear): rms extent along the thinnest axis "
            f"{extents[-1]:.3g} m against {extents[0]:.3g} m along the widest; add points off that plane"
        )
    design = np.hstack([camera, np.ones((n, 1))])  # X = [x_c^T 1]
    theta, *_ = np.linalg.lstsq(design, world, rcond=None)
    A, b = theta[:3].T, theta[3]
    residuals = np.linalg.norm(camera @ A.T + b - world, axis=1)
    return AffineMap(A, b, float(np.sqrt(np.mean(residuals**2))), float(residuals.max()), n)


def read_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Camera and workspace points (N, 3) each from a pairs CSV; errors name the line and column."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                raise PairsError(f"{path}: empty file, expected a header {','.join(COLUMNS)}")
            header = [name.strip() for name in header]
            missing = [c for c in COLUMNS if c not in header]
            if missing:
                raise PairsError(f"{path}: line 1: missing column(s) {', '.join(missing)} (header {','.join(header)})")
            where = [header.index(c) for c in COLUMNS]
            rows = []
            for row in reader:
                if not row or all(not cell.strip() for cell in row):
                    continue
                line = reader.line_num
                if len(row) != len(header):
                    raise PairsError(f"{path}: line {line}: {len(row)} fields, header has {len(header)}")
                values = []
                for column, index in zip(COLUMNS, where):
                    try:
                        value = float(row[index])
                    except ValueError:
                        raise PairsError(f"{path}: line {line} column {column}: not a number: {row[index]!r}") from None
                    if not np.isfinite(value):
                        raise PairsError(f"{path}: line {line} column {column}: not finite: {row[index]!r}")
                    values.append(value)
                rows.append(values)
    except OSError as error:
        raise PairsError(f"{path}: cannot read: {error.strerror or error}") from None
    except UnicodeDecodeError:
        raise PairsError(f"{path}: not UTF-8 text") from None
    pairs = np.array(rows, dtype=float).reshape(-1, 6)
    return pairs[:, :3], pairs[:, 3:]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pairs", required=True, metavar="FILE",
                        help="CSV of point pairs with columns cx,cy,cz (camera) and wx,wy,wz (workspace), metres")
    parser.add_argument("--out", required=True, metavar="T.json", help="calibration file to write")


def run(args: argparse.Namespace) -> int:
    try:
        camera, world = read_pairs(args.pairs)
        calibration = fit_affine(camera, world)
        write_calibration(calibration, args.out)
    except (PairsError, CalibrationError) as error:
        print(f"intentd calibrate: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"intentd calibrate: cannot write {args.out}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(f"fitted x_w = A x_c + b from {calibration.n} pairs: rms residual {calibration.rms_m:.6f} m, "
          f"max {calibration.max_m:.6f} m -> {args.out}")
    return 0
