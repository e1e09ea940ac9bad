"""The daemon's status message (``{prefix}/@daemon/{id}/status``) and systemd's STATUS= line.

Built from the runtime's counters only; every count saturates at the encoding's bound, and a
status that cannot be encoded (a bug) is replaced by a reduced one naming the failure: a status
request is always answered.
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from intentd.daemon.counters import saturated
from intentd.daemon.reporting import safe_text
from intentd.protocol import messages as m

if TYPE_CHECKING:
    from intentd.daemon.runtime import Runtime

__all__ = ["status_message", "encoded_status", "status_line"]

log = logging.getLogger("intentd.runtime")


def status_message(rt: "Runtime", seq: int) -> m.Status:
    """The status of ``rt`` with sequence number ``seq``."""
    c, model = rt.counters, rt.model
    model_info: dict = {"kind": model.kind, "dt": float(model.forecast_step_s), "tick_s": rt.tick_s,
                        "path": safe_text(rt.model_path), "horizon": model.horizon_mode,
                        "forecast_path": model.forecast_path,
                        "budget_ms": rt.cfg.daemon.budget_ms,
                        "intent_switch_hazard": rt.cfg.posterior.intent_switch_hazard,
                        "receive": rt.cfg.daemon.receive}
    model_info.update({f"runtime.{k}": saturated(v) for k, v in c.extra.items()})
    model_info["runtime.queries_dropped"] = saturated(rt.query_drops())
    model_info["runtime.refused_reloads"] = saturated(rt.refused_reloads)
    model_info.update({f"runtime.{k}": saturated(v) for k, v in rt.adaptation.counts.items()})
    model_info["adaptation.enabled"] = rt.adaptation.enabled
    model_info["adaptation.subjects_adapted"] = sum(
        1 for s in rt.subjects.values() if s.time_scale is not None and s.time_scale.reaches)
    errors = {k: saturated(v) for k, v in sorted(c.errors.items(), key=lambda kv: -kv[1])[: m.MAX_MAP_ENTRIES]}
    return m.Status(t=rt.reporter.wall_time(), seq=saturated(seq), daemon=rt.cfg.daemon.id,
                    uptime_s=min(max(0.0, rt.clock() - rt.started), m.MAX_TIME_S),
                    samples=saturated(c.samples), predictions=saturated(c.predictions),
                    malformed=saturated(c.malformed), overruns=saturated(c.overruns),
                    drops=saturated(rt.inbox_drops()), gaps=saturated(c.gaps),
                    out_of_order=saturated(c.out_of_order), errors=errors,
                    subjects=tuple(sorted(rt.subjects))[: m.MAX_SUBJECTS],
                    latency_us=rt.latency.percentiles(), model=model_info,
                    taught=taught_by_subject(rt))


def taught_by_subject(rt: "Runtime") -> dict[str, int] | None:
    """Reaches taught per adapted subject (subjects that taught none are left out); None when
    adaptation is off."""
    if not rt.adaptation.enabled:
        return None
    return {name: min(s.time_scale.reaches, m.MAX_SEQ) for name, s in sorted(rt.subjects.items())[: m.MAX_SUBJECTS]
            if s.time_scale is not None and s.time_scale.reaches}


def encoded_status(rt: "Runtime", seq: int) -> bytes:
    """The status, encoded; should the full message ever fail to encode (a bug), a reduced one
    that names the failure."""
    try:
        return m.encode_status(status_message(rt, seq))
    except Exception as exc:  # noqa: BLE001 -- status must never stop; the cause is logged
        rt.counters.count("internal-error")
        log.error("status not encodable (%s); sending a reduced status", exc)
        return m.encode_status(m.Status(
            t=rt.reporter.wall_time(), seq=saturated(seq), daemon=rt.cfg.daemon.id, uptime_s=0.0,
            samples=0, predictions=0, malformed=0, overruns=0, drops=0, gaps=0, out_of_order=0,
            errors={"status-unencodable": 1}, subjects=(), latency_us={"p50": 0.0, "p99": 0.0, "max": 0.0},
            model={"error": safe_text(str(exc))}))


def status_line(rt: "Runtime") -> str:
    """One line for systemd's STATUS=."""
    c = rt.counters
    reaching = sum(s.reaching for s in rt.subjects.values())
    return (f"{len(rt.subjects)} subjects ({reaching} reaching), {c.samples} samples, "
            f"{c.predictions} predictions, {c.malformed} malformed, {c.overruns} overruns, "
            f"{rt.inbox_drops()} drops")
