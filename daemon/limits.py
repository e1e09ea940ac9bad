"""Serving limits: every size and rate a model file or configuration can set, bounded.

A model that passes its file's validation can still starve the daemon: a tiny ``dt`` makes every
hand sample many grid states (each one a posterior update), a huge ``dt`` makes the loop's tick
(staleness, status, the watchdog) too slow for systemd, and a horizon of millions of states makes
loading (the Riccati recursion, Gaurav eq. 9, run ``K_max`` steps) and every update (``H`` horizon
hypotheses per goal) unbounded. The daemon refuses such a model before serving it -- at start,
at ``--check-config`` and on reload -- with a message that names the limit.

============================  =====================  ==============================================
quantity                      limit                  why
============================  =====================  ==============================================
``dt`` (model grid period)    1 ms .. 100 ms         states per 120 Hz sample <= 8; tick <= 0.1 s
horizon length (states)       2 .. 2000              Riccati cache and per-update cost bounded
horizon hypotheses ``H``      1 .. 64                per-update cost ``O(S H G)``
time scales ``S``             1 .. 9                 (S H G: each scale's lengths)
goals per goal set ``G``      1 .. 1000              the protocol's bound (``MAX_GOALS``)
grid cells                    <= 262144              value iteration per goal set bounded
estimated cost                <= 2.5e5 updates/s     per subject with 16 goals (see below)
============================  =====================  ==============================================

The cost estimate counts, per second of one subject's hand stream, grid states times horizon
hypotheses (each time scale's lengths: ``S H``) times goals (``(1 / dt) * S H * G_ref``, ``G_ref = 16``): a pure function of the model's
sizes, so it gives the same answer on any machine and under any load.
"""
from __future__ import annotations

import math

__all__ = ["MIN_DT_S", "MAX_DT_S", "MAX_HORIZON_STATES", "MAX_HYPOTHESES", "MAX_GRID_CELLS",
           "MAX_COST_PER_S", "check_model_sizes", "check_horizon_lengths", "estimated_cost_per_s"]

MIN_DT_S = 1e-3
MAX_DT_S = 0.1
MAX_HORIZON_STATES = 2000
MAX_HYPOTHESES = 64
MAX_GRID_CELLS = 262_144
REFERENCE_GOALS = 16
MAX_COST_PER_S = 2.5e5


def check_horizon_lengths(lengths) -> tuple[int, ...]:
    """The horizon lengths as ints, or ValueError naming the limit (before anything is built)."""
    lengths = tuple(lengths)
    if len(lengths) > MAX_HYPOTHESES:
        raise ValueError(f"horizon: {len(lengths)} hypotheses, at most {MAX_HYPOTHESES}")
    out = []
    for x in lengths:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ValueError(f"horizon.lengths: {x!r} is not a finite number of states")
        if not 2 <= x <= MAX_HORIZON_STATES or x != int(x):
            raise ValueError(f"horizon.lengths: {x!r} is not a whole number of states in 2..{MAX_HORIZON_STATES}")
        out.append(int(x))
    return tuple(out)


def estimated_cost_per_s(dt: float, hypotheses: int) -> float:
    """State-goal-hypothesis updates per second of one subject's stream (module docstring)."""
    return (1.0 / dt) * max(1, hypotheses) * REFERENCE_GOALS


def check_model_sizes(model) -> None:
    """Refuse a served model (a ``ServedModel``) beyond the limits (ValueError naming the quantity
    and its limit)."""
    dt = model.state_step_s
    lengths = model.horizon_lengths
    check_horizon_lengths(lengths)
    if dt is not None:
        dt = float(dt)
        if not MIN_DT_S <= dt <= MAX_DT_S:
            raise ValueError(f"dt = {dt!r} s is outside the served range {MIN_DT_S:g}..{MAX_DT_S:g} s")
        hypotheses = model.hypotheses  # every (time scale, length) pair is one hypothesis of the update
        cost = estimated_cost_per_s(dt, hypotheses)
        if cost > MAX_COST_PER_S:
            raise ValueError(f"estimated cost {cost:.3g} updates/s per subject (dt {dt:g} s, {hypotheses} "
                             f"hypotheses) exceeds {MAX_COST_PER_S:.3g}")
    cells = model.grid_cells
    if cells > MAX_GRID_CELLS:
        raise ValueError(f"grid: {cells} cells, at most {MAX_GRID_CELLS}")
