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

    def take(self, index: np.ndarray) -> "HabitNodes":
        """The nodes at ``index`` (repeats allowed), in its order."""
        return HabitNodes(*(getattr(self, f.name)[index] for f in fields(self)))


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
    weights = motor_step_weights(nodes, grid, h, chord, lateral_span, up)
    lag = grid[:, None] - grid[None, :]
    rho = np.exp(-(lag**2) / (4.0 * smooth_s**2))
    grid_cov = np.cumsum(np.cumsum(weights[:, :, None] * weights[:, None, :] * rho, axis=1), axis=2)
    grid_cov *= nodes.motor_gain_sq[:, None, None]
    # linear interpolation of e between grid points, as a tracker samples a continuous path
    position = np.minimum(np.asarray(t, dtype=float) / h, len(grid) - 1.0)
    low = np.minimum(np.floor(position).astype(int), len(grid) - 2)
    frac = position - low
    left = (1.0 - frac)[:, None] * grid_cov[:, low][:, :, low] + frac[:, None] * grid_cov[:, low + 1][:, :, low]
    right = (1.0 - frac)[:, None] * grid_cov[:, low][:, :, low + 1] + frac[:, None] * grid_cov[:, low + 1][:, :, low + 1]
    return (1.0 - frac)[None, None, :] * left + frac[None, None, :] * right


#: Nats below its goal's best (goal, node) pair at which a pair is dropped from a stream
#: (:class:`PrefixStream`): its share of the goal's likelihood is then below e^-40, about 4e-18.
PRUNE_NATS = 40.0
#: Grid points of motor step weights a stream computes at once.
WEIGHT_CHUNK = 8


class PrefixStream:
    """:func:`prefix_log_likelihood` for every goal of a goal set, one sample at a time.

    Per sample ``n`` (times from the reach's first sample, increasing), each node ``j``, goal and
    axis ``a`` of the goal's frame, the covariance gains one row ``k = K_a[n, :n]``, ``kappa =
    K_a[n, n]``, and the Cholesky factor ``L`` of the leading block one row (the leading block of
    a Cholesky factor is the factor of the leading block)::

        l = L^-1 k,   L[n, n] = d = sqrt(kappa - l.l),   z_n = (r_n - l.z_0:n) / d
        log N(x_0:n) = log N(x_0:n-1) + sum_a (-z_n^2 / 2 - log d) - 3/2 log(2 pi)

    with ``r`` the residual from the node's mean along the axis and ``z`` the whitened residuals.
    ``L^-1`` is kept instead of ``L`` (its new row is ``[-(l^T L^-1) / d, 1 / d]``), so each
    sample costs two matrix-vector products, O(n^2) per node, goal and axis, where a batch over
    the whole prefix costs O(n^3). The motor noise's grid covariance ``C[p, q] = k^2 sum_{a <= p,
    b <= q} w_a w_b rho(a - b)`` (:func:`motor_covariance`) is read row by row from the running
    sums ``S_p[b] = sum_{a <= p} w_a rho(a - b)``: ``C[p, q] = k^2 sum_{b <= q} w_b S_p[b]``.

    What is kept is one system per (goal, node) pair. With ``prune_nats`` (by default
    :data:`PRUNE_NATS`), a pair whose log-likelihood falls that far below its goal's best pair is
    dropped for the rest of the reach (a goal's best pair never is): the reach's duration and
    warp are soon pinned down, so a handful of pairs per goal carry the reach on, and memory,
    ``3 n^2`` doubles per pair kept, stays small. ``prune_nats=None`` keeps every pair and is
    :func:`prefix_log_likelihood` to rounding (a test). Pure: numpy only.
    """

    def __init__(self, nodes: HabitNodes, spreads: TrialSpreads, up: np.ndarray, start: np.ndarray,
                 goals: np.ndarray, capacity: int = 16, prune_nats: float | None = PRUNE_NATS):
        self.nodes, self.spreads = nodes, spreads
        self.prune_nats = prune_nats
        self.up = np.asarray(up, dtype=float)
        self.start = np.asarray(start, dtype=float)
        goals = np.asarray(goals, dtype=float).reshape(-1, 3)
        n_goals, n_nodes = len(goals), len(nodes)
        self.n_goals = n_goals
        # the systems: every (goal, node) pair, goal-major (each goal's pairs stay contiguous)
        self.goal_of = np.repeat(np.arange(n_goals), n_nodes)
        self.node_of = np.tile(np.arange(n_nodes), n_goals)
        self.goal_starts = np.arange(n_goals) * n_nodes  # where each goal's pairs begin
        frames, aims, bump_vectors, spans = [], [], [], []
        short, sideways, above = spreads.aim_offset
        for g in goals:
            chord, distance, lateral = reach_frame(self.start, g, self.up)
            frames.append(np.stack([lateral, self.up, np.cross(lateral, self.up)]))
            aims.append(chord * (1.0 - short / distance if distance > 0 else 1.0) + sideways * lateral + above * self.up)
            bump_vectors.append(nodes.curvature[:, None] * distance * lateral + nodes.lift[:, None] * self.up)
            spans.append(distance)
        self.frames = np.stack(frames)[self.goal_of]  # (S, 3, 3)
        self.aims = np.stack(aims)[self.goal_of]  # (S, 3)
        self.bump_vectors = np.concatenate(bump_vectors)  # (S, 3)
        self.distances = np.asarray(spans)[self.goal_of]  # (S,)
        # the motor noise's step weights per grid point (motor_covariance), up to the longest node,
        # computed as the reach reaches them (a reach's first sample stays cheap)
        h = spreads.noise_step_s
        self.step = h
        self.grid_size = int(math.ceil(nodes.duration.max() / h)) + 2
        self.lateral_spans = np.stack([spans[i] * frames[i][0] for i in range(n_goals)])[self.goal_of]  # (S, 3)
        # (S, .) grown a chunk of grid points at a time, as the reach reaches them: filled up to weight_width
        self.weights = np.zeros((len(self.goal_of), 0))
        self.weight_width = 0
        # rho(a - b) on the grid, a function of |a - b| alone
        self.kernel = np.exp(-((np.arange(self.grid_size) * h) ** 2) / (4.0 * spreads.motor_smooth_s**2))
        self.running = np.zeros((len(self.goal_of), 0))  # S_p[:width], p = self.row_index, as wide as weights
        self.row_index, self.width = -1, 0
        self.rows: dict[int, np.ndarray] = {}  # grid rows C[p, :] (S, .) still needed
        self.n = 0
        self.inverse = np.zeros((3, len(self.goal_of), capacity, capacity))  # L^-1, leading n x n used
        self.white = np.zeros((3, len(self.goal_of), capacity))
        self.s = np.zeros((capacity, n_nodes))  # S(tau), B(tau^w) and the grid position per sample
        self.bump = np.zeros((capacity, n_nodes))
        self.low = np.zeros(capacity, dtype=int)
        self.frac = np.zeros(capacity)
        self.pair_log_likelihood = nodes.log_weight[self.node_of].copy()  # (S,)

    @property
    def pairs(self) -> int:
        """(goal, node) pairs still scored."""
        return len(self.goal_of)

    @property
    def log_likelihood(self) -> np.ndarray:
        """(G,): ``log p(x_0:n | g)`` of the samples pushed so far (0 before the first)."""
        if self.n == 0:
            return np.zeros(self.n_goals)
        best = np.maximum.reduceat(self.pair_log_likelihood, self.goal_starts)  # each goal's best pair
        return best + np.log(np.add.reduceat(np.exp(self.pair_log_likelihood - best[self.goal_of]), self.goal_starts))

    def push(self, t: float, x: np.ndarray) -> np.ndarray:
        """Absorb the sample ``x`` (3,) at ``t`` seconds from the reach's first sample; the (G,)
        log-likelihoods of the prefix up to it."""
        n = self.n
        if n == self.s.shape[0]:
            self._grow()
        nodes, spreads, j = self.nodes, self.spreads, self.node_of
        tau = np.minimum(t / nodes.duration, 1.0)
        s, bump = minimum_jerk_profile(tau), smooth_bump(tau**nodes.warp)
        position = min(t / self.step, self.grid_size - 1.0)
        low = min(int(math.floor(position)), self.grid_size - 2)
        self.s[n], self.bump[n], self.low[n], self.frac[n] = s, bump, low, position - low
        # the new row of the motor covariance (S, n + 1): C interpolated as motor_covariance does
        row_low, row_high = self._grid_row(low), self._grid_row(low + 1)
        lows, fracs = self.low[: n + 1], self.frac[: n + 1]
        f = position - low
        left = (1.0 - f) * row_low[:, lows] + f * row_high[:, lows]
        right = (1.0 - f) * row_low[:, lows + 1] + f * row_high[:, lows + 1]
        motor = (1.0 - fracs) * left + fracs * right
        s_now, s_all = s[j, None], self.s[: n + 1, j].T  # (S, 1), (S, n + 1)
        bumps = bump[j, None] * self.bump[: n + 1, j].T
        common = motor + spreads.start_sd**2 * ((1.0 - s_now) * (1.0 - s_all))
        common[:, n] += nodes.jitter_var[j]
        across = spreads.aim_sd**2 * (s_now * s_all)
        column = np.stack([common + across + (nodes.curvature_var[j] * self.distances**2)[:, None] * bumps,
                           common + spreads.aim_up_sd**2 * (s_now * s_all) + nodes.lift_var[j, None] * bumps,
                           common + across])  # (3, S, n + 1)
        mean = self.start + s_now * self.aims + bump[j, None] * self.bump_vectors  # (S, 3)
        residual = np.einsum("sp,sap->as", np.asarray(x, dtype=float)[None, :] - mean, self.frames)  # (3, S)
        inverse = self.inverse[..., :n, :n]
        projected = np.matmul(inverse, column[..., :n, None])[..., 0]  # l = L^-1 k
        pivot = column[..., n] - np.einsum("...i,...i->...", projected, projected)
        if not np.all(pivot > 0):
            raise np.linalg.LinAlgError("a reach covariance is not positive definite")
        d = np.sqrt(pivot)
        z = (residual - np.einsum("...i,...i->...", projected, self.white[..., :n])) / d
        self.white[..., n] = z
        self.inverse[..., n, :n] = -np.matmul(projected[..., None, :], inverse)[..., 0, :] / d[..., None]
        self.inverse[..., n, n] = 1.0 / d
        self.pair_log_likelihood += (-0.5 * z**2 - np.log(d)).sum(axis=0) - 1.5 * math.log(2.0 * math.pi)
        self.n = n + 1
        if self.prune_nats is not None:
            self._prune()
        return self.log_likelihood

    def _prune(self) -> None:
        """Drop the pairs ``prune_nats`` below their goal's best pair (never a goal's best)."""
        ll = self.pair_log_likelihood
        best = np.maximum.reduceat(ll, self.goal_starts)
        keep = ll >= best[self.goal_of] - self.prune_nats
        if keep.all():
            return
        for name in ("goal_of", "node_of", "frames", "aims", "lateral_spans", "bump_vectors", "distances", "weights",
                     "running", "pair_log_likelihood"):
            setattr(self, name, getattr(self, name)[keep])
        self.inverse, self.white = self.inverse[:, keep], self.white[:, keep]
        self.rows = {p: row[keep] for p, row in self.rows.items()}
        self.goal_starts = np.searchsorted(self.goal_of, np.arange(self.n_goals))  # every goal keeps its best

    def _grid_row(self, p: int) -> np.ndarray:
        """(S, p + 2): the grid covariance's row ``C[p, :p + 2]`` (the columns a sample at grid
        point ``p`` or before reads). Rows are asked for in increasing order; a row behind the
        running sums is recomputed from the start."""
        if p in self.rows:
            return self.rows[p]
        if p < self.row_index:
            self.running[:] = 0.0
            self.row_index, self.width = -1, 0
        width = self.width
        wanted = min(p + 2, self.grid_size)
        self._fill_weights(wanted)
        if p > self.row_index and width:  # S_p = S_(p') + sum_{p' < a <= p} w_a rho(a - b) on the columns kept
            steps = np.arange(self.row_index + 1, p + 1)
            self.running[:, :width] += self.weights[:, steps] @ self.kernel[np.abs(steps[:, None] - np.arange(width))]
        self.row_index = p
        if wanted > width:  # new columns: S_p[b] = sum_{a <= p} w_a rho(a - b), b in [width, wanted)
            block = self.kernel[np.abs(np.arange(p + 1)[:, None] - np.arange(width, wanted)[None, :])]
            self.running[:, width:wanted] = self.weights[:, : p + 1] @ block
            self.width = wanted
        row = np.cumsum(self.weights[:, :wanted] * self.running[:, :wanted], axis=-1)
        row *= self.nodes.motor_gain_sq[self.node_of, None]
        self.rows = {q: r for q, r in self.rows.items() if q >= p - 1}
        self.rows[p] = row
        return row

    def _fill_weights(self, width: int) -> None:
        """The motor step weights of grid points up to ``width`` at least (exclusive), filled a
        chunk ahead so that most samples compute none."""
        lo = self.weight_width
        if width <= lo:
            return
        hi = min(max(width, lo + WEIGHT_CHUNK), self.grid_size)
        grown = np.zeros((len(self.goal_of), hi - lo))
        self.weights = np.concatenate([self.weights[:, :lo], grown], axis=1)
        self.running = np.concatenate([self.running[:, :lo], grown], axis=1)
        grid = np.arange(lo, hi) * self.step
        # the speed profiles of the nodes still scored, once per node
        nodes = np.unique(self.node_of)
        profiles = speed_profiles(self.nodes.take(nodes), grid)
        where = np.searchsorted(nodes, self.node_of)
        self.weights[:, lo:hi] = motor_step_weights(self.nodes.take(self.node_of), grid, self.step, self.aims,
                                                    self.lateral_spans, self.up, tuple(a[where] for a in profiles))
        self.weight_width = hi

    def _grow(self) -> None:
        old = self.s.shape[0]
        new = 2 * old

        def padded(a: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
            pad = [(0, 0)] * a.ndim
            for axis in axes:
                pad[axis] = (0, new - old)
            return np.pad(a, pad)

        self.inverse = padded(self.inverse, (2, 3))
        self.white = padded(self.white, (2,))
        self.s, self.bump = padded(self.s, (0,)), padded(self.bump, (0,))
        self.low, self.frac = padded(self.low, (0,)), padded(self.frac, (0,))


def speed_profiles(nodes: HabitNodes, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(J, m) each, at the times ``grid``: ``dS/dtau`` of the minimum-jerk profile, ``dB(tau^w)/dtau``
    of the bump, and whether the node's reach is still under way (``tau < 1``)."""
    tau = grid[None, :] / nodes.duration[:, None]
    inside = tau < 1.0
    tau = np.minimum(tau, 1.0)
    warp = nodes.warp[:, None]
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2
    y = tau**warp
    # d(tau^w)/dtau, taken as 0 at the start (the inner where keeps 0 ** (w - 1) from being evaluated)
    dy = np.where(tau > 0, warp * np.where(tau > 0, tau, 1.0) ** (warp - 1.0), 0.0)
    return ds, 192.0 * y**2 * (1.0 - y) ** 2 * (1.0 - 2.0 * y) * dy, inside


def motor_step_weights(nodes: HabitNodes, grid: np.ndarray, step: float, chord: np.ndarray,
                       lateral_span: np.ndarray, up: np.ndarray,
                       profiles: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(J, m): the motor noise's weight ``h v`` per point of the time grid (``step`` h apart), the
    planned speed ``v = |S'(tau) chord + B'(tau^w) (c D l + h u)| / T`` read from the mean path;
    zero at the path's start (its planned speed is zero there: the path starts exactly) and once
    arrived (no noise then). ``chord`` and ``lateral_span`` are (3,), or (J, 3) with one per node;
    ``profiles`` are :func:`speed_profiles` of the nodes when already at hand. The norm is taken
    as ``sqrt(S'^2 |a|^2 + 2 S' B' a.b + B'^2 |b|^2)`` so that the fractional powers are paid once
    per node and time, not per axis."""
    ds, db, inside = speed_profiles(nodes, grid) if profiles is None else profiles
    bump_vector = nodes.curvature[:, None] * lateral_span + nodes.lift[:, None] * up  # (J, 3)
    chord = np.broadcast_to(np.asarray(chord, dtype=float), bump_vector.shape)
    aa = np.einsum("jp,jp->j", chord, chord)[:, None]
    ab = np.einsum("jp,jp->j", chord, bump_vector)[:, None]
    bb = np.einsum("jp,jp->j", bump_vector, bump_vector)[:, None]
    squared = np.maximum(ds * ds * aa + 2.0 * ds * db * ab + db * db * bb, 0.0)
    return step * np.where(inside, np.sqrt(squared) / nodes.duration[:, None], 0.0)
