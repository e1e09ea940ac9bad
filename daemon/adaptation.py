"""Each subject's adaptation state for the runtime: the time scales, and their optional persistence.

The mathematics is ``daemon.model.adaptation`` (pure, shared with the offline prequential replay);
this module owns the files. With ``[adaptation] state_dir`` set, a subject's state lives in
``{state_dir}/{quoted subject}.json`` (percent-quoted, so any subject name is one safe file name),
written atomically (a temporary file, fsync, rename) each time a reach teaches it, and read when the
subject first appears. A file that is not a valid state is reported (logged and counted) and
ignored, never fatal: the subject starts from the model as trained. Deleting a subject's file
while the daemon is stopped (or the subject forgotten) resets it.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from urllib.parse import quote

from intentd.daemon.config import AdaptationConfig
from intentd.daemon.model.adaptation import AdaptationSettings, TimeScale
from intentd.daemon.model.served import ServedModel

log = logging.getLogger("intentd.adaptation")

MAX_STATE_BYTES = 65536  # four numbers and a few per goal: anything larger is not a state


class Adaptation:
    """Time scales by subject name; ``None`` for every subject when adaptation is off or the
    served model cannot tell an expected duration (``ServedModel.adapts``)."""

    def __init__(self, cfg: AdaptationConfig, model: ServedModel):
        self.enabled = bool(cfg.enabled) and model.adapts
        self.settings = AdaptationSettings(cfg.prior_reaches, cfg.max_factor, cfg.stop_radius_m)
        self.directory = Path(cfg.state_dir) if cfg.state_dir else None
        self.counts = {"adaptation_loaded": 0, "adaptation_corrupt": 0, "adaptation_saved": 0,
                       "adaptation_save_errors": 0, "reaches_taught": 0, "labels_applied": 0,
                       "adaptation_resets": 0}

    def _path(self, name: str) -> Path:
        return self.directory / f"{quote(name, safe='')}.json"

    def scale_for(self, name: str) -> TimeScale | None:
        """A new subject's state: persisted if there is a valid file, else the model as trained."""
        if not self.enabled:
            return None
        if self.directory is not None:
            path = self._path(name)
            try:
                if path.is_file():
                    if path.stat().st_size > MAX_STATE_BYTES:
                        raise ValueError(f"larger than {MAX_STATE_BYTES} bytes")
                    scale = TimeScale.from_dict(json.loads(path.read_text(encoding="utf-8")), self.settings)
                    self.counts["adaptation_loaded"] += 1
                    return scale
            except (OSError, ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
                self.counts["adaptation_corrupt"] += 1
                log.warning("adaptation state %s ignored: %s", path, exc)
        return TimeScale(self.settings)

    def taught(self, name: str, scale: TimeScale) -> None:
        """A reach taught ``scale``: count it and persist it when a directory is configured."""
        self.counts["reaches_taught"] += 1
        self.save(name, scale)

    def save(self, name: str, scale: TimeScale) -> None:
        """Persist ``scale`` (after a reach, a label's correction or a reset), when configured."""
        if self.directory is None:
            return
        path = self._path(name)
        partial = path.with_name(path.name + ".partial")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with open(partial, "w", encoding="utf-8") as f:
                json.dump(scale.to_dict(), f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(partial, path)
            self.counts["adaptation_saved"] += 1
        except OSError as exc:  # a full disk must not stop serving
            self.counts["adaptation_save_errors"] += 1
            log.warning("adaptation state %s not saved: %s", path, exc)
