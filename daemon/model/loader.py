"""Model files in, predictors out: one place that maps a model file's ``kind`` to its class.

Loading parses JSON and validates every field (``intentd.protocol.modelfile``); nothing in a model
file is ever executed.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from intentd.protocol.modelfile import ModelFileError, read_model_file

DEFAULT_MODEL = "handover-inverse-lqr.json"


def default_model_path() -> Path:
    """The model shipped with intentd (trained on the synthetic handover scene; see README)."""
    return Path(str(resources.files("intentd.daemon").joinpath("data", DEFAULT_MODEL)))


def model_from_dict(d: dict):
    kind = d.get("kind")
    try:
        if kind == "inverse-lqr":
            from intentd.daemon.model.inverse_lqr import InverseLQRPredictor

            return InverseLQRPredictor.from_dict(d)
        if kind in ("grid", "medirl"):
            from intentd.daemon.model.grid_predictor import GridGoalModel

            return GridGoalModel.from_dict(d)
        if kind == "pooled":
            from intentd.daemon.model.pooled import PooledGoalModel

            return PooledGoalModel.from_dict(d, model_from_dict(d["base"]))
    except (ValueError, KeyError, TypeError) as exc:
        raise ModelFileError(str(kind), str(exc)) from exc
    raise ModelFileError("kind", f"unknown model kind {kind!r}")


def load_model(path: str | Path | None = None):
    """The predictor stored at ``path`` (the shipped default when None)."""
    return model_from_dict(read_model_file(Path(path) if path is not None else default_model_path()))
