"""Likelihoods of (partial) trajectories, expected features and the exact gradients of both
training objectives of the inverse-LQR model (Gaurav & Ziebart 2019, eq. 8-12, Lemma 3.1,
Theorem 3.2). Pure functions; conventions of ``lqr.py``.

For the first ``n`` states ``z_0 .. z_{n-1}`` of a trajectory of assumed length ``T`` (states),
step ``tau`` has time-to-go ``k = T-1-tau`` and

    log P(s_{1:n} | g) = sum_{tau < n-1} log pi_{T-1-tau}(u_tau | z_tau)                  (Gaurav eq. 12)
                       = -sum_{tau < n-1} c(z_tau, u_tau) + V_{T-n}(z_{n-1}) - V_{T-1}(z_0)  (value difference)

(the second form is exact because the dynamics are deterministic; it is also Mitra eq. 8).
Gradients (entry by entry; both symmetric), with ``F_obs = sum_{tau < n-1} w_tau w_tau^T``:

    d/dM  log P = -F_obs - E_{T-n}[sum phi](z_{n-1}) + E_{T-1}[sum phi](z_0)           (Lemma 3.1; eq. 9-11)
    d/dMf log P =        - E_{T-n}[z_T z_T^T](z_{n-1}) + E_{T-1}[z_T z_T^T](z_0)
    d log P(g* | s) = d log P(s | g*) - sum_g' P(g' | s) d log P(s | g')               (Theorem 3.2)

``E_k[.](z)`` are feature expectations under the soft policy from state ``z`` at time-to-go ``k``.
Expected features are linear in the second moment ``X = E[z z^T]`` of the state, so the expectations
of many start states (with signed weights) are accumulated in ONE forward pass over time-to-go:

    Y <- Y + sum of w_i z_i z_i^T over starts injected at time-to-go k,   s <- s + sum of w_i
    E[phi] += [[K Y K^T + s Su, -K Y], [-Y K^T, Y]]                     (Gaurav eq. 10-11)
    Y <- Acl Y Acl^T + s B Su B^T,   Acl = A - B K_k,  Su = (2 Huu_k)^{-1}
    and at time-to-go 0: E[z_T z_T^T] = Y.

That makes a full-batch gradient over thousands of (episode, fraction, goal) triples cost one
pass of 10x10 products, not one per triple.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from intentd.daemon.model.lqr import N_ACTION, N_STATE, N_W, RiccatiCache, goal_states, log_policy, value


def actions_of(states: np.ndarray) -> np.ndarray:
    """Actions of a state sequence: ``u_tau = v_{tau+1}`` (the next velocity), (T-1, 3)."""
    return states[1:, 3:6]


def loglik_policy_product(cache: RiccatiCache, states: np.ndarray, goal: np.ndarray, T: int, n: int) -> float:
    """``sum_{tau<n-1} log pi_{T-1-tau}(u_tau | z_tau)`` (Gaurav eq. 12) for one goal."""
    z = states[:n] - goal_states(goal)[0]
    u = actions_of(states[:n])
    k = T - 1 - np.arange(n - 1)
    return float(np.sum(log_policy(cache, k, z[:-1], u)))


def observed_features(states: np.ndarray, goal: np.ndarray, n: int) -> np.ndarray:
    """``F_obs = sum_{tau<n-1} w w^T`` with ``w = [u_tau; z_tau]`` (Gaurav eq. 9), 13x13."""
    z = states[: n - 1] - goal_states(goal)[0]
    w = np.concatenate([actions_of(states[:n]), z], axis=1)
    return w.T @ w


def loglik_value_difference(cache: RiccatiCache, M: np.ndarray, states: np.ndarray, goal: np.ndarray,
                            T: int, n: int) -> float:
    """``-sum c + V_{T-n}(z_{n-1}) - V_{T-1}(z_0)``: the value-difference form of Gaurav eq. 12."""
    z = states[:n] - goal_states(goal)[0]
    cost = float(np.sum(M * observed_features(states, goal, n)))
    return -cost + float(value(cache, T - n, z[n - 1])) - float(value(cache, T - 1, z[0]))


def expected_features(cache: RiccatiCache, z: np.ndarray, k0: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference (one start state) feature expectations from ``z`` at time-to-go ``k0``
    (Gaurav eq. 10-11): ``(E[sum_k w w^T] (13x13), E[z_T z_T^T] (10x10))``."""
    mu = np.asarray(z, dtype=float).copy()
    S = np.zeros((N_STATE, N_STATE))
    E = np.zeros((N_W, N_W))
    for k in range(k0, 0, -1):
        K, Su = cache.K[k], cache.Su[k]
        mean = np.concatenate([-K @ mu, mu])
        cov = np.block([[K @ S @ K.T + Su, -K @ S], [-S @ K.T, S]])
        E += np.outer(mean, mean) + cov
        Acl = cache.Acl[k]
        mu = Acl @ mu
        S = Acl @ S @ Acl.T + cache.B @ Su @ cache.B.T
    return E, np.outer(mu, mu) + S


def accumulate_expected_features(cache: RiccatiCache, k: np.ndarray, z: np.ndarray, weight: np.ndarray):
    """``sum_i weight_i * expected_features(cache, z_i, k_i)`` in one pass (see module docstring).

    ``k`` (N,) ints in [0, k_max], ``z`` (N, 10), ``weight`` (N,). Returns (13x13, 10x10).
    """
    k = np.asarray(k, dtype=int)
    k_top = int(k.max()) if len(k) else 0
    Z = np.zeros((k_top + 1, N_STATE, N_STATE))
    np.add.at(Z, k, weight[:, None, None] * z[:, :, None] * z[:, None, :])
    s_inj = np.bincount(k, weights=weight, minlength=k_top + 1)
    B = cache.B
    Y = np.zeros((N_STATE, N_STATE))
    s = 0.0
    Euu = np.zeros((N_ACTION, N_ACTION))
    Euz = np.zeros((N_ACTION, N_STATE))
    Ezz = np.zeros((N_STATE, N_STATE))
    for kk in range(k_top, 0, -1):
        Y += Z[kk]
        s += s_inj[kk]
        K, Su = cache.K[kk], cache.Su[kk]
        KY = K @ Y
        Euu += KY @ K.T + s * Su
        Euz -= KY
        Ezz += Y
        Acl = cache.Acl[kk]
        Y = Acl @ Y @ Acl.T + s * (B @ Su @ B.T)
    Y += Z[0]
    E = np.block([[Euu, Euz], [Euz.T, Ezz]])
    return E, Y


@dataclass
class ReachBatch:
    """Training episodes as flat arrays for vectorised likelihoods and gradients.

    ``states`` concatenates every episode's grid states; episode ``e`` occupies rows
    ``offset[e] : offset[e] + length[e]``. ``prefix_ww[offset[e] + j]`` and ``prefix_w[...]`` hold the
    sums over the first ``j`` transitions of ``w0 w0^T`` and ``w0`` with ``w0 = [u; x]`` (absolute
    state): shifting by a goal only needs these two (``w = w0 - [0; x_g]``).
    ``goals[e]`` (Gmax, 3) padded, ``goal_mask[e]`` marks real goals, ``true_goal[e]`` an index.
    """

    states: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    prefix_ww: np.ndarray
    prefix_w: np.ndarray
    goals: np.ndarray
    goal_mask: np.ndarray
    true_goal: np.ndarray

    @classmethod
    def build(cls, episodes_states: list[np.ndarray], goals: list[np.ndarray], true_goal: list[int]) -> "ReachBatch":
        lengths = np.array([len(s) for s in episodes_states], dtype=int)
        if np.any(lengths < 2):
            raise ValueError("every training episode needs at least two grid states")
        offset = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
        states = np.concatenate(episodes_states, axis=0)
        pww = np.zeros((len(states), N_W, N_W))
        pw = np.zeros((len(states), N_W))
        for e, s in enumerate(episodes_states):
            w0 = np.concatenate([actions_of(s), s[:-1]], axis=1)
            o = offset[e]
            pww[o + 1:o + len(s)] = np.cumsum(w0[:, :, None] * w0[:, None, :], axis=0)
            pw[o + 1:o + len(s)] = np.cumsum(w0, axis=0)
        g_max = max(len(g) for g in goals)
        gpad = np.zeros((len(goals), g_max, 3))
        mask = np.zeros((len(goals), g_max), dtype=bool)
        for e, g in enumerate(goals):
            gpad[e, :len(g)] = g
            mask[e, :len(g)] = True
        return cls(states, offset, lengths, pww, pw, gpad, mask, np.asarray(true_goal, dtype=int))

    @property
    def n_episodes(self) -> int:
        return len(self.length)

    def observed_counts(self, fractions) -> np.ndarray:
        """States observed at each fraction of each episode's duration: ``floor(f (T-1)) + 1``,
        at least 2 (one transition), shape (E, F)."""
        f = np.asarray(fractions, dtype=float)[None, :]
        n = np.floor(f * (self.length[:, None] - 1) + 1e-9).astype(int) + 1
        return np.clip(n, 2, self.length[:, None])


def _shifted_goal_w(goals: np.ndarray) -> np.ndarray:
    """``[0; x_g]`` in w coordinates, (..., 13)."""
    e = np.zeros(goals.shape[:-1] + (N_W,))
    e[..., N_ACTION:N_ACTION + 3] = goals
    return e


def batch_logliks(cache: RiccatiCache, M: np.ndarray, batch: ReachBatch, episode: np.ndarray,
                  n_obs: np.ndarray, goals: np.ndarray, T: np.ndarray):
    """Value-difference log-likelihoods for samples (episode e_i, observed n_i states, goal g_i,
    assumed length T_i): returns ``(loglik (N,), parts)`` with the pieces the gradient reuses."""
    o = batch.offset[episode]
    idx = o + n_obs - 1
    S2 = batch.prefix_ww[idx]
    S1 = batch.prefix_w[idx]
    eg = _shifted_goal_w(goals)
    m_transitions = (n_obs - 1).astype(float)
    Meg = eg @ M
    cost = (np.einsum("ij,nij->n", M, S2) - 2.0 * np.einsum("ni,ni->n", Meg, S1)
            + m_transitions * np.einsum("ni,ni->n", Meg, eg))
    xg = np.zeros((len(goals), N_STATE))
    xg[:, :3] = goals
    z0 = batch.states[o] - xg
    zl = batch.states[idx] - xg
    k0 = T - 1
    kl = T - n_obs
    ll = -cost + value(cache, kl, zl) - value(cache, k0, z0)
    return ll, (idx, S1, eg, m_transitions, z0, zl, k0, kl)


def batch_gradient(cache: RiccatiCache, batch: ReachBatch, parts, coef: np.ndarray):
    """``sum_i coef_i * d log P_i / d(M, Mf)`` for the samples of ``batch_logliks`` (Lemma 3.1)."""
    idx, S1, eg, m_transitions, z0, zl, k0, kl = parts
    w_rows = np.bincount(idx, weights=coef, minlength=len(batch.prefix_ww))
    used = np.nonzero(w_rows)[0]
    F = np.tensordot(w_rows[used], batch.prefix_ww[used], axes=1)
    cross = np.einsum("n,ni,nj->ij", coef, S1, eg)
    F = F - cross - cross.T + np.einsum("n,ni,nj->ij", coef * m_transitions, eg, eg)
    k = np.concatenate([kl, k0])
    z = np.concatenate([zl, z0])
    w = np.concatenate([-coef, coef])
    E, Ef = accumulate_expected_features(cache, k, z, w)
    return -F + E, Ef


def softmax_masked(logits: np.ndarray, mask: np.ndarray) -> np.ndarray:
    x = np.where(mask, logits, -np.inf)
    x = x - np.max(x, axis=-1, keepdims=True)
    p = np.exp(x)
    return p / np.sum(p, axis=-1, keepdims=True)


def trajectory_objective(cache: RiccatiCache, M: np.ndarray, batch: ReachBatch, with_grad: bool = True):
    """Mean full-trajectory log-likelihood of the true goals (Gaurav eq. 7) and its gradient
    (Gaurav eq. 8: expected minus observed features). Returns (value, dM, dMf)."""
    E = batch.n_episodes
    ep = np.arange(E)
    goals = batch.goals[ep, batch.true_goal]
    ll, parts = batch_logliks(cache, M, batch, ep, batch.length, goals, batch.length)
    val = float(np.mean(ll))
    if not with_grad:
        return val, None, None
    dM, dMf = batch_gradient(cache, batch, parts, np.full(E, 1.0 / E))
    return val, dM, dMf


def goal_objective(cache: RiccatiCache, M: np.ndarray, batch: ReachBatch, fractions, with_grad: bool = True,
                   log_prior: np.ndarray | None = None):
    """Mean goal log-likelihood ``log P(g* | s_{1:n})`` over episodes and observed fractions with
    each episode's own length as horizon (Gaurav Theorem 3.2, Algorithm 1). ``log_prior`` (E, F, Gmax)
    is an optional fixed log prior. Returns (value, dM, dMf, posteriors (E, F, Gmax))."""
    n_obs = batch.observed_counts(fractions)
    E, F = n_obs.shape
    G = batch.goals.shape[1]
    ep = np.broadcast_to(np.arange(E)[:, None, None], (E, F, G)).ravel()
    n = np.broadcast_to(n_obs[:, :, None], (E, F, G)).ravel()
    goals = np.broadcast_to(batch.goals[:, None, :, :], (E, F, G, 3)).reshape(-1, 3)
    mask = np.broadcast_to(batch.goal_mask[:, None, :], (E, F, G))
    keep = mask.ravel()
    T = batch.length[ep]
    ll_all = np.full(E * F * G, -np.inf)
    ll, parts = batch_logliks(cache, M, batch, ep[keep], n[keep], goals[keep], T[keep])
    ll_all[keep] = ll
    logits = ll_all.reshape(E, F, G)
    if log_prior is not None:
        logits = logits + log_prior
    post = softmax_masked(logits, mask)
    true = batch.true_goal
    p_true = post[np.arange(E), :, true]
    val = float(np.mean(np.log(np.maximum(p_true, 1e-300))))
    if not with_grad:
        return val, None, None, post
    onehot = np.zeros((E, F, G))
    onehot[np.arange(E), :, true] = 1.0
    coef = ((onehot - post) / (E * F)).ravel()[keep]
    dM, dMf = batch_gradient(cache, batch, parts, coef)
    return val, dM, dMf, post
