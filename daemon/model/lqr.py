"""Maximum-causal-entropy inverse LQR: dynamics, the soft Riccati recursion, the policy.

Conventions (those of the project's inverse-LQR reference; Gaurav & Ziebart 2019, eq. 1-3, 13-15):

- state ``x = [p, v, a, 1]`` (n = 10), action ``u`` = the next velocity (m = 3), sample period ``dt``;
  deterministic dynamics ``x' = A x + B u``: ``p' = p + dt u``, ``v' = u``, ``a' = (u - v)/dt``, ``1' = 1``
  (Gaurav eq. 1 without noise, states eq. 13, actions eq. 14);
- a goal ``g`` is the state ``x_g = [g, 0, 0, 0]`` (Gaurav eq. 15). Every cost is written in
  goal-relative coordinates ``z = x - x_g`` (its constant slot stays 1); since ``A x_g = x_g``,
  ``z' = A z + B u`` too, so the backward recursion depends on time-to-go only, never on the goal;
- running cost ``c(z, u) = w^T M w`` with ``w = [u; z]`` (Gaurav eq. 2), final cost
  ``z^T Mf z`` (Gaurav eq. 3).

Soft Bellman recursion indexed by time-to-go ``k`` with ``V_0(z) = -z^T Mf z``; ``V_k(z) = -z^T P_k z + c_k``:

    Huu = Muu + B^T P_{k-1} B,   Hux = Muz + B^T P_{k-1} A,   Hxx = Mzz + A^T P_{k-1} A
    K_k = Huu^{-1} Hux,          P_k = Hxx - Hux^T K_k
    c_k = c_{k-1} + (m/2) log(pi) - (1/2) log det Huu
    pi_k(u | z) = Normal(u; -K_k z, (2 Huu)^{-1})          (the soft, max-causal-entropy policy)

Well-posed when M is positive semi-definite with ``Muu`` positive definite and ``Mf`` positive
semi-definite: then every ``P_k`` is PSD and every ``Huu`` positive definite.
"""
from __future__ import annotations

from collections import OrderedDict

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

N_POS = 3
N_STATE = 10
N_ACTION = 3
N_W = N_ACTION + N_STATE
POS = slice(0, 3)
VEL = slice(3, 6)
ACC = slice(6, 9)
ONE = 9
LOG_PI = float(np.log(np.pi))


def dynamics(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A (10x10) and B (10x3) of ``x' = A x + B u`` (Gaurav eq. 1; states eq. 13, actions eq. 14)."""
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    eye = np.eye(3)
    A = np.zeros((N_STATE, N_STATE))
    B = np.zeros((N_STATE, N_ACTION))
    A[POS, POS] = eye
    B[POS] = dt * eye
    B[VEL] = eye
    A[ACC, VEL] = -eye / dt
    B[ACC] = eye / dt
    A[ONE, ONE] = 1.0
    return A, B


def time_scale_state_weights(s: float) -> np.ndarray:
    """``diag(D_s)`` (10,): the state ``[p, v, a, 1]`` of a person ``s`` times as slow in the units of
    the training people's time, ``[p, s v, s^2 a, 1]`` (``InverseLQR.time_scaled``; our extension)."""
    return np.concatenate([np.ones(3), np.full(3, s), np.full(3, s * s), [1.0]])


def goal_states(goals: np.ndarray) -> np.ndarray:
    """Goal states ``x_g = [g, 0, 0, 0]`` (Gaurav eq. 15) for goal positions (G, 3) -> (G, 10)."""
    goals = np.asarray(goals, dtype=float).reshape(-1, 3)
    xg = np.zeros((len(goals), N_STATE))
    xg[:, POS] = goals
    return xg


def check_parameters(M: np.ndarray, Mf: np.ndarray, rtol: float = 1e-9) -> None:
    """Raise ValueError unless M (13x13) is PSD with a PD action block and Mf (10x10) is PSD."""
    M = np.asarray(M, dtype=float)
    Mf = np.asarray(Mf, dtype=float)
    if M.shape != (N_W, N_W):
        raise ValueError(f"M must be {N_W}x{N_W}, got {M.shape}")
    if Mf.shape != (N_STATE, N_STATE):
        raise ValueError(f"Mf must be {N_STATE}x{N_STATE}, got {Mf.shape}")
    for name, X in (("M", M), ("Mf", Mf)):
        if not np.all(np.isfinite(X)):
            raise ValueError(f"{name} has non-finite entries")
        scale = max(1.0, float(np.max(np.abs(X))))
        if np.max(np.abs(X - X.T)) > rtol * scale:
            raise ValueError(f"{name} is not symmetric")
        lo = float(np.linalg.eigvalsh((X + X.T) / 2)[0])
        if lo < -1e-9 * scale:
            raise ValueError(f"{name} is not positive semi-definite (smallest eigenvalue {lo:.3g})")
    lo = float(np.linalg.eigvalsh(M[:N_ACTION, :N_ACTION])[0])
    if lo <= 0:
        raise ValueError(f"M's action block is not positive definite (smallest eigenvalue {lo:.3g})")


@dataclass(frozen=True)
class RiccatiCache:
    """Soft Riccati matrices for time-to-go 0..k_max (index 0 holds the final cost only).

    ``P[k]``, ``c[k]``: value ``V_k(z) = -z^T P_k z + c_k``; ``K[k]``, ``Huu[k]``: the policy
    ``Normal(-K_k z, (2 Huu_k)^{-1})``; ``Acl[k] = A - B K_k``; ``Su[k] = (2 Huu_k)^{-1}``;
    ``K_goal[k] = K_k[:, :3]`` (the part of ``K_k x_g`` a goal contributes).
    Entries at k = 0 of the policy arrays are zero (no action is taken at time-to-go 0).
    """

    A: np.ndarray
    B: np.ndarray
    P: np.ndarray
    c: np.ndarray
    K: np.ndarray
    Huu: np.ndarray
    logdet_Huu: np.ndarray
    Acl: np.ndarray
    Su: np.ndarray
    K_goal: np.ndarray = field(repr=False)

    @property
    def k_max(self) -> int:
        return len(self.P) - 1


def soft_riccati(A: np.ndarray, B: np.ndarray, M: np.ndarray, Mf: np.ndarray, k_max: int) -> RiccatiCache:
    """The soft (maximum causal entropy) Riccati recursion to time-to-go ``k_max`` (Gaurav eq. 6 for LQR)."""
    m = B.shape[1]
    n = A.shape[0]
    Muu, Muz, Mzz = M[:m, :m], M[:m, m:], M[m:, m:]
    P = np.empty((k_max + 1, n, n))
    c = np.zeros(k_max + 1)
    K = np.zeros((k_max + 1, m, n))
    Huu = np.zeros((k_max + 1, m, m))
    logdet = np.zeros(k_max + 1)
    P[0] = Mf
    for k in range(1, k_max + 1):
        Pk = P[k - 1]
        PB = Pk @ B
        H_uu = Muu + B.T @ PB
        H_ux = Muz + PB.T @ A
        H_xx = Mzz + A.T @ Pk @ A
        chol = np.linalg.cholesky(H_uu)
        Kk = scipy.linalg.cho_solve((chol, True), H_ux)
        Pnew = H_xx - H_ux.T @ Kk
        P[k] = (Pnew + Pnew.T) / 2
        K[k] = Kk
        Huu[k] = H_uu
        logdet[k] = 2.0 * np.sum(np.log(np.diag(chol)))
        c[k] = c[k - 1] + 0.5 * m * LOG_PI - 0.5 * logdet[k]
    Acl = A[None] - B[None] @ K
    Su = np.zeros_like(Huu)
    Su[1:] = np.linalg.inv(2.0 * Huu[1:])
    return RiccatiCache(A=A, B=B, P=P, c=c, K=K, Huu=Huu, logdet_Huu=logdet, Acl=Acl, Su=Su,
                        K_goal=np.ascontiguousarray(K[:, :, POS]))


@dataclass(frozen=True)
class StationaryPolicy:
    """The horizon-free policy: the discrete algebraic Riccati equation on the state without its
    constant slot (the constant slot is uncontrollable, so the DARE has no solution with it).

    ``K`` is 3x10 with a zero constant column so it applies to full states ``z``.
    """

    P: np.ndarray
    K: np.ndarray
    Huu: np.ndarray
    logdet_Huu: float
    K_goal: np.ndarray


def stationary_policy(A: np.ndarray, B: np.ndarray, M: np.ndarray) -> StationaryPolicy:
    """Solve ``P = Q + A'PA - (A'PB + S)(R + B'PB)^{-1}(B'PA + S')`` (scipy ``solve_discrete_are``)
    with ``Q = Mzz``, ``R = Muu``, ``S = Muz^T`` restricted to the first 9 state slots; then
    ``K = (R + B'PB)^{-1}(B'PA + S')``: the limit of the soft Riccati gains as time-to-go grows."""
    m = B.shape[1]
    r = N_STATE - 1
    A9, B9 = A[:r, :r], B[:r]
    R = M[:m, :m]
    S = M[:m, m:m + r].T
    Q = M[m:m + r, m:m + r]
    P9 = scipy.linalg.solve_discrete_are(A9, B9, Q, R, s=S)
    H_uu = R + B9.T @ P9 @ B9
    K9 = np.linalg.solve(H_uu, B9.T @ P9 @ A9 + S.T)
    K = np.zeros((m, N_STATE))
    K[:, :r] = K9
    P = np.zeros((N_STATE, N_STATE))
    P[:r, :r] = P9
    sign, logdet = np.linalg.slogdet(H_uu)
    return StationaryPolicy(P=P, K=K, Huu=H_uu, logdet_Huu=float(logdet), K_goal=K[:, POS].copy())


@dataclass(frozen=True)
class ForecastTables:
    """Closed-loop transitions for forecasts: ``position[k, j]`` (3x10) maps a goal-relative state
    at time-to-go ``k`` to its mean position j steps later (``Acl_{k-j+1} ... Acl_k``, holding once
    time-to-go reaches 0), ``covariance[k, j]`` (3x3) the position covariance accumulated by then.
    For the stationary policy the tables have one row, k = 0."""

    position: np.ndarray  # (K, S+1, 3, 10)
    covariance: np.ndarray  # (K, S+1, 3, 3)


def forecast_tables(Acl: np.ndarray, BSB: np.ndarray, steps: int) -> ForecastTables:
    """Tables for time-to-go 0..len(Acl)-1 from per-k closed-loop matrices ``Acl[k]`` and noise
    ``BSB[k] = B Su_k B^T`` (index 0 unused). Recursion in k, vectorised over the steps j:
    ``Psi[k, j] = Psi[k-1, j-1] Acl_k`` and ``C[k, j] = Psi[k-1, j-1] BSB_k Psi[k-1, j-1]^T + C[k-1, j-1]``."""
    n = Acl.shape[-1]
    K1 = len(Acl)
    Psi = np.empty((K1, steps + 1, n, n))
    C = np.zeros((K1, steps + 1, n, n))
    Psi[0] = np.eye(n)
    for k in range(1, K1):
        Psi[k, 0] = np.eye(n)
        prev = Psi[k - 1, :-1]
        Psi[k, 1:] = prev @ Acl[k]
        C[k, 1:] = prev @ BSB[k] @ prev.transpose(0, 2, 1) + C[k - 1, :-1]
    return ForecastTables(position=np.ascontiguousarray(Psi[:, :, :3, :]),
                          covariance=np.ascontiguousarray(C[:, :, :3, :3]))


class InverseLQR:
    """Cost parameters (M, Mf) at a sample period ``dt``, with the soft Riccati cache.

    One cache per (parameters, dt, longest horizon) serves every goal of every goal set: a goal only
    shifts ``z``. ``cache(k)`` grows the cache on demand and keeps it.
    """

    def __init__(self, M: np.ndarray, Mf: np.ndarray, dt: float, k_max: int = 120):
        M = np.asarray(M, dtype=float)
        Mf = np.asarray(Mf, dtype=float)
        check_parameters(M, Mf)
        self.M = (M + M.T) / 2
        self.Mf = (Mf + Mf.T) / 2
        self.dt = float(dt)
        self.A, self.B = dynamics(self.dt)
        self._cache = soft_riccati(self.A, self.B, self.M, self.Mf, max(1, int(k_max)))
        self._stationary: StationaryPolicy | None = None
        self._tables: dict = {}
        self._scaled: dict[float, InverseLQR] = {}
        self._shared: OrderedDict = OrderedDict()

    SHARED_TABLES = 64  # posterior tables kept per model (distinct horizons x goal sets), least recent dropped

    def shared(self, key: tuple, build):
        """``build()`` once per ``key`` for every posterior of this model: tables that depend only on
        the model, the horizon and the goal set (read-only arrays), so a new subject costs a look-up
        instead of their construction, and many subjects share one copy. Bounded (``SHARED_TABLES``)."""
        tables = self._shared.get(key)
        if tables is None:
            tables = build()
            for a in tables:
                a.setflags(write=False)
            self._shared[key] = tables
            while len(self._shared) > self.SHARED_TABLES:
                self._shared.popitem(last=False)
        else:
            self._shared.move_to_end(key)
        return tables

    def time_scaled(self, s: float) -> "InverseLQR":
        """The same person moving ``s`` times as slowly (``s < 1``: faster), on the same grid.

        Our extension (not in the seeds). A person whose reach is the training people's played
        ``1/s`` times as fast has, at each grid state, velocities ``v / s`` and accelerations
        ``a / s^2`` of a training person at that point of the reach, and one grid step of theirs is
        ``dt / s`` of the training people's time. So their trajectory, read in training units
        ``x_tr = D_s x`` with ``D_s = diag(I, I, s I, s^2 I, 1)`` over ``[p, v, a, 1]`` (and the action,
        a velocity, ``u_tr = s u``), follows the training dynamics of period ``dt / s``
        (``p' = p + (dt/s) u_tr``, ``v' = u_tr``, ``a' = (u_tr - v_tr) / (dt/s)``: Gaurav eq. 1, 13, 14,
        exactly). The cost the training people pay per unit of their time, ``w_tr^T M w_tr / dt``
        (Gaurav eq. 2 as a rate), over a step of ``dt / s`` is ``w_tr^T M w_tr / s``; the final cost
        (Gaurav eq. 3) is not a rate. Written in the person's own units on the person's grid:

            M_s  = W_s M W_s / s,   W_s = diag(s I, D_s)   (w = [u; z])
            Mf_s = D_s Mf D_s

        The model keeps ``A``, ``B`` of ``dt``, so every scale's policy is a density over the same
        observed actions and the evidence of different scales is comparable (no resampling).
        ``W_s`` is diagonal and positive, so ``M_s`` keeps every invariant ``check_parameters`` asks.
        ``s = 1`` is this model itself. Built once per scale and kept."""
        s = float(s)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"time scale must be a positive number, got {s!r}")
        if s == 1.0:
            return self
        if s not in self._scaled:
            d = time_scale_state_weights(s)
            w = np.concatenate([np.full(N_ACTION, s), d])
            M = (w[:, None] * self.M * w[None, :]) / s
            Mf = d[:, None] * self.Mf * d[None, :]
            self._scaled[s] = InverseLQR(M, Mf, self.dt, k_max=self._cache.k_max)
        return self._scaled[s]

    def forecast_tables(self, steps: int, stationary: bool = False, k_max: int = 1) -> ForecastTables:
        """Forecast tables for ``steps`` steps, built once per (cache, steps) and kept."""
        if stationary:
            key = ("stationary", steps)
            if key not in self._tables:
                st = self.stationary
                Acl = self.A - self.B @ st.K
                BSB = self.B @ np.linalg.inv(2.0 * st.Huu) @ self.B.T
                # a stationary path never reaches time-to-go 0: row k = steps moves at every step
                t = forecast_tables(np.repeat(Acl[None], steps + 1, axis=0), np.repeat(BSB[None], steps + 1, axis=0),
                                    steps)
                self._tables[key] = ForecastTables(t.position[-1:], t.covariance[-1:])
            return self._tables[key]
        c = self.cache(k_max)
        key = (c.k_max, steps)
        if key not in self._tables:
            self._tables[key] = forecast_tables(c.Acl, c.B[None] @ c.Su @ c.B.T[None], steps)
        return self._tables[key]

    def cache(self, k_max: int | None = None) -> RiccatiCache:
        """The Riccati cache covering at least time-to-go ``k_max``."""
        if k_max is not None and k_max > self._cache.k_max:
            self._cache = soft_riccati(self.A, self.B, self.M, self.Mf, max(int(k_max), 2 * self._cache.k_max))
        return self._cache

    @property
    def stationary(self) -> StationaryPolicy:
        if self._stationary is None:
            self._stationary = stationary_policy(self.A, self.B, self.M)
        return self._stationary


def log_policy(cache: RiccatiCache, k: np.ndarray, z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``log pi_k(u | z) = -(u + K_k z)^T Huu_k (u + K_k z) + (1/2) log det Huu_k - (m/2) log pi``,
    vectorised over leading axes of ``k`` (ints >= 1), ``z`` (..., 10) and ``u`` (..., 3)."""
    k = np.asarray(k)
    r = u + np.einsum("...ij,...j->...i", cache.K[k], z)
    quad = np.einsum("...i,...ij,...j->...", r, cache.Huu[k], r)
    return -quad + 0.5 * cache.logdet_Huu[k] - 0.5 * N_ACTION * LOG_PI


def value(cache: RiccatiCache, k: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Soft value ``V_k(z) = -z^T P_k z + c_k`` vectorised over leading axes."""
    k = np.asarray(k)
    return -np.einsum("...i,...ij,...j->...", z, cache.P[k], z) + cache.c[k]
