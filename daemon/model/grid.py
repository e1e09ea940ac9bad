"""Grid MDP of the workspace plane, soft value iteration, MaxEnt policy, visitation, likelihoods.

The hand is an agent on a uniform grid laid over the workspace plane (Mitra et al., section 2.1:
a 60 x 60 cm workspace as a 30 x 30 grid, five forward actions *up, left, right, up-left,
up-right*, "up" pointing away from the user). Transitions are deterministic: action ``a`` from cell
``s`` lands in ``next_state[s, a]``; a move off the grid is not allowed.

Optionally the state is (cell, speed bin), with actions (move, bin change in {-1, 0, +1}), so
that a reward can depend on the hand's speed (:class:`GridSpec` ``speed_edges``); everything
below is written for any finite state and action set with deterministic transitions.

Finite horizon, time-to-go indexing
-----------------------------------
Values are indexed by time-to-go ``k`` (steps left), as the continuous model of this project is:
the agent must enter the goal's absorbing region within ``k`` steps. For one goal G with state
reward ``r_G(s)`` (received on arrival in ``s``) the soft Bellman recursion (Mitra eq. 5-7, in
log space) is

    V_0(s)   = 0 if s is in the goal region, else -inf
    Q_k(s,a) = r_G(s') + V_{k-1}(s'),          s' = next_state[s, a]            (Mitra eq. 7)
    V_k(s)   = logsumexp_a Q_k(s, a)  for s outside the goal region, 0 inside  (Mitra eq. 6)
    pi_k(a|s) = exp(Q_k(s, a) - V_k(s))                                         (Mitra eq. 5)

The goal region is absorbing: the walk ends on entering it, so its value stays 0 at every
time-to-go. ``V_k(s) = log sum over admissible paths from s of exp(sum of rewards)``, the
partition function of Ziebart's MaxEnt model (Gaurav eq. 6) restricted to paths that reach G in at
most k steps. Mitra's "higher reward at the goal state" becomes, with a finite horizon, this hard
terminal condition: every admissible path enters the goal region exactly once, so any finite
boost would add the same constant to every path and cancel in the policy.

A state from which the goal cannot be reached in ``k`` steps has ``V_k = -inf`` (for example a
row beyond the goal's row under forward-only actions). Everything is computed with a
``logsumexp`` that maps an all ``-inf`` row to ``-inf`` without producing NaN, so rewards of
-1e4 and horizons of hundreds of steps are exact in float64. Policy rows are zero at absorbing and
dead states and sum to one everywhere else.

Likelihood of a partial path (Mitra eq. 8)
------------------------------------------
A path ``c_0, ..., c_m`` observed from its start (time-to-go ``K`` at ``c_0``) has

    log p(c_{0:m} | G) = sum_{j<m} log pi_{K-j}(a_j | c_j)                      (policy product)
                       = sum_{i=1..m} r_G(c_i) + V_{K-m}(c_m) - V_K(c_0)         (value difference)

The second form is Mitra eq. 8 and is exact because transitions are deterministic; it presumes
every step is admissible (the first form returns -inf for an inadmissible step).

Visitation and gradients (Mitra eq. 4, Gaurav Lemma 2.2, Lemma 3.1, Theorem 3.2)
---------------------------------------------------------------------------------
``d V_k(s) / d r_G(x)`` is the expected number of arrivals in ``x`` of a walk started in ``s``
at time-to-go ``k`` (the absorbing entry counted once), so the gradient of a log-likelihood with
respect to the reward map is "empirical minus expected visitation". :func:`expected_arrivals`
propagates signed source masses forward in one pass over time, which evaluates every such
expectation of a whole training set at once in O(G |S| |A| K).
"""
from __future__ import annotations

import bisect
import math
import operator
from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: Named action sets as (d_lateral, d_forward) cell offsets; "up" is +forward (away from the user).
ACTION_SETS: dict[str, tuple[tuple[str, int, int], ...]] = {
    "mitra5": (("up", 0, 1), ("left", -1, 0), ("right", 1, 0), ("up-left", -1, 1), ("up-right", 1, 1)),
    "four": (("up", 0, 1), ("left", -1, 0), ("right", 1, 0), ("down", 0, -1)),
    "king8": (
        ("up", 0, 1), ("left", -1, 0), ("right", 1, 0), ("up-left", -1, 1), ("up-right", 1, 1),
        ("down", 0, -1), ("down-left", -1, -1), ("down-right", 1, -1),
    ),
}

_AXES = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}


def logsumexp(x: np.ndarray, axis: int = -1, out: np.ndarray | None = None,
              overwrite_input: bool = False) -> np.ndarray:
    """``log sum exp`` along ``axis``; an all ``-inf`` slice gives ``-inf`` (never NaN).

    ``out`` receives the result; with ``overwrite_input`` the shifted exponentials are computed in
    ``x`` itself. Both only save allocations (the soft value iteration's loop): the arithmetic is
    the same."""
    m = np.max(x, axis=axis, keepdims=True)
    np.copyto(m, 0.0, where=~np.isfinite(m))
    with np.errstate(divide="ignore", under="ignore"):
        e = np.subtract(x, m, out=x if overwrite_input else None)
        np.exp(e, out=e)
        if out is None:  # a 1-D input sums to a scalar, which cannot be written in place
            return np.log(np.sum(e, axis=axis)) + np.squeeze(m, axis=axis)
        np.sum(e, axis=axis, out=out)
        np.log(out, out=out)
    out += np.squeeze(m, axis=axis)
    return out


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"{what} must be a finite non-zero 3-vector, got {v.tolist()}")
    return v / n


@dataclass(frozen=True)
class GridSpec:
    """A uniform grid over a plane of the workspace.

    Cell ``(i, j)`` (``i`` lateral index, ``j`` forward index) covers plane coordinates
    ``[i*du, (i+1)*du) x [j*dv, (j+1)*dv)`` measured from ``origin`` along ``lateral`` and
    ``forward``; its state index is ``s = j * n_lateral + i``. Positions are projected onto the
    plane; a projection outside the grid is clamped to the nearest border cell.
    """

    origin: np.ndarray  # (3,) world position of the grid corner (lateral 0, forward 0)
    lateral: np.ndarray  # (3,) unit vector, "right"
    forward: np.ndarray  # (3,) unit vector, "up" = away from the user
    shape: tuple[int, int]  # (n_lateral, n_forward)
    extent: tuple[float, float]  # metres along (lateral, forward)
    action_set: str = "mitra5"
    speed_edges: tuple[float, ...] = ()  # inner edges (m/s) of the speed bins; () = cells only
    # how a sample's causal speed is measured (:func:`causal_speeds`): over the last chord of at
    # least this many metres; None: over the last SPEED_WINDOW seconds (files written before chords)
    speed_chord: float | None = None
    # and, when set, as the least-squares slope over at least this share of the time since the
    # reach's first sample (files written before it: None, the chord's two-point difference)
    speed_share: float | None = None
    actions: tuple[tuple[str, int, int], ...] = field(default=ACTION_SETS["mitra5"])

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=float).reshape(3))
        object.__setattr__(self, "lateral", _unit(self.lateral, "lateral axis"))
        object.__setattr__(self, "forward", _unit(self.forward, "forward axis"))
        if abs(float(self.lateral @ self.forward)) > 1e-9:
            raise ValueError("lateral and forward axes must be orthogonal")
        nu, nv = (int(n) for n in self.shape)
        if nu < 2 or nv < 2:
            raise ValueError(f"grid shape must be at least 2 x 2, got {self.shape}")
        object.__setattr__(self, "shape", (nu, nv))
        wu, wv = (float(w) for w in self.extent)
        if not (np.isfinite(wu) and np.isfinite(wv) and wu > 0 and wv > 0):
            raise ValueError(f"grid extent must be positive, got {self.extent}")
        object.__setattr__(self, "extent", (wu, wv))
        if self.action_set not in ACTION_SETS:
            raise ValueError(f"unknown action set {self.action_set!r}; choose one of {sorted(ACTION_SETS)}")
        object.__setattr__(self, "actions", ACTION_SETS[self.action_set])
        edges = tuple(float(e) for e in self.speed_edges)
        if any(not math.isfinite(e) or e <= 0 for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
            raise ValueError(f"speed edges must be positive and increasing, got {list(edges)}")
        object.__setattr__(self, "speed_edges", edges)
        if self.speed_chord is not None:
            chord = float(self.speed_chord)
            if not (math.isfinite(chord) and chord > 0):
                raise ValueError(f"speed chord must be a positive length in metres, got {self.speed_chord!r}")
            object.__setattr__(self, "speed_chord", chord)
        if self.speed_share is not None:
            share = float(self.speed_share)
            if not (math.isfinite(share) and 0 < share <= 1):
                raise ValueError(f"speed share must be a share of the reach's time in (0, 1], got {self.speed_share!r}")
            object.__setattr__(self, "speed_share", share)
        object.__setattr__(self, "_normal", np.cross(self.lateral, self.forward))
        object.__setattr__(self, "_scalars", (tuple(self.origin.tolist()), tuple(self.lateral.tolist()),
                                              tuple(self.forward.tolist())))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_data(
        cls,
        points: np.ndarray,
        displacement: np.ndarray,
        *,
        resolution: tuple[int, int] = (30, 30),
        extent: tuple[float, float] | None = None,
        plane: str = "auto",
        forward: str = "auto",
        action_set: str = "mitra5",
        speed_edges: tuple[float, ...] = (),
        speed_chord: float | None = None,
        speed_share: float | None = None,
        cell_size: float = 0.0,
        margin: float = 0.05,
        plane_points: np.ndarray | None = None,
        max_side: int = 60,
    ) -> "GridSpec":
        """Lay a grid over ``points`` (hand samples and goals, (N, 3)).

        ``plane`` names two world axes spanning the workspace plane, or ``"auto"``: the plane of
        the two principal directions of ``plane_points`` (the hand samples; ``points`` when
        None), whose normal is the direction of least variance (PCA). ``forward`` is ``"auto"``
        (the in-plane direction of ``displacement``, the mean start-to-end vector of the reaches)
        or a signed world axis such as ``"+y"``. ``extent`` in metres (Mitra: 0.6 x 0.6) centred
        on the bounding box of ``points``, or None to fit it: the bounding box plus ``margin``
        metres on every side, so nothing the grid was fitted to is clamped. ``cell_size`` (m,
        square cells) sets the shape from the fitted extent, with cells enlarged so that no side
        has more than ``max_side``; 0 keeps ``resolution`` cells.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise ValueError("points must be finite")
        if plane == "auto":
            cloud = pts if plane_points is None else np.asarray(plane_points, dtype=float).reshape(-1, 3)
            if len(cloud) < 3 or not np.all(np.isfinite(cloud)):
                raise ValueError("a fitted plane needs at least three finite points")
            _, sv, vt = np.linalg.svd(cloud - cloud.mean(axis=0), full_matrices=False)
            if sv[1] < 1e-9 * max(sv[0], 1e-300):
                raise ValueError("cannot fit a plane: the points lie on a line")
            normal = vt[2]
            # a sign convention, so the same data always give the same grid: the normal points
            # up (world +z) when it has an up component, else along its largest component
            ref = 2 if abs(normal[2]) > 0.1 else int(np.argmax(np.abs(normal)))
            normal = normal * (1.0 if normal[ref] > 0 else -1.0)
            axes = "auto"
        else:
            if len(plane) != 2 or plane[0] == plane[1] or any(c not in _AXES for c in plane):
                raise ValueError(f"plane must be 'auto' or name two distinct world axes such as 'xy', got {plane!r}")
            normal = np.cross(_AXES[plane[0]], _AXES[plane[1]])
            axes = plane
        if forward == "auto":
            d = np.asarray(displacement, dtype=float).reshape(3)
            d = d - (d @ normal) * normal
            if np.linalg.norm(d) < 1e-9:
                raise ValueError("cannot infer the forward direction: reaches have no in-plane displacement")
            fwd = d / np.linalg.norm(d)
        else:
            if axes == "auto" or len(forward) != 2 or forward[0] not in "+-" or forward[1] not in axes:
                raise ValueError(f"forward must be 'auto' or a signed in-plane axis of a named plane, got {forward!r}")
            fwd = _AXES[forward[1]] * (1.0 if forward[0] == "+" else -1.0)
        lateral = np.cross(fwd, normal)  # right-handed: facing forward with the normal up
        cu, cv = pts @ lateral, pts @ fwd
        lo = np.array([cu.min(), cv.min()])
        hi = np.array([cu.max(), cv.max()])
        nu, nv = (int(n) for n in resolution)
        if extent is None:
            if not margin >= 0:
                raise ValueError(f"margin must be non-negative, got {margin}")
            span = np.maximum(hi - lo, 1e-3) + 2.0 * margin
            if cell_size > 0:
                # cells grow where the workspace is large (a room walked through), so that a
                # side never exceeds max_side cells
                cell = max(float(cell_size), float(span.max()) / max_side)
                nu, nv = (int(n) for n in np.maximum(np.ceil(span / cell - 1e-9), 2))
                ext = np.array([nu, nv]) * cell
            else:
                ext = span
        else:
            ext = np.asarray(extent, dtype=float)
        corner = (lo + hi) / 2.0 - ext / 2.0
        mean_normal = float(np.mean(pts @ normal))
        origin = corner[0] * lateral + corner[1] * fwd + mean_normal * normal
        return cls(origin, lateral, fwd, (nu, nv), (float(ext[0]), float(ext[1])), action_set, speed_edges, speed_chord,
                   speed_share)

    def outside_fraction(self, positions: np.ndarray) -> float:
        """Share of ``positions`` whose projection falls outside the grid (and would be clamped)."""
        uv = self.plane_coords(positions)
        return float(np.mean((uv < 0).any(axis=1) | (uv >= np.array(self.extent)).any(axis=1)))

    def to_dict(self) -> dict:
        return {
            "origin": self.origin.tolist(),
            "lateral": self.lateral.tolist(),
            "forward": self.forward.tolist(),
            "shape": list(self.shape),
            "extent": list(self.extent),
            "actions": self.action_set,
            "speed_edges": list(self.speed_edges),
            **({} if self.speed_chord is None else {"speed_chord": self.speed_chord}),
            **({} if self.speed_share is None else {"speed_share": self.speed_share}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "GridSpec":
        if not isinstance(d, dict):
            raise ValueError("grid: expected an object")
        missing = {"origin", "lateral", "forward", "shape", "extent", "actions"} - set(d)
        if missing:
            raise ValueError(f"grid: missing keys {sorted(missing)}")
        for key in ("origin", "lateral", "forward"):
            v = d[key]
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise ValueError(f"grid.{key}: expected a list of 3 numbers")
        if not (isinstance(d["shape"], list) and len(d["shape"]) == 2 and all(isinstance(n, int) and not isinstance(n, bool) for n in d["shape"])):
            raise ValueError("grid.shape: expected [n_lateral, n_forward] integers")
        if not (isinstance(d["extent"], list) and len(d["extent"]) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in d["extent"])):
            raise ValueError("grid.extent: expected [metres, metres]")
        if not isinstance(d["actions"], str):
            raise ValueError("grid.actions: expected an action-set name")
        edges = d.get("speed_edges", [])
        if not (isinstance(edges, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in edges)):
            raise ValueError("grid.speed_edges: expected a list of numbers")
        chord = d.get("speed_chord")
        if chord is not None and (not isinstance(chord, (int, float)) or isinstance(chord, bool)):
            raise ValueError("grid.speed_chord: expected a length in metres")
        share = d.get("speed_share")
        if share is not None and (not isinstance(share, (int, float)) or isinstance(share, bool)):
            raise ValueError("grid.speed_share: expected a share of the reach's time")
        try:
            return cls(np.array(d["origin"], float), np.array(d["lateral"], float), np.array(d["forward"], float),
                       tuple(d["shape"]), tuple(d["extent"]), d["actions"], tuple(edges), chord, share)
        except ValueError as exc:
            raise ValueError(f"grid: {exc}") from None

    # ------------------------------------------------------------------ geometry
    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal of the grid plane, ``lateral x forward``."""
        return self._normal

    @property
    def n_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def n_speeds(self) -> int:
        """Speed bins of the state (1: the state is the cell alone, as in Mitra)."""
        return len(self.speed_edges) + 1

    @property
    def n_states(self) -> int:
        """MDP states: ``state = speed_bin * n_cells + cell``."""
        return self.n_cells * self.n_speeds

    @property
    def n_moves(self) -> int:
        return len(self.actions)

    @property
    def n_actions(self) -> int:
        """MDP actions: a move, and with speed bins also a bin change of -1, 0 or +1
        (``action = move * 3 + change + 1``)."""
        return self.n_moves * (3 if self.n_speeds > 1 else 1)

    def speed_bins(self, speeds: np.ndarray) -> np.ndarray:
        return np.searchsorted(np.asarray(self.speed_edges), np.asarray(speeds, dtype=float), side="right")

    @property
    def cell_size(self) -> tuple[float, float]:
        return (self.extent[0] / self.shape[0], self.extent[1] / self.shape[1])

    @property
    def forward_only(self) -> bool:
        """True when no action moves backward (towards the user), as in Mitra's action set."""
        return all(dv >= 0 for _, _, dv in self.actions)

    @property
    def offset_list(self) -> list[tuple[int, int]]:
        return [(du, dv) for _, du, dv in self.actions]

    @property
    def action_offsets(self) -> np.ndarray:
        return np.array([(du, dv) for _, du, dv in self.actions], dtype=int)

    def plane_coords(self, positions: np.ndarray) -> np.ndarray:
        """(N, 2) coordinates in metres along (lateral, forward) from the grid corner.

        Written as explicit products and sums (not a matrix product) so that it rounds exactly
        as the scalar :meth:`cell_of` does: batch and incremental walks see the same cells."""
        p = np.asarray(positions, dtype=float).reshape(-1, 3) - self.origin
        lat, fwd = self.lateral, self.forward
        u = p[:, 0] * lat[0] + p[:, 1] * lat[1] + p[:, 2] * lat[2]
        v = p[:, 0] * fwd[0] + p[:, 1] * fwd[1] + p[:, 2] * fwd[2]
        return np.stack([u, v], axis=1)

    def cell_indices(self, positions: np.ndarray) -> np.ndarray:
        """(N, 2) integer (lateral, forward) cell indices, clamped to the grid."""
        uv = self.plane_coords(positions)
        idx = np.floor(uv / np.array(self.cell_size)).astype(int)
        return np.clip(idx, 0, np.array(self.shape) - 1)

    def uv_of(self, position) -> tuple[float, float]:
        """Plane coordinates of one position in plain floats (same rounding as :meth:`plane_coords`)."""
        o, lat, fwd = self._scalars
        d0, d1, d2 = float(position[0]) - o[0], float(position[1]) - o[1], float(position[2]) - o[2]
        return d0 * lat[0] + d1 * lat[1] + d2 * lat[2], d0 * fwd[0] + d1 * fwd[1] + d2 * fwd[2]

    def cell_of(self, position) -> tuple[int, int]:
        """The (i, j) cell of one position, in plain floats: the per-sample path, where numpy's
        call overhead would cost more than the arithmetic (same rounding as :meth:`cell_indices`)."""
        return self.cell_of_uv(*self.uv_of(position))

    def cell_of_uv(self, u: float, v: float) -> tuple[int, int]:
        du, dv = self.cell_size
        i = min(max(math.floor(u / du), 0), self.shape[0] - 1)
        j = min(max(math.floor(v / dv), 0), self.shape[1] - 1)
        return i, j

    def to_states(self, positions: np.ndarray) -> np.ndarray:
        """Cell index ``j * n_lateral + i`` of each position (the state at speed bin 0)."""
        ij = self.cell_indices(positions)
        return ij[:, 1] * self.shape[0] + ij[:, 0]

    def state_ij(self, states: np.ndarray) -> np.ndarray:
        """(lateral, forward) cell indices of states (any speed bin)."""
        s = np.asarray(states, dtype=int) % self.n_cells
        return np.stack([s % self.shape[0], s // self.shape[0]], axis=-1)

    def centres_uv(self) -> np.ndarray:
        """(C, 2) plane coordinates of the cell centres, in cell order."""
        du, dv = self.cell_size
        i, j = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="xy")
        return np.stack([(i.ravel() + 0.5) * du, (j.ravel() + 0.5) * dv], axis=1)

    def centres(self, states: np.ndarray | None = None) -> np.ndarray:
        """World positions (on the plane) of cell centres, (S, 3) or for the given states."""
        uv = self.centres_uv() if states is None else self.centres_uv()[np.asarray(states, dtype=int) % self.n_cells]
        return self.origin + uv[:, :1] * self.lateral + uv[:, 1:] * self.forward

    def transitions(self) -> tuple[np.ndarray, np.ndarray]:
        """``next_state`` (S, A) and ``valid`` (S, A); an invalid move stays put and is masked.

        With speed bins, action ``move * 3 + change + 1`` makes the cell move and changes the
        speed bin by ``change`` in {-1, 0, +1}, staying within the bins."""
        nu, nv = self.shape
        C, B = self.n_cells, self.n_speeds
        ij = self.state_ij(np.arange(C))  # (C, 2)
        target = ij[:, None, :] + self.action_offsets[None, :, :]  # (C, M, 2)
        valid = (target[..., 0] >= 0) & (target[..., 0] < nu) & (target[..., 1] >= 0) & (target[..., 1] < nv)
        nxt = target[..., 1] * nu + target[..., 0]
        nxt = np.where(valid, nxt, np.arange(C)[:, None])
        if B == 1:
            return nxt, valid
        new_bin = np.arange(B)[:, None] + np.array([-1, 0, 1])[None, :]  # (B, 3)
        bin_ok = (new_bin >= 0) & (new_bin < B)
        full_next = np.clip(new_bin, 0, B - 1)[:, None, None, :] * C + nxt[None, :, :, None]  # (B, C, M, 3)
        full_valid = bin_ok[:, None, None, :] & valid[None, :, :, None]
        states = np.arange(B * C).reshape(B, C)[:, :, None, None]
        full_next = np.where(full_valid, full_next, states)
        return full_next.reshape(B * C, -1), full_valid.reshape(B * C, -1)

    def goal_mask(self, goal_positions: np.ndarray, radius: float = 1.0) -> np.ndarray:
        """(G, S) absorbing goal regions: cells whose centre lies within ``radius`` cells of the
        goal's projection, always including the goal's own (clamped) cell."""
        uv_goal = self.plane_coords(goal_positions)  # (G, 2)
        size = np.array(self.cell_size)
        d = (self.centres_uv()[None, :, :] - uv_goal[:, None, :]) / size  # over cells
        mask = np.sum(d * d, axis=-1) <= radius * radius
        mask[np.arange(len(uv_goal)), self.to_states(goal_positions)] = True
        return np.tile(mask, (1, self.n_speeds))  # the region is absorbing at every speed


# ---------------------------------------------------------------------- paths of cells
def fill_steps(spec: GridSpec, start: tuple[int, int], target: tuple[int, int]) -> list[tuple[int, int]]:
    """Allowed actions leading from cell ``start`` towards cell ``target`` (both (i, j)).

    Rule: repeatedly take the allowed action that brings the cell nearest (Euclidean, in cells) to
    the target, ties to the first action of the set; stop at the target. Each step must strictly
    reduce the distance; when none does (a target behind a forward-only agent) the remaining
    jump is dropped, the documented fallback. Returns ``[(state, action), ...]``.

    Plain Python over the (at most eight) actions: this runs per hand sample, and a numpy call
    costs more than the whole loop."""
    nu, nv = spec.shape
    offsets = spec.offset_list
    i, j = start
    ti, tj = target
    steps: list[tuple[int, int]] = []
    while (i, j) != (ti, tj):
        here = (i - ti) ** 2 + (j - tj) ** 2
        best, best_a = here, -1
        for a, (du, dv) in enumerate(offsets):
            ni, nj = i + du, j + dv
            if 0 <= ni < nu and 0 <= nj < nv:
                dist = (ni - ti) ** 2 + (nj - tj) ** 2
                if dist < best:
                    best, best_a = dist, a
        if best_a < 0:
            break
        steps.append((j * nu + i, best_a))
        i, j = i + offsets[best_a][0], j + offsets[best_a][1]
    return steps


#: Seconds of past samples over which a grid without a speed chord measures the causal speed.
SPEED_WINDOW = 0.1
#: Metres of the chord over which a grid's causal speed is measured by default (chosen on a
#: validation person of the synthetic handover scene, resampled at three tempos: README).
SPEED_CHORD = 0.04
#: Samples at most that a chord reaches back: a hand at rest never spans the chord, and its
#: speed is then measured over this many samples instead of over its whole rest. A share window
#: (:data:`SPEED_SHARE`) is bounded by as many.
SPEED_CHORD_SAMPLES = 32
#: Share of the time since the reach's first sample that a grid's causal speed spans at least,
#: as a least-squares slope, by default (chosen on twelve validation people of the synthetic
#: handover at three tempos: README, "Grid MaxEnt IRL and MEDIRL").
SPEED_SHARE = 0.25


@dataclass
class CellPath:
    """A hand trajectory as an MDP walk: ``states`` c_0..c_m, ``actions`` a_0..a_{m-1}, and for
    every hand sample the number of steps taken once that sample was seen (``steps_at``, (T,))."""

    states: np.ndarray
    actions: np.ndarray
    steps_at: np.ndarray


def slope_speed(m: int, st: float, stt: float, su: float, sv: float, stu: float, stv: float) -> float:
    """``|(du/dt, dv/dt)|`` of the least-squares line through ``m`` plane samples, from their sums
    ``sum t, sum t^2, sum u, sum v, sum t u, sum t v`` (times and positions measured from the
    reach's first sample, so the sums stay small): ``|S_tu, S_tv| / S_tt`` with the centred
    ``S_xy = sum x y - sum x sum y / m``; with two samples, their difference quotient. The one
    formula the batch (:func:`causal_speeds`) and the stream (:class:`CellTracker`) share, over
    sums both accumulate in the same order, so that they agree to the last bit."""
    if m < 2:
        return 0.0
    var = stt - st * st / m
    if not var > 0:
        return 0.0
    return math.hypot(stu - st * su / m, stv - st * sv / m) / var


_SAMPLE_TIME = operator.itemgetter(0)  # a history entry's time, the key its bisection reads


def _chord_references(uv: np.ndarray, chord: float) -> np.ndarray:
    """(T,) per sample the latest earlier sample at least ``chord`` metres away in the plane among
    the :data:`SPEED_CHORD_SAMPLES` before it, else the oldest of them (0 for the first)."""
    n = len(uv)
    index = np.arange(n)
    ref = index - SPEED_CHORD_SAMPLES  # no earlier sample a chord away: the oldest looked at
    open_ = index > 0
    for lag in range(1, SPEED_CHORD_SAMPLES + 1):  # nearest first: the latest sample wins
        back = index - lag
        far = open_ & (back >= 0)
        far[far] = np.hypot(*(uv[far] - uv[back[far]]).T) >= chord
        ref[far] = back[far]
        open_ &= ~far
        if not open_.any():
            break
    return np.maximum(ref, 0)


def causal_speeds(spec: GridSpec, times: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(T,) in-plane speed of each sample, from it and earlier samples only; 0 for the first.
    A streaming tracker computes the same values (:class:`CellTracker`).

    With ``spec.speed_chord`` = c the window reaches back to the latest earlier sample at least c
    metres away in the plane, looking back at most :data:`SPEED_CHORD_SAMPLES` samples (the
    oldest of them when none is that far), and the speed is the displacement from it over the
    time between them. With ``spec.speed_share`` = h as well, the window also holds every sample
    of the last h of the time since the reach's first sample, ``t_j >= t - h (t - t_0)``
    (whichever of the two reaches further back, at most :data:`SPEED_CHORD_SAMPLES` samples), and
    the speed is the magnitude of the least-squares slope of the plane positions against time
    over the window (:func:`slope_speed`). Either way a reach played s times as slowly keeps its
    windows' samples and every speed divides by s, so the pace-free ratio of the speed term
    (:func:`~.mitra_features.speed_ratios`) is the same at every tempo; the chord averages the
    tracker's jitter over a few centimetres, and the share over as many samples as a share of
    the reach holds, which a slow reach has more of. Without a chord or share the reference is
    the oldest sample at most :data:`SPEED_WINDOW` seconds older (at least the previous one): a
    fixed time covers a different share of a quick and of a slow reach."""
    t = np.asarray(times, dtype=float)
    uv = spec.plane_coords(positions)
    n = len(t)
    index = np.arange(n)
    if spec.speed_share is not None:
        start = np.searchsorted(t, t - spec.speed_share * (t - t[0]), side="left")
        if spec.speed_chord is not None:
            start = np.minimum(start, _chord_references(uv, spec.speed_chord))
        start = np.maximum(np.minimum(start, index - 1), np.maximum(index - SPEED_CHORD_SAMPLES, 0))
        # running sums from the reach's first sample, row k before sample k (the stream's order)
        tau, du, dv = t - t[0], uv[:, 0] - uv[0, 0], uv[:, 1] - uv[0, 1]
        terms = np.column_stack([tau, tau * tau, du, dv, tau * du, tau * dv])
        before = np.vstack([np.zeros((1, 6)), np.cumsum(terms, axis=0)])
        speed = np.zeros(n)
        for i in range(1, n):
            a = int(start[i])
            speed[i] = slope_speed(i + 1 - a, *(before[i + 1] - before[a]).tolist())
        return speed
    if spec.speed_chord is None:
        ref = np.minimum(np.searchsorted(t, t - SPEED_WINDOW, side="left"), index - 1)
    else:
        ref = _chord_references(uv, spec.speed_chord)
    ref = np.maximum(ref, 0)
    du, dv = uv[:, 0] - uv[ref, 0], uv[:, 1] - uv[ref, 1]
    dt = t - t[ref]
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.where(dt > 0, np.sqrt(du * du + dv * dv) / dt, 0.0)
    speed[0] = 0.0
    return speed


class CellTracker:
    """Incremental positions -> MDP walk, the one implementation of the trajectory rule.

    Rule: the sample's cell is the clamped cell of its projection; under a forward-only action
    set its forward index is replaced by the largest reached so far (backward motion is hand
    jitter the agent cannot express); consecutive duplicates are collapsed; a jump to a
    non-adjacent cell is filled by :func:`fill_steps`. With speed bins, the sample's bin comes
    from its causal speed (:func:`causal_speeds`); each cell step moves the walk's bin one bin
    towards the bin of the sample that caused it (larger changes are spread over the following
    steps); a speed change without a cell change waits for the next cell step.
    """

    def __init__(self, spec: GridSpec, track_speed: bool = False):
        self.spec = spec
        self._chord = spec.speed_chord
        self._share = spec.speed_share
        self.track_speed = track_speed  # keep ``speed`` (the last sample's causal speed) up to date
        self._forward_only = spec.forward_only
        self._offsets = spec.offset_list
        self._binned = spec.n_speeds > 1
        self._edges = list(spec.speed_edges)
        self.reset()

    def reset(self) -> None:
        self.cell: tuple[int, int] | None = None
        self.max_forward = -1
        self.bin = 0
        self.speed = 0.0
        self.uv = (0.0, 0.0)
        self._first = None  # (t, u, v) of the reach's first sample: a share window's origin
        self._sums = (0.0,) * 6  # a share window's running sums (slope_speed) up to the newest sample
        # (t, u, v) of the samples the next speed may reach back to, newest last; with a share
        # window also the running sums before each (``_share_speed``)
        self._history: deque[tuple] = deque(
            maxlen=None if self._chord is None and self._share is None else SPEED_CHORD_SAMPLES)

    def _causal_speed(self, t, u: float, v: float) -> float:
        """:func:`causal_speeds` of one more sample, in plain floats."""
        if t is None:
            raise ValueError("sample times are needed for the hand's speed")
        t = float(t)
        hist = self._history
        if self._share is not None:
            return self._share_speed(t, u, v)
        if self._chord is None:
            while len(hist) > 1 and hist[0][0] < t - SPEED_WINDOW:
                hist.popleft()
        ref = None
        if hist:  # the oldest kept (a chord's deque bounds how old), or the latest a chord away
            ref = hist[0 if self._chord is None else self._chord_index(u, v)]
        if ref is not None:
            t0, u0, v0 = ref
            du, dv = u - u0, v - v0
            speed = math.sqrt(du * du + dv * dv) / (t - t0) if t > t0 else 0.0
        else:
            speed = 0.0
        hist.append((t, u, v))
        return speed

    def _chord_index(self, u: float, v: float) -> int:
        """Index in ``_history`` of the latest sample at least a chord away, else 0 (the oldest kept)."""
        hist, chord = self._history, self._chord
        for k in range(len(hist) - 1, -1, -1):
            if math.hypot(u - hist[k][1], v - hist[k][2]) >= chord:
                return k
        return 0

    def _share_speed(self, t: float, u: float, v: float) -> float:
        """:func:`causal_speeds` with a share window, of one more sample: the same window, the
        same running sums, the same :func:`slope_speed`. ``_history`` holds ``(t, u, v, sums
        before that sample)``."""
        hist = self._history
        if self._first is None:
            self._first = (t, u, v)
        t0, u0, v0 = self._first
        before = self._sums
        tau, du, dv = t - t0, u - u0, v - v0  # the terms of causal_speeds' running sums, in its order
        after = (before[0] + tau, before[1] + tau * tau, before[2] + du, before[3] + dv,
                 before[4] + tau * du, before[5] + tau * dv)
        speed = 0.0
        if hist:
            threshold = t - self._share * (t - t0)
            start = bisect.bisect_left(hist, threshold, key=_SAMPLE_TIME)  # the first that recent
            if self._chord is not None:  # back to the chord's reference when that is older
                start = min(start, self._chord_index(u, v))
            start = min(start, len(hist) - 1)
            b = hist[start][3]
            speed = slope_speed(len(hist) + 1 - start, after[0] - b[0], after[1] - b[1], after[2] - b[2],
                                after[3] - b[3], after[4] - b[4], after[5] - b[5])
        hist.append((t, u, v, before))
        self._sums = after
        return speed

    def push(self, position, t: float | None = None) -> list[tuple[int, int]]:
        """Steps ``[(state, action), ...]`` caused by one new hand sample at time ``t`` (empty if
        none); ``t`` is needed only with speed bins."""
        u, v = self.spec.uv_of(position)
        i, j = self.spec.cell_of_uv(u, v)
        self.uv = (u, v)
        target_bin = 0
        if self._binned or self.track_speed:
            self.speed = self._causal_speed(t, u, v)
            if self._binned:
                target_bin = bisect.bisect_right(self._edges, self.speed)
        return self.advance(i, j, target_bin)

    def advance(self, i: int, j: int, target_bin: int = 0) -> list[tuple[int, int]]:
        """Steps towards cell (i, j) and speed bin ``target_bin`` (the rule above)."""
        if self._forward_only:
            self.max_forward = max(self.max_forward, j)
            j = self.max_forward
        if self.cell is None:
            self.cell = (i, j)
            self.bin = target_bin
            return []
        if (i, j) == self.cell:
            return []
        moves = fill_steps(self.spec, self.cell, (i, j))
        if not moves:
            return []
        nu = self.spec.shape[0]
        s, a = moves[-1]
        du, dv = self._offsets[a]
        self.cell = (s % nu + du, s // nu + dv)
        if not self._binned:
            return moves
        C = self.spec.n_cells
        steps = []
        for cell, move in moves:
            change = (target_bin > self.bin) - (target_bin < self.bin)
            steps.append((self.bin * C + cell, move * 3 + change + 1))
            self.bin += change
        return steps

    @property
    def state(self) -> int | None:
        if self.cell is None:
            return None
        return self.bin * self.spec.n_cells + self.cell[1] * self.spec.shape[0] + self.cell[0]


def trajectory_to_cells(spec: GridSpec, positions: np.ndarray, times: np.ndarray | None = None) -> CellPath:
    """The MDP walk of a whole trajectory (see :class:`CellTracker` for the rule); ``times``
    are needed only with speed bins."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(positions) == 0:
        raise ValueError("a trajectory needs at least one sample")
    tracker = CellTracker(spec)
    ij = spec.cell_indices(positions)
    if spec.n_speeds > 1:
        if times is None or len(times) != len(positions):
            raise ValueError("a speed-binned grid needs one sample time per position")
        bins = spec.speed_bins(causal_speeds(spec, times, positions))
    else:
        bins = np.zeros(len(positions), dtype=int)
    if spec.forward_only:
        ij[:, 1] = np.maximum.accumulate(ij[:, 1])
    # only samples that change cell can cause steps: the others need no call to the tracker
    change = np.flatnonzero(np.any(ij[1:] != ij[:-1], axis=1)) + 1
    tracker.advance(int(ij[0, 0]), int(ij[0, 1]), int(bins[0]))
    walk: list[int] = [tracker.state]
    actions: list[int] = []
    steps_at = np.zeros(len(positions), dtype=int)
    for n in change:
        steps = tracker.advance(int(ij[n, 0]), int(ij[n, 1]), int(bins[n]))
        if steps:
            actions.extend(a for _, a in steps)
            walk.extend([s for s, _ in steps[1:]] + [tracker.state])
        steps_at[n] = len(actions)
    steps_at = np.maximum.accumulate(steps_at)
    return CellPath(np.array(walk, dtype=int), np.array(actions, dtype=int), steps_at)


# ---------------------------------------------------------------------- soft value iteration
def soft_value_iteration(
    rewards: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, valid: np.ndarray, horizon: int
) -> np.ndarray:
    """Soft values ``V[k, g, s]`` for time-to-go k = 0..horizon (Mitra eq. 6-7, log space).

    ``rewards`` (G, S) state rewards on arrival; ``goal_mask`` (G, S) absorbing regions;
    ``next_state``/``valid`` (S, A) from :meth:`GridSpec.transitions`. Vectorised over goals,
    states and actions: one gather and one ``logsumexp`` per time step.
    """
    rewards = np.asarray(rewards, dtype=float)
    G, S = rewards.shape
    if goal_mask.shape != (G, S):
        raise ValueError(f"goal_mask must be {(G, S)}, got {goal_mask.shape}")
    if not np.all(np.isfinite(rewards)):
        raise ValueError("rewards must be finite")
    if horizon < 1:
        raise ValueError("horizon must be at least 1")
    A = next_state.shape[1]
    V = np.empty((horizon + 1, G, S))
    V[0] = np.where(goal_mask, 0.0, -np.inf)
    # action-major (G, A, S) layout: numpy reduces over a short middle axis far faster than
    # over a short last one
    next_t = np.ascontiguousarray(next_state.T)
    r_next = rewards[:, next_t] + np.where(valid.T, 0.0, -np.inf)[None]  # fixed over k
    # V_{k-1}(s') for every (g, a, s) as one flat gather into one buffer, and the step's
    # logsumexp in place (15-20% faster than a new array per operation)
    gather = (np.arange(G)[:, None, None] * S + next_t[None]).ravel()
    Q = np.empty((G, A, S))
    for k in range(1, horizon + 1):
        np.take(V[k - 1].ravel(), gather, out=Q.reshape(-1))
        Q += r_next  # Mitra eq. 7
        logsumexp(Q, axis=1, out=V[k], overwrite_input=True)  # Mitra eq. 6
        V[k][goal_mask] = 0.0  # absorbing goal
    return V


def log_policy(
    V: np.ndarray, rewards: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """``log pi[k, g, s, a]`` for k = 0..K (Mitra eq. 5); ``-inf`` where an action is not
    admissible; rows of absorbing and dead states are all ``-inf`` (k = 0 is all ``-inf``)."""
    K = V.shape[0] - 1
    G, S = rewards.shape
    A = next_state.shape[1]
    out = np.full((K + 1, G, S, A), -np.inf)
    r_next = rewards[:, next_state]
    dead = ~np.isfinite(V) | goal_mask[None]  # (K+1, G, S)
    with np.errstate(invalid="ignore"):
        for k in range(1, K + 1):
            Q = r_next + V[k - 1][:, next_state]
            Q[:, ~valid] = -np.inf
            lp = Q - V[k][:, :, None]
            lp[dead[k]] = -np.inf
            out[k] = lp
    return out


def policy(V: np.ndarray, rewards: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """MaxEnt policy ``pi[k, g, s, a] = exp(Q_k - V_k)`` (Mitra eq. 5).

    Probabilities below 1e-300 are set to 0: subnormal floats would make every later product
    (visitation, back-propagation) orders of magnitude slower for no measurable change."""
    lp = log_policy(V, rewards, goal_mask, next_state, valid)
    with np.errstate(under="ignore"):
        pi = np.exp(lp)
    pi[lp < -690.0] = 0.0
    return pi


def expected_arrivals(
    pi: np.ndarray, next_state: np.ndarray, sources: np.ndarray, goal_mask: np.ndarray
) -> np.ndarray:
    """Expected arrival counts (G, S) of walks released by signed ``sources`` (K+1, G, S).

    A mass ``w`` placed at step ``t`` in state ``s`` starts a walk at time-to-go ``K - t`` that
    follows ``pi`` until it is absorbed; each later arrival in ``x`` adds ``w`` to ``out[g, x]``
    (the absorbing entry counts once). By linearity one forward pass serves any signed sum of
    starts, which is what the gradients of Mitra eq. 4 and Gaurav Theorem 3.2 need.
    """
    K = pi.shape[0] - 1
    G, S, A = pi.shape[1:]
    flat_next = (np.arange(G)[:, None, None] * S + next_state[None, :, :]).ravel()
    D = np.zeros((G, S))
    counts = np.zeros((G, S))
    for t in range(K):
        D = D + sources[t]
        flow = D[:, :, None] * pi[K - t]  # (G, S, A); absorbed and dead rows carry nothing
        arrived = np.bincount(flat_next, weights=flow.ravel(), minlength=G * S).reshape(G, S)
        counts += arrived
        D = np.where(goal_mask, 0.0, arrived)
    return counts


def occupancy(pi: np.ndarray, next_state: np.ndarray, start: np.ndarray, goal_mask: np.ndarray) -> np.ndarray:
    """State distribution ``D[t, g, s]`` for t = 0..K of walks from ``start`` (G, S) at time-to-go
    K, absorbed mass staying in its goal cell; each step of a feasible start sums to one, so the
    total visitation equals K + 1 (the horizon plus the start)."""
    K = pi.shape[0] - 1
    G, S, A = pi.shape[1:]
    flat_next = (np.arange(G)[:, None, None] * S + next_state[None, :, :]).ravel()
    out = np.zeros((K + 1, G, S))
    moving = np.where(goal_mask, 0.0, start)
    absorbed = np.where(goal_mask, start, 0.0)
    out[0] = start
    for t in range(K):
        flow = moving[:, :, None] * pi[K - t]
        arrived = np.bincount(flat_next, weights=flow.ravel(), minlength=G * S).reshape(G, S)
        absorbed = absorbed + np.where(goal_mask, arrived, 0.0)
        moving = np.where(goal_mask, 0.0, arrived)
        out[t + 1] = moving + absorbed
    return out


def path_loglik_policy(logpi: np.ndarray, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(G,) ``sum_j log pi_{K-j}(a_j | c_j)`` for a walk observed from its start (policy product,
    Mitra eq. 8 first form); time-to-go is clamped at 1 beyond the horizon."""
    K = logpi.shape[0] - 1
    m = len(actions)
    k = np.maximum(K - np.arange(m), 1)
    return logpi[k, :, np.asarray(states[:m], dtype=int), np.asarray(actions, dtype=int)].sum(axis=0)


def path_loglik_value(V: np.ndarray, rewards: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(G,) ``sum_{i>=1} r_G(c_i) + V_{K-m}(c_m) - V_K(c_0)`` (Mitra eq. 8, value difference).

    Exact for admissible walks of at most K steps under deterministic transitions; a walk that
    enters the goal region before its last cell is impossible (``-inf``), as in the product form."""
    K = V.shape[0] - 1
    states = np.asarray(states, dtype=int)
    m = len(states) - 1
    if m > K:
        raise ValueError(f"walk of {m} steps exceeds the horizon {K}")
    goal_mask = V[0] == 0.0  # absorbing regions, where V_0 = 0
    with np.errstate(invalid="ignore"):
        out = rewards[:, states[1:]].sum(axis=1) + V[K - m, :, states[-1]] - V[K, :, states[0]]
    passes_goal = goal_mask[:, states[:-1]].any(axis=1)  # the walk would have ended earlier
    return np.where(np.isnan(out) | passes_goal, -np.inf, out)


# ---------------------------------------------------------------------- objectives and gradients
def walk_logliks(V: np.ndarray, rewards: np.ndarray, walks: list[np.ndarray], steps: np.ndarray) -> np.ndarray:
    """(N, G) ``log p(c_{0:m_n} | g)`` of the first ``steps[n]`` steps of each walk, every goal
    at once (Mitra eq. 8, value difference; Gaurav Lemma 3.1's ``-cost + log Z_t - log Z_1``).
    ``-inf`` where the prefix cannot reach goal g in time or passes through g's absorbing region
    before its last cell. Requires ``steps <= K``."""
    K = V.shape[0] - 1
    steps = np.asarray(steps, dtype=int)
    if np.any(steps > K):
        raise ValueError(f"a walk prefix exceeds the horizon {K}")
    lengths = steps + 1
    cells = np.concatenate([np.asarray(w[: m + 1], dtype=int) for w, m in zip(walks, steps)])
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    r = rewards[:, cells]  # (G, L)
    r[:, first] = 0.0  # the start's reward is not collected (sum from i = 1, Mitra eq. 8)
    summed = np.add.reduceat(r, first, axis=1)  # (G, N)
    c0, cm = cells[first], cells[first + steps]
    with np.errstate(invalid="ignore"):
        ll = summed.T + V[K - steps, :, cm] - V[K, :, c0]
    inside = (V[0][:, cells] == 0.0).astype(float)  # in goal g's absorbing region
    inside[:, first + steps] = 0.0
    passes_goal = np.add.reduceat(inside, first, axis=1).T > 0  # entered before its last cell
    return np.where(np.isnan(ll) | passes_goal, -np.inf, ll)


def loglik_gradient(
    pi: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, walks: list[np.ndarray],
    steps: np.ndarray, weights: np.ndarray,
) -> np.ndarray:
    """(G, S) gradient with respect to ``rewards`` of ``sum_{n,g} weights[n, g] log p(c_{0:m_n} | g)``.

    Gaurav Lemma 3.1 with visitation counts as features: empirical arrivals of the prefix, plus
    expected arrivals from its last state (time-to-go ``K - m``), minus expected arrivals from
    its start (time-to-go ``K``). All expectations share one forward pass (:func:`expected_arrivals`).
    """
    K = pi.shape[0] - 1
    G, S = goal_mask.shape
    steps = np.asarray(steps, dtype=int)
    weights = np.asarray(weights, dtype=float)
    lengths = steps + 1
    cells = np.concatenate([np.asarray(w[: m + 1], dtype=int) for w, m in zip(walks, steps)])
    walk_id = np.repeat(np.arange(len(walks)), lengths)
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    collected = np.ones(len(cells), bool)
    collected[first] = False
    emp_idx = (np.arange(G)[:, None] * S + cells[None, collected]).ravel()
    emp = np.bincount(emp_idx, weights=weights[walk_id[collected]].T.ravel(), minlength=G * S).reshape(G, S)
    sources = np.zeros((K + 1, G, S))
    g_idx = np.arange(G)[None, :]
    np.add.at(sources, (steps[:, None], g_idx, cells[first + steps][:, None]), weights)
    np.add.at(sources, (np.zeros_like(steps)[:, None], g_idx, cells[first][:, None]), -weights)
    grad = emp + expected_arrivals(pi, next_state, sources, goal_mask)
    grad[np.abs(grad) < 1e-300] = 0.0  # no subnormals into back-propagation (see `policy`)
    return grad


def trajectory_objective(
    rewards: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, valid: np.ndarray, horizon: int,
    walks: list[np.ndarray], goal_index: np.ndarray, with_grad: bool = True,
) -> tuple[float, np.ndarray | None]:
    """Mean trajectory log-likelihood of complete walks under their own goal and its gradient
    (G, S) with respect to the reward map: empirical minus expected state visitation
    (Mitra eq. 4, Gaurav eq. 8). Without ``with_grad`` the gradient is None and neither the
    policy nor the visitation is computed (a validation score)."""
    V = soft_value_iteration(rewards, goal_mask, next_state, valid, horizon)
    steps = np.array([len(w) - 1 for w in walks])
    N, G = len(walks), rewards.shape[0]
    ll = walk_logliks(V, rewards, walks, steps)[np.arange(N), goal_index]
    if not with_grad:
        return float(np.mean(ll)), None
    pi = policy(V, rewards, goal_mask, next_state, valid)
    onehot = np.zeros((N, G))
    onehot[np.arange(N), goal_index] = 1.0 / N
    grad = loglik_gradient(pi, goal_mask, next_state, walks, steps, onehot)
    return float(np.mean(ll)), grad


def goal_objective(
    rewards: np.ndarray, goal_mask: np.ndarray, next_state: np.ndarray, valid: np.ndarray, horizon: int,
    walks: list[np.ndarray], steps: np.ndarray, goal_index: np.ndarray, log_prior: np.ndarray | None = None,
    with_grad: bool = True,
) -> tuple[float, np.ndarray | None]:
    """Mean goal log-likelihood ``log P(g* | c_{0:m})`` of walk prefixes and its gradient (G, S)
    with respect to the reward map (Gaurav Theorem 3.2 / Algorithm 1 with visitation counts in
    place of features): weights ``onehot(g*) - P(g | c_{0:m})`` on each goal's Lemma 3.1 term.
    Posterior by Bayes (Gaurav eq. 4, Mitra eq. 2) with ``log_prior`` (G,) (uniform if None).
    Without ``with_grad`` the gradient is None (as :func:`trajectory_objective`)."""
    V = soft_value_iteration(rewards, goal_mask, next_state, valid, horizon)
    N = len(walks)
    ll = walk_logliks(V, rewards, walks, steps)
    if log_prior is not None:
        ll = ll + np.asarray(log_prior, float)[None, :]
    log_post = ll - logsumexp(ll, axis=1)[:, None]
    true_lp = log_post[np.arange(N), goal_index]
    if not np.all(np.isfinite(true_lp)):
        raise ValueError("a training prefix cannot reach its own goal within the horizon")
    if not with_grad:
        return float(np.mean(true_lp)), None
    pi = policy(V, rewards, goal_mask, next_state, valid)
    post = np.exp(log_post)
    weights = -post
    weights[np.arange(N), goal_index] += 1.0
    grad = loglik_gradient(pi, goal_mask, next_state, walks, steps, weights / N)
    return float(np.mean(true_lp)), grad
