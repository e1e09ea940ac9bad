"""State features of Mitra et al., section 2.2, on the cells of a :class:`~.grid.GridSpec`.

Four features per goal G and cell s, each normalised to [0, 1] with the training range:

- ``distance`` (Mitra eq. 9): ``f_d(s) = exp(-(d(s) - d_shortest) / ell)``. ``d(s)`` is the length
  of the shortest path from the start through s to the goal, ``|s - start| + |G - s|``, and
  ``d_shortest = |G - start|`` the straight line, so ``d(s) - d_shortest >= 0`` is the detour of a
  path through s: 0 on the segment, growing on ellipses around it. ``ell`` (metres) sets the
  scale Mitra's unit-free exponent leaves open. ``start`` is the mean start of the training
  reaches (Mitra's users start every reach from one rest position); it is part of the model, so
  value functions depend only on the goal set and can be cached per goal set.
- ``velocity`` (Mitra eq. 10-11): ``f_v(s) = -(v_des(X_G(s)) - v(s))^2`` with the desired speed a
  quadratic in the distance X to the end point (fitted on the training reaches; linear and cubic
  fits are reported beside it, as in Mitra's Table 1).
- ``acceleration`` and ``jerk``: squared magnitudes at the state.

The grid state carries no velocity. Construction used here: a cell's kinematic quantities are
their *expectations over the training samples observed in that cell* (kernel-smoothed over
neighbouring cells, shrunk towards the global mean where data are sparse). The velocity feature
then needs only the first two moments of the speed per cell, because
``E[(v_des - v)^2] = v_des^2 - 2 v_des E[v] + E[v^2]``, and ``v_des`` depends on the goal only
through X_G(s): the feature of any new goal set follows in closed form from five (S,) maps that
the model file stores. It scores how well the speeds people actually have in a cell agree with
the speed they would have there if they were heading for G.

Alternatively the state itself carries the speed (a grid with speed bins, :class:`~.grid.GridSpec`
``speed_edges``: state = (cell, speed bin), the hand's causal in-plane speed binned with
equal-count bins of the training speeds). Then f_v is eq. 11 at the state's own speed, using the
mean and mean square of the training speeds in its bin, and depends on the observed reach, not
only on where it is; f_d, f_a and f_j stay per cell.

Kinematics are taken in the grid plane (the projection the MDP sees), from positions smoothed by
a Gaussian kernel in time, differentiated with the true sample times (``numpy.gradient``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from intentd.daemon.model.grid import GridSpec

FEATURE_NAMES = ("distance", "velocity", "acceleration", "jerk")
MOMENT_NAMES = ("count", "speed", "speed2", "acc2", "jerk2")


def smooth_positions(t: np.ndarray, positions: np.ndarray, bandwidth: float) -> np.ndarray:
    """Nadaraya-Watson Gaussian smoothing in time (bandwidth in seconds; 0 = no smoothing)."""
    t = np.asarray(t, dtype=float)
    p = np.asarray(positions, dtype=float)
    if bandwidth <= 0 or len(t) < 3:
        return p.copy()
    w = np.exp(-0.5 * ((t[:, None] - t[None, :]) / bandwidth) ** 2)
    return (w @ p) / w.sum(axis=1, keepdims=True)


def kinematics(t: np.ndarray, uv: np.ndarray, bandwidth: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed, squared acceleration and squared jerk (T,) of plane positions ``uv`` (T, 2)."""
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        z = np.zeros(len(t))
        return z, z.copy(), z.copy()
    p = smooth_positions(t, uv, bandwidth)
    v = np.gradient(p, t, axis=0)
    a = np.gradient(v, t, axis=0)
    j = np.gradient(a, t, axis=0)
    return np.linalg.norm(v, axis=1), np.sum(a * a, axis=1), np.sum(j * j, axis=1)


# ---------------------------------------------------------------------- desired speed (eq. 10)
def fit_velocity_profile(
    distances: list[np.ndarray], speeds: list[np.ndarray], degrees: tuple[int, ...] = (1, 2, 3)
) -> dict:
    """Polynomial fits of speed against distance to the end point (Mitra eq. 10, Table 1).

    Per degree: ``coef`` (highest power first), ``r2`` and ``rmse_cm_s`` of one pooled fit over
    all training samples (the fit the features use), and ``average_r2`` / ``average_rmse_cm_s``
    of a separate fit per reach, averaged over reaches (Mitra's "average R^2" and "average
    error"). ``coef`` at the top level is the pooled quadratic: eq. 10's a, b, c.
    """
    X = np.concatenate([np.asarray(d, float) for d in distances])
    v = np.concatenate([np.asarray(s, float) for s in speeds])
    if len(X) < max(degrees) + 1:
        raise ValueError(f"need at least {max(degrees) + 1} samples to fit a speed profile, got {len(X)}")

    def r2_rmse(c, x, y):
        res = y - np.polyval(c, x)
        ss_tot = float(np.sum((y - y.mean()) ** 2))
        return (1.0 - float(np.sum(res**2)) / ss_tot if ss_tot > 0 else None), 100.0 * float(np.sqrt(np.mean(res**2)))

    table = {}
    for deg in degrees:
        c = np.polyfit(X, v, deg)
        r2, rmse = r2_rmse(c, X, v)
        per = [r2_rmse(np.polyfit(d, s, deg), np.asarray(d, float), np.asarray(s, float))
               for d, s in zip(distances, speeds) if len(s) > deg + 1]
        per_r2 = [p[0] for p in per if p[0] is not None]
        table[{1: "linear", 2: "quadratic", 3: "cubic"}.get(deg, f"degree{deg}")] = {
            "degree": deg,
            "coef": c.tolist(),
            "r2": r2,
            "rmse_cm_s": rmse,
            "average_r2": float(np.mean(per_r2)) if per_r2 else None,
            "average_rmse_cm_s": float(np.mean([p[1] for p in per])) if per else None,
        }
    coef = table["quadratic"]["coef"] if "quadratic" in table else table[next(iter(table))]["coef"]
    return {"coef": coef, "table": table, "samples": int(len(X))}


def desired_speed(coef: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """``v_des = a X^2 + b X + c`` (Mitra eq. 10), floored at 0 where the fit extrapolates below."""
    return np.maximum(np.polyval(np.asarray(coef, float), distance), 0.0)


#: Displacement from the reach's start (m) below which the mean speed is too noisy to normalise by.
MIN_DISPLACEMENT = 0.02


def speed_ratios(speed, du, dv, dt):
    """``v / v_bar``: a sample's causal speed over the reach's mean speed so far (displacement
    from its first sample over the time since, ``sqrt(du^2 + dv^2) / dt``); NaN while the
    displacement is below :data:`MIN_DISPLACEMENT`. The ratio is free of the person's pace: a
    reach of length D and duration T has ``v = (D/T) S'(t/T)`` and ``v_bar = (D/T) S(t/T) / (t/T)``,
    so their ratio depends on the progress along the reach alone, which is what tells a near
    goal from a far one on the same bearing (Mitra eq. 10 in units the pace cancels from)."""
    speed, du, dv, dt = (np.asarray(x, dtype=float) for x in (speed, du, dv, dt))
    disp = np.sqrt(du * du + dv * dv)
    ok = (disp >= MIN_DISPLACEMENT) & (dt > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, speed * dt / disp, np.nan)


#: Knots of the desired-speed profile over ``xi`` (distance to the goal over the reach length).
PROFILE_KNOTS = tuple(round(0.05 * i, 2) for i in range(31))  # 0 .. 1.5
#: Smallest spread (in units of the mean speed) the profile allows at a knot.
MIN_PROFILE_SD = 0.03


def fit_speed_emission(xi: list[np.ndarray], ratios: list[np.ndarray], knots=PROFILE_KNOTS) -> dict:
    """The goal-conditioned desired-speed profile the served model scores sample speeds with.

    Mitra eq. 10 relates the desired speed to ``X``, the distance to the end of the reach, by a
    quadratic. Here the speed is the pace-free ratio of :func:`speed_ratios` and ``X`` is
    measured in units of the reach, ``xi = X / D``; on these axes a quadratic leaves structured
    residuals (about +-0.1 mean speeds, measured on the synthetic handover set), so the profile
    is piecewise linear over ``knots``: at each knot the mean ``mu`` and standard deviation
    ``sd`` of the ratios with triangular (linear-interpolation) weights of one knot spacing; a
    knot no sample reached takes its nearest neighbour's values.
    """
    x = np.concatenate([np.asarray(a, float) for a in xi])
    r = np.concatenate([np.asarray(q, float) for q in ratios])
    if len(r) < 10:
        raise ValueError(f"need at least 10 samples to fit a speed profile, got {len(r)}")
    k = np.asarray(knots, dtype=float)
    h = k[1] - k[0]
    w = np.maximum(1.0 - np.abs(np.minimum(x, k[-1])[None, :] - k[:, None]) / h, 0.0)  # (K, N)
    n = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = (w @ r) / n
        sd = np.sqrt(np.maximum((w @ (r * r)) / n - mu * mu, 0.0))
    seen = np.flatnonzero(n >= 3.0)
    if not len(seen):
        raise ValueError("no knot of the speed profile has samples")
    nearest = seen[np.argmin(np.abs(np.arange(len(k))[:, None] - seen[None, :]), axis=1)]
    mu, sd = mu[nearest], np.maximum(sd[nearest], MIN_PROFILE_SD)
    res = r - np.interp(x, k, mu)
    ss_tot = float(np.sum((r - r.mean()) ** 2))
    return {"knots": k.tolist(), "mean": mu.tolist(), "sd": sd.tolist(), "samples": int(len(r)),
            "r2": 1.0 - float(np.sum(res**2)) / ss_tot if ss_tot > 0 else None}


#: The speed ratios a lapse's uniform share spreads over, [0, SPEED_RATIO_RANGE): a hand's speed
#: is rarely above three times its reach's mean speed so far.
SPEED_RATIO_RANGE = 4.0


def speed_log_density(knots: np.ndarray, mean: np.ndarray, sd: np.ndarray, xi: np.ndarray, ratio: np.ndarray,
                      lapse: float = 0.0) -> np.ndarray:
    """``-(v_des(xi) - v)^2 / (2 sd(xi)^2) - log sd(xi)``: Mitra eq. 11 on a sample's own speed
    ratio ``v`` against the profile of :func:`fit_speed_emission`, scaled by its spread there
    (the log-density of a normal, up to a constant shared by every goal); broadcast over goals.

    With ``lapse`` = e > 0 the density is the mixture ``(1 - e) N(v; v_des, sd) + e / R`` (R =
    :data:`SPEED_RATIO_RANGE`), in log space: a person whose speed does not follow the training
    people's profile costs a goal at most ``-log(e / R)`` per step instead of a quadratic without
    bound (the policy's lapse, for the speed)."""
    xi = np.asarray(xi, dtype=float)
    m = np.interp(xi, knots, mean)
    s = np.interp(xi, knots, sd)
    dev = m - ratio
    core = -(dev * dev) / (2.0 * s * s) - np.log(s)
    if lapse <= 0.0:
        return core
    normal = core - 0.5 * math.log(2.0 * math.pi)  # the mixture needs the normal's own constant
    return np.logaddexp(math.log1p(-lapse) + normal, math.log(lapse / SPEED_RATIO_RANGE))


# ---------------------------------------------------------------------- per-cell expectations
def _gaussian_matrix(n: int, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return np.eye(n)
    i = np.arange(n)
    return np.exp(-0.5 * ((i[:, None] - i[None, :]) / sigma) ** 2)


def cell_moments(
    spec: GridSpec,
    states: np.ndarray,
    speed: np.ndarray,
    acc2: np.ndarray,
    jerk2: np.ndarray,
    *,
    smoothing: float = 1.5,
    prior_count: float = 1.0,
) -> np.ndarray:
    """(5, C) per-cell maps: smoothed sample count and the expectations E[v], E[v^2], E[|a|^2],
    E[|j|^2] over the training samples in each cell.

    Sums are smoothed by a separable Gaussian kernel of ``smoothing`` cells, then every mean is
    shrunk towards the global mean with ``prior_count`` pseudo-samples: a cell no reach visited
    gets the global mean instead of an undefined value.
    """
    S = spec.n_cells
    nu, nv = spec.shape
    states = np.asarray(states, dtype=int)
    values = np.stack([np.ones(len(states)), speed, np.asarray(speed) ** 2, acc2, jerk2])  # (5, N)
    sums = np.stack([np.bincount(states, weights=row, minlength=S) for row in values])  # (5, S)
    ku, kv = _gaussian_matrix(nu, smoothing), _gaussian_matrix(nv, smoothing)
    grid = sums.reshape(5, nv, nu)  # state s = j * nu + i
    smoothed = np.einsum("ab,nbc,dc->nad", kv, grid, ku).reshape(5, S)
    global_mean = values[1:].mean(axis=1)  # (4,)
    count = smoothed[0]
    means = (smoothed[1:] + prior_count * global_mean[:, None]) / (count + prior_count)
    return np.vstack([count, means])


# ---------------------------------------------------------------------- feature maps
def speed_bin_moments(spec: GridSpec, speeds: np.ndarray) -> np.ndarray:
    """(2, B) mean and mean square of the training speeds falling in each speed bin (a bin no
    sample reached takes its edge midpoint, or the last edge for the open top bin)."""
    speeds = np.asarray(speeds, dtype=float)
    B = spec.n_speeds
    bins = spec.speed_bins(speeds)
    counts = np.bincount(bins, minlength=B)
    edges = np.array([0.0, *spec.speed_edges])
    fallback = np.append((edges[:-1] + edges[1:]) / 2, edges[-1]) if B > 1 else np.array([speeds.mean()])
    with np.errstate(invalid="ignore", divide="ignore"):
        m1 = np.where(counts > 0, np.bincount(bins, speeds, B) / counts, fallback)
        m2 = np.where(counts > 0, np.bincount(bins, speeds**2, B) / counts, fallback**2)
    return np.vstack([m1, m2])


def raw_features(
    spec: GridSpec,
    moments: np.ndarray,
    velocity_coef: np.ndarray,
    start: np.ndarray,
    goals: np.ndarray,
    path_scale: float,
    bin_moments: np.ndarray | None = None,
) -> np.ndarray:
    """(G, S, 4) unnormalised features [f_d, f_v, f_a, f_j] of every state for every goal.

    ``start`` (3,) and ``goals`` (G, 3) are world positions (projected on the plane here). On a
    cells-only grid the speed moments of f_v are the per-cell expectations ``moments``; with
    speed bins they are the bin's own (``bin_moments``, (2, B)): the state then carries its
    speed and f_v is eq. 11 at that speed. f_d, f_a and f_j depend on the cell only.
    """
    centres = spec.centres_uv()  # (S, 2)
    start_uv = spec.plane_coords(np.asarray(start, float).reshape(1, 3))[0]
    goal_uv = spec.plane_coords(np.asarray(goals, float).reshape(-1, 3))  # (G, 2)
    to_goal = np.linalg.norm(centres[None, :, :] - goal_uv[:, None, :], axis=-1)  # X_G(s), (G, S)
    from_start = np.linalg.norm(centres - start_uv, axis=-1)  # (S,)
    straight = np.linalg.norm(goal_uv - start_uv, axis=-1)  # (G,)
    detour = from_start[None, :] + to_goal - straight[:, None]
    f_d = np.exp(-detour / path_scale)  # Mitra eq. 9
    v_des = desired_speed(velocity_coef, to_goal)  # Mitra eq. 10, (G, C)
    _, ev, ev2, ea2, ej2 = moments
    G, B = len(goal_uv), spec.n_speeds
    if B == 1:
        f_v = -(v_des**2 - 2.0 * v_des * ev[None, :] + ev2[None, :])  # Mitra eq. 11, in expectation
    else:
        if bin_moments is None or np.shape(bin_moments) != (2, B):
            raise ValueError(f"a grid with {B} speed bins needs bin moments of shape (2, {B})")
        m1, m2 = bin_moments
        # (G, B, C) -> states ordered bin-major, as GridSpec numbers them
        f_v = -(v_des[:, None, :] ** 2 - 2.0 * v_des[:, None, :] * m1[None, :, None] + m2[None, :, None])
        f_v = f_v.reshape(G, B * spec.n_cells)
    tile = lambda x: np.tile(np.broadcast_to(x, (G, spec.n_cells)), (1, B))  # noqa: E731
    return np.stack([tile(f_d), f_v, tile(ea2), tile(ej2)], axis=-1)


@dataclass
class FeatureScaler:
    """Min-max normalisation to [0, 1] with the training range (Mitra section 2.2: "All the
    features were normalized to (0,1)"); values outside the training range are clipped."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, features: np.ndarray) -> "FeatureScaler":
        f = np.asarray(features, float).reshape(-1, features.shape[-1])
        return cls(f.min(axis=0), f.max(axis=0))

    def transform(self, features: np.ndarray) -> np.ndarray:
        span = np.where(self.high > self.low, self.high - self.low, 1.0)
        return np.clip((features - self.low) / span, 0.0, 1.0)
