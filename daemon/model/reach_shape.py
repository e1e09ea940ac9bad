"""A reach as a Gaussian process around a minimum-jerk plan: its moments and every prefix's likelihood.

The model of one reach from ``x_s`` to goal ``g`` with duration ``T``, at times ``t`` from its
first sample (``tau = min(t / T, 1)``):

    x(t) = x_s + S(tau) (x_a - x_s) + B(tau^w) (c D l + h u) + e(t) + n_t

- ``S(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``, Flash & Hogan's minimum-jerk profile; ``B(tau) =
  64 tau^3 (1 - tau)^3``, a smooth bump (zero velocity and acceleration at both ends) peaking at
  the warped time ``tau^w = 1/2``;
- the reach's frame (:func:`reach_frame`): ``u`` the unit up, ``l = (chord x u) / |chord x u|``
  the lateral to the right of the chord ``x_a - x_s``, ``D`` the chord's length;
- the trial's draws, Gaussian, marginalised exactly (the position is linear in them): the start
  ``x_s ~ N(x_s0, start_sd^2 I)``, the aim ``x_a ~ N(g + o, diag)`` with ``aim_sd`` across ``u``
  and ``aim_up_sd`` along it (``o = -o_s chord / D + o_l l + o_u u`` a mean offset: short of the
  goal, to its side, above it; zero in the generator), the curvature ``c ~ N(c_j, var_c_j)`` (a
  fraction of ``D``), the lift ``h ~ N(h_j, var_h_j)`` (metres); ``l`` and ``D`` are taken at the
  nominal chord ``g - x_s0``;
- motor noise (Harris & Wolpert's signal-dependent noise), per axis and independent across
  axes: ``e(t) = k int_0^t v(s) u(s) ds`` with ``v`` the planned speed and ``u`` a unit Gaussian
  process of covariance ``exp(-(s - s')^2 / (4 sigma^2))``, ``sigma = motor_smooth_s``; evaluated
  on a ``NOISE_STEP_S`` grid and linearly interpolated to the sample times;
- tracker jitter ``n_t ~ N(0, jitter^2 I)``, white.

What the reach depends on besides its goal (duration, bump warp, curvature and lift moments,
motor gain, jitter) is integrated on quadrature nodes (:class:`HabitNodes`) with log weights.

Every term is isotropic but the aim's (one spread across ``u``, another along it), the
curvature's (along ``l``) and the lift's (along ``u``), and ``l`` is orthogonal to ``u``: in the orthonormal frame ``(l, u, l x u)``
the covariance is block diagonal, one ``n x n`` block per axis (:func:`axis_moments`). So a
reach's log density is the sum of three per-axis Gaussian log densities, and one Cholesky factor
per axis and node scores every prefix at once: the leading block of a Cholesky factor is the
factor of the leading block, so ``log N(x_0:i)`` is the running sum of the whitened terms
(:func:`prefix_log_likelihood`). :func:`reach_moments` assembles the dense ``3n x 3n`` covariance
from the blocks, for tests against drawn reaches.

Pure: numpy only, no I/O. ``intentd synth`` draws its reaches from this model's plan
(:func:`minimum_jerk_profile`, :func:`smooth_bump`, :func:`reach_frame`); the generator's
posterior and the learnt reach-shape predictor score them with it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

Z_UP = np.array([0.0, 0.0, 1.0])
#: The motor noise's time grid (seconds); a smoothing of a few hundredths spans several steps.
NOISE_STEP_S = 0.01
#: Nodes scored at once (bounds the memory of the covariance stacks).
NODE_CHUNK = 128


def minimum_jerk_profile(tau: np.ndarray) -> np.ndarray:
    """Flash & Hogan's normalised minimum-jerk position profile, 0 -> 1 over tau in [0, 1]."""
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def smooth_bump(tau: np.ndarray) -> np.ndarray:
    """64 tau^3 (1 - tau)^3: peak 1 at tau = 1/2, zero velocity and acceleration at both ends."""
    return 64.0 * tau**3 * (1.0 - tau) ** 3


def reach_frame(start: np.ndarray, aim: np.ndarray, up: np.ndarray = Z_UP) -> tuple[np.ndarray, float, np.ndarray]:
    """A reach's chord ``aim - start`` (3,), its length, and the unit lateral ``chord x up``
    normalised (to the right of the direction of motion), which the lateral bump takes; for a
    chord along ``up``, a unit vector orthogonal to ``up`` (x for the default z up)."""
    chord = aim - start
    distance = float(np.linalg.norm(chord))
    lateral = np.cross(chord, up)
    norm = np.linalg.norm(lateral)
    if norm > 1e-9:
        return chord, distance, lateral / norm
    fallback = np.cross(up, [0.0, 1.0, 0.0]) if abs(up[1]) < 0.9 else np.cross(up, [0.0, 0.0, 1.0])
    return chord, distance, -fallback / np.linalg.norm(fallback)


@dataclass(frozen=True)
class HabitNodes:
    """Quadrature nodes over what a reach's model depends on besides its goal, (J,) each:
    the log weight, the duration ``T`` (s), the bump warp ``w``, the curvature's mean and variance,
    the lift's mean and variance (m, m^2), the motor noise's squared gain and the jitter's variance."""

    log_weight: np.ndarray
    duration: np.ndarray
    warp: np.ndarray
    curvature: np.ndarray
    curvature_var: np.ndarray
    lift: np.ndarray
    lift_var: np.ndarray
    motor_gain_sq: np.ndarray
    jitter_var: np.ndarray

    def __len__(self) -> int:
        return len(self.duration)

    def chunk(self, lo: int, hi: int) -> "HabitNodes":
        return HabitNodes(*(getattr(self, f.name)[lo:hi] for f in fields(self)))


@dataclass(frozen=True)
class TrialSpreads:
    """The trial's draws the nodes do not carry: the start's standard deviation (m, every axis),
    the aim's across the up axis and along it (m), the motor noise's smoothing (s) and the step
    of the grid its covariance is computed on (s; a third of the smoothing or less); and the aim's
    mean offset from the goal (m): short of it along the chord, along the lateral ``l``, along up."""

    start_sd: float
    aim_sd: float
    aim_up_sd: float
    motor_smooth_s: float
    noise_step_s: float = NOISE_STEP_S
    aim_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


def axis_moments(nodes: HabitNodes, t: np.ndarray, start: np.ndarray, goal: np.ndarray, spreads: TrialSpreads,
                 up: np.ndarray = Z_UP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reach's moments in its frame: ``frame`` (3, 3), rows ``l, u, l x u``; the world mean
    (J, n, 3); the per-axis covariances (3, J, n, n) of the position along each row of ``frame``,
    at times ``t`` (n,) from the first sample, from the nominal start ``start`` to ``goal``."""
    t = np.asarray(t, dtype=float)
    chord, distance, lateral = reach_frame(start, goal, up)
    frame = np.stack([lateral, up, np.cross(lateral, up)])
    tau = np.minimum(t[None, :] / nodes.duration[:, None], 1.0)  # (J, n)
    s = minimum_jerk_profile(tau)
    bump = smooth_bump(tau ** nodes.warp[:, None])
    bump_vector = nodes.curvature[:, None] * distance * lateral + nodes.lift[:, None] * up  # (J, 3)
    short, sideways, above = spreads.aim_offset
    aim_chord = chord * (1.0 - short / distance if distance > 0 else 1.0) + sideways * lateral + above * up
    mean = start + s[..., None] * aim_chord + bump[..., None] * bump_vector[:, None, :]  # (J, n, 3)

    def outer(v: np.ndarray, var) -> np.ndarray:
        return np.asarray(var, dtype=float).reshape(-1, 1, 1) * v[:, :, None] * v[:, None, :]

    n = len(t)
    common = outer(1.0 - s, spreads.start_sd**2) + motor_covariance(nodes, t, aim_chord, distance * lateral, up,
                                                                     spreads.motor_smooth_s, spreads.noise_step_s)
    common[:, np.arange(n), np.arange(n)] += nodes.jitter_var[:, None]
    across = outer(s, spreads.aim_sd**2)
    covs = np.stack([common + across + outer(bump, nodes.curvature_var * distance**2),
                     common + outer(s, spreads.aim_up_sd**2) + outer(bump, nodes.lift_var),
                     common + across])
    return frame, mean, covs


def reach_moments(nodes: HabitNodes, t: np.ndarray, start: np.ndarray, goal: np.ndarray, spreads: TrialSpreads,
                  up: np.ndarray = Z_UP) -> tuple[np.ndarray, np.ndarray]:
    """The hand's world mean (J, n, 3) and dense covariance (J, 3n, 3n), samples in time order
    with their x, y, z adjacent: ``Cov(x_i, x_k) = sum_a f_a f_a^T K_a[i, k]`` over the frame's
    rows ``f_a`` and the per-axis blocks ``K_a`` of :func:`axis_moments`."""
    frame, mean, covs = axis_moments(nodes, t, start, goal, spreads, up)
    nj, n = mean.shape[:2]
    dense = np.einsum("ap,aq,ajik->jipkq", frame, frame, covs).reshape(nj, 3 * n, 3 * n)
    return mean, dense


def node_log_likelihood(nodes: HabitNodes, t: np.ndarray, x: np.ndarray, start: np.ndarray, goal: np.ndarray,
                        spreads: TrialSpreads, up: np.ndarray = Z_UP) -> np.ndarray:
    """(J, n): ``log w_j + log N(x_0:i; m_j, Sigma_j)`` for every node ``j`` and prefix ``0..i``
    of the samples ``x`` (n, 3) at times ``t``."""
    frame, mean, covs = axis_moments(nodes, t, start, goal, spreads, up)
    residual = np.einsum("jnp,ap->ajn", np.asarray(x, dtype=float)[None] - mean, frame)[..., None]  # (3, J, n, 1)
    factor = np.linalg.cholesky(covs)  # (3, J, n, n)
    white = forward_substitute(factor, residual[..., 0])
    terms = (-0.5 * white**2 - np.log(np.diagonal(factor, axis1=2, axis2=3))).sum(axis=0) - 1.5 * math.log(2.0 * math.pi)
    return nodes.log_weight[:, None] + np.cumsum(terms, axis=1)


def forward_substitute(factor: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``L^-1 b`` for a stack of lower-triangular ``factor`` (..., n, n) and ``b`` (..., n): row by
    row, ``w_i = (b_i - L[i, :i] w[:i]) / L[i, i]``, O(n^2) per system where a general solve is
    O(n^3)."""
    white = np.empty_like(b)
    for i in range(b.shape[-1]):
        white[..., i] = (b[..., i] - np.einsum("...k,...k->...", factor[..., i, :i], white[..., :i])) / factor[..., i, i]
    return white


def prefix_log_likelihood(nodes: HabitNodes, t: np.ndarray, x: np.ndarray, start: np.ndarray, goal: np.ndarray,
                          spreads: TrialSpreads, up: np.ndarray = Z_UP, chunk: int = NODE_CHUNK) -> np.ndarray:
    """(n,): ``log p(x_0:i | goal) = logsumexp_j (log w_j + log N(x_0:i; m_j, Sigma_j))`` for
    every prefix, the nodes scored ``chunk`` at a time."""
    parts = [node_log_likelihood(nodes.chunk(lo, lo + chunk), t, x, start, goal, spreads, up)
             for lo in range(0, len(nodes), chunk)]
    return np.logaddexp.reduce(np.concatenate(parts, axis=0), axis=0)


class PrefixRows:
    """The (T, G) rows of a causal scorer (row i from samples 0..i alone) for the last reach
    scored, so that a prefix of it is read, not scored again: an evaluation scores each reach
    whole and then cut at each fraction, and every cut is a prefix. One reach is kept."""

    def __init__(self):
        self._seen: tuple | None = None

    def rows(self, key: tuple, t: np.ndarray, x: np.ndarray, score) -> np.ndarray:
        """``score(t, x)``'s rows, or the leading rows of the last reach's when ``key`` is the
        same and ``t``, ``x`` are its prefix; a copy either way."""
        if self._seen is not None:
            seen_key, t_seen, x_seen, rows = self._seen
            n = len(t)
            if (seen_key == key and n <= len(t_seen) and np.array_equal(t_seen[:n], t)
                    and np.array_equal(x_seen[:n], x)):
                return rows[:n].copy()
        rows = score(t, x)
        self._seen = (key, np.array(t), np.array(x), rows)
        return rows.copy()


def motor_covariance(nodes: HabitNodes, t: np.ndarray, chord: np.ndarray, lateral_span: np.ndarray, up: np.ndarray,
                     smooth_s: float, step: float = NOISE_STEP_S) -> np.ndarray:
    """(J, n, n): per axis, the covariance of the integrated motor noise at times ``t``; the
    planned speed read from the mean path ``S(tau) chord + B(tau^w) (c D l + h u)``."""
    h = step
    grid = np.arange(int(math.ceil(min(t[-1], nodes.duration.max()) / h)) + 2) * h  # (m,)
    tau = grid[None, :] / nodes.duration[:, None]
    inside = tau < 1.0
    tau = np.minimum(tau, 1.0)
    warp = nodes.warp[:, None]
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2
    y = tau**warp
    # d(tau^w)/dtau, taken as 0 at the start (the inner where keeps 0 ** (w - 1) from being evaluated)
    dy = np.where(tau > 0, warp * np.where(tau > 0, tau, 1.0) ** (warp - 1.0), 0.0)
    db = 192.0 * y**2 * (1.0 - y) ** 2 * (1.0 - 2.0 * y) * dy
    bump_vector = nodes.curvature[:, None] * lateral_span + nodes.lift[:, None] * up  # (J, 3)
    velocity = (ds[..., None] * chord + db[..., None] * bump_vector[:, None, :]) / nodes.duration[:, None, None]
    speed = np.where(inside, np.linalg.norm(velocity, axis=2), 0.0)  # no noise once arrived
    lag = grid[:, None] - grid[None, :]
    rho = np.exp(-(lag**2) / (4.0 * smooth_s**2))
    # e_i = k h sum_{q <= i} v_q u_q; grid point 0 carries no step (the path starts exactly)
    weights = h * speed
    weights[:, 0] = 0.0
    grid_cov = np.cumsum(np.cumsum(weights[:, :, None] * weights[:, None, :] * rho, axis=1), axis=2)
    grid_cov *= nodes.motor_gain_sq[:, None, None]
    # linear interpolation of e between grid points, as a tracker samples a continuous path
    position = np.minimum(np.asarray(t, dtype=float) / h, len(grid) - 1.0)
    low = np.minimum(np.floor(position).astype(int), len(grid) - 2)
    frac = position - low
    left = (1.0 - frac)[:, None] * grid_cov[:, low][:, :, low] + frac[:, None] * grid_cov[:, low + 1][:, :, low]
    right = (1.0 - frac)[:, None] * grid_cov[:, low][:, :, low + 1] + frac[:, None] * grid_cov[:, low + 1][:, :, low + 1]
    return (1.0 - frac)[None, None, :] * left + frac[None, None, :] * right
