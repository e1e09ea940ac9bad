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

from dataclasses import dataclass, field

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
    weight = np.asarray(weight, dtype=float)
    return accumulate_second_moments(cache, k, weight[:, None, None] * z[:, :, None] * z[:, None, :], weight)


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
    terms: dict = field(default_factory=dict, repr=False)  # SampleTerms per objective, built once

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

    def subset(self, episodes: np.ndarray) -> "ReachBatch":
        """A batch of some of the episodes (for mini-batch shards)."""
        states = [self.states[self.offset[e]:self.offset[e] + self.length[e]] for e in episodes]
        goals = [self.goals[e][self.goal_mask[e]] for e in episodes]
        return ReachBatch.build(states, goals, list(self.true_goal[episodes]))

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


@dataclass
class SampleTerms:
    """Everything about samples (episode e_i, n_i observed states, goal g_i, assumed length T_i)
    that does not depend on the parameters, computed once and reused by every training step."""

    rows: np.ndarray  # prefix row of each sample (N,)
    ww: np.ndarray  # sum of w0 w0^T over observed transitions, flattened (N, 169)
    w: np.ndarray  # sum of w0 (N, 13)
    eg: np.ndarray  # [0; x_g] (N, 13)
    transitions: np.ndarray  # n_i - 1 (N,)
    z0: np.ndarray
    zl: np.ndarray  # first and last observed goal-relative states (N, 10)
    zz0: np.ndarray
    zzl: np.ndarray  # their outer products, flattened (N, 100)
    k0: np.ndarray
    kl: np.ndarray  # their time-to-go T-1 and T-n (N,)
    injection: tuple = field(default=(), repr=False)  # starts sorted by time-to-go, for the one pass

    def __post_init__(self):
        k = np.concatenate([self.kl, self.k0])
        order = np.argsort(k, kind="stable")
        ks = k[order]
        starts = np.nonzero(np.r_[True, ks[1:] != ks[:-1]])[0]
        zz = np.concatenate([self.zzl, self.zz0])[order]
        self.injection = (order, ks[starts], starts, zz, k)

    @classmethod
    def build(cls, batch: "ReachBatch", episode: np.ndarray, n_obs: np.ndarray, goals: np.ndarray,
              T: np.ndarray) -> "SampleTerms":
        o = batch.offset[episode]
        rows = o + n_obs - 1
        xg = np.zeros((len(goals), N_STATE))
        xg[:, :3] = goals
        z0 = batch.states[o] - xg
        zl = batch.states[rows] - xg
        return cls(rows=rows, ww=batch.prefix_ww[rows].reshape(len(rows), -1), w=batch.prefix_w[rows],
                   eg=_shifted_goal_w(goals), transitions=(n_obs - 1).astype(float), z0=z0, zl=zl,
                   zz0=(z0[:, :, None] * z0[:, None, :]).reshape(len(z0), -1),
                   zzl=(zl[:, :, None] * zl[:, None, :]).reshape(len(zl), -1), k0=T - 1, kl=T - n_obs)


def terms_logliks(cache: RiccatiCache, M: np.ndarray, t: SampleTerms) -> np.ndarray:
    """Value-difference log-likelihoods (Gaurav eq. 12) of the samples, (N,):
    ``-tr(M F_obs) - z_l^T P_{T-n} z_l + c_{T-n} + z_0^T P_{T-1} z_0 - c_{T-1}``."""
    Meg = t.eg @ M
    cost = t.ww @ M.ravel() - 2.0 * np.sum(Meg * t.w, axis=1) + t.transitions * np.sum(Meg * t.eg, axis=1)
    P = cache.P.reshape(len(cache.P), -1)
    v_last = -np.sum(t.zzl * P[t.kl], axis=1) + cache.c[t.kl]
    v_first = -np.sum(t.zz0 * P[t.k0], axis=1) + cache.c[t.k0]
    return -cost + v_last - v_first


def observed_feature_sum(batch: "ReachBatch", t: SampleTerms, coef: np.ndarray) -> np.ndarray:
    """``sum_i coef_i F_obs,i`` (Gaurav eq. 9) from the goal-free prefix sums: with
    ``w = w0 - e_g``, ``sum w w^T = S2 - S1 e_g^T - e_g S1^T + n e_g e_g^T``."""
    w_rows = np.bincount(t.rows, weights=coef, minlength=len(batch.prefix_ww))
    used = np.nonzero(w_rows)[0]
    F = np.tensordot(w_rows[used], batch.prefix_ww[used], axes=1)
    cross = (coef[:, None] * t.w).T @ t.eg
    return F - cross - cross.T + ((coef * t.transitions)[:, None] * t.eg).T @ t.eg


def terms_gradient(cache: RiccatiCache, batch: "ReachBatch", t: SampleTerms, coef: np.ndarray):
    """``sum_i coef_i * d log P_i / d(M, Mf)`` (Lemma 3.1), one pass for all expectations."""
    F = observed_feature_sum(batch, t, coef)
    order, k_unique, starts, zz_sorted, k = t.injection
    w = np.concatenate([-coef, coef])
    Z = np.add.reduceat(w[order][:, None] * zz_sorted, starts, axis=0).reshape(-1, N_STATE, N_STATE)
    E, Ef = _one_pass(cache, k_unique, Z, np.bincount(k, weights=w))
    return -F + E, Ef


def accumulate_second_moments(cache: RiccatiCache, k: np.ndarray, weighted_zz: np.ndarray, weight: np.ndarray):
    """The one-pass accumulation of ``accumulate_expected_features`` from weighted second moments
    ``w_i z_i z_i^T`` (N, 10, 10) injected at time-to-go ``k_i``."""
    k = np.asarray(k, dtype=int)
    if not len(k):
        return np.zeros((N_W, N_W)), np.zeros((N_STATE, N_STATE))
    order = np.argsort(k, kind="stable")
    ks = k[order]
    starts = np.nonzero(np.r_[True, ks[1:] != ks[:-1]])[0]
    Z = np.add.reduceat(weighted_zz[order], starts, axis=0)
    return _one_pass(cache, ks[starts], Z, np.bincount(k, weights=weight))


def _one_pass(cache: RiccatiCache, k_unique: np.ndarray, Z_unique: np.ndarray, s_inj: np.ndarray):
    """Forward in time (down in time-to-go) from the largest injection: see the module docstring."""
    k_top = int(k_unique[-1])
    Z = np.zeros((k_top + 1, N_STATE, N_STATE))
    Z[k_unique] = Z_unique
    s_inj = np.pad(s_inj, (0, k_top + 1 - len(s_inj)))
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


def batch_logliks(cache: RiccatiCache, M: np.ndarray, batch: "ReachBatch", episode: np.ndarray,
                  n_obs: np.ndarray, goals: np.ndarray, T: np.ndarray):
    """Log-likelihoods of samples built on the fly: ``(loglik (N,), terms)``."""
    terms = SampleTerms.build(batch, episode, n_obs, goals, T)
    return terms_logliks(cache, M, terms), terms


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
    key = ("trajectory",)
    if key not in batch.terms:
        goals = batch.goals[ep, batch.true_goal]
        batch.terms[key] = SampleTerms.build(batch, ep, batch.length, goals, batch.length)
    terms = batch.terms[key]
    ll = terms_logliks(cache, M, terms)
    val = float(np.mean(ll))
    if not with_grad:
        return val, None, None
    dM, dMf = terms_gradient(cache, batch, terms, np.full(E, 1.0 / E))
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
    key = ("goal", tuple(float(f) for f in fractions))
    if key not in batch.terms:
        T = batch.length[ep]
        batch.terms[key] = SampleTerms.build(batch, ep[keep], n[keep], goals[keep], T[keep])
    terms = batch.terms[key]
    ll_all = np.full(E * F * G, -np.inf)
    ll_all[keep] = terms_logliks(cache, M, terms)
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
    dM, dMf = terms_gradient(cache, batch, terms, coef)
    return val, dM, dMf, post


def goal_objective_hypotheses(cache: RiccatiCache, M: np.ndarray, batch: ReachBatch, fractions,
                              lengths: np.ndarray, log_h: np.ndarray, with_grad: bool = True):
    """Goal log-likelihood with the reach length unknown, as the served posterior sees it: the
    likelihood of each goal is marginalised over horizon hypotheses ``T_h`` (``lengths``, (H,)) with
    prior ``log_h`` (E, Gmax, H) (Gaurav Theorem 3.2 applied to ``log sum_h P(h|g) P(s|g,h)``):

        d log P(g* | s) = sum_g (1[g = g*] - P(g | s)) sum_h P(h | g, s) d log P(s | g, h)

    A hypothesis shorter than the observed prefix has probability zero; an observed prefix longer
    than every hypothesis carries no evidence (the served posterior holds its last value there) and
    is left out. Returns (value, dM, dMf, posteriors (E, F, Gmax))."""
    n_obs = batch.observed_counts(fractions)
    E, F = n_obs.shape
    covered = n_obs <= int(np.max(lengths))  # (E, F)
    if not np.all(covered):
        n_obs = np.where(covered, n_obs, 2)  # placeholder prefix, weight zero below
    G = batch.goals.shape[1]
    lengths = np.asarray(lengths, dtype=int)
    ep = np.broadcast_to(np.arange(E)[:, None, None], (E, F, G)).ravel()
    gi = np.broadcast_to(np.arange(G)[None, None, :], (E, F, G)).ravel()
    n = np.broadcast_to(n_obs[:, :, None], (E, F, G)).ravel()
    mask = np.broadcast_to(batch.goal_mask[:, None, :], (E, F, G))
    keep = mask.ravel()
    key = ("goal-hypotheses", tuple(float(f) for f in fractions), tuple(int(x) for x in lengths))
    if key not in batch.terms:
        goals = np.broadcast_to(batch.goals[:, None, :, :], (E, F, G, 3)).reshape(-1, 3)
        T = batch.length[ep]
        batch.terms[key] = SampleTerms.build(batch, ep[keep], n[keep], goals[keep], T[keep])
    t = batch.terms[key]
    ep_k, g_k, n_k = ep[keep], gi[keep], n[keep]
    Meg = t.eg @ M
    cost = t.ww @ M.ravel() - 2.0 * np.sum(Meg * t.w, axis=1) + t.transitions * np.sum(Meg * t.eg, axis=1)
    P = cache.P.reshape(len(cache.P), -1)
    kl = lengths[None, :] - n_k[:, None]  # (N, H)
    valid = kl >= 0
    kl_safe = np.where(valid, kl, 0)
    k0 = np.broadcast_to(lengths[None, :] - 1, kl.shape)
    Vl = -np.take_along_axis(t.zzl @ P.T, kl_safe, axis=1) + cache.c[kl_safe]
    V0 = -(t.zz0 @ P[lengths - 1].T) + cache.c[lengths - 1][None, :]
    a = np.where(valid, (-cost)[:, None] + Vl - V0 + log_h[ep_k, g_k], -np.inf)  # (N, H)
    amax = np.max(a, axis=1, keepdims=True)
    amax = np.where(np.isfinite(amax), amax, 0.0)
    w_h = np.exp(a - amax)
    lse = amax[:, 0] + np.log(np.sum(w_h, axis=1))
    ll_all = np.full(E * F * G, -np.inf)
    ll_all[keep] = lse
    post = softmax_masked(ll_all.reshape(E, F, G), mask)
    true = batch.true_goal
    n_cov = max(int(covered.sum()), 1)
    val = float(np.sum(np.where(covered, np.log(np.maximum(post[np.arange(E), :, true], 1e-300)), 0.0)) / n_cov)
    if not with_grad:
        return val, None, None, post
    onehot = np.zeros((E, F, G))
    onehot[np.arange(E), :, true] = 1.0
    coef = ((onehot - post) * covered[:, :, None] / n_cov).ravel()[keep]
    with np.errstate(invalid="ignore"):
        p_h = np.where(valid, w_h / np.sum(w_h, axis=1, keepdims=True), 0.0)
    c_ih = coef[:, None] * p_h
    Fo = observed_feature_sum(batch, t, coef)
    K1 = len(cache.P)
    N = len(coef)
    rows = np.repeat(np.arange(N), len(lengths))
    Sl = np.bincount(rows * K1 + kl_safe.ravel(), weights=-c_ih.ravel(), minlength=N * K1).reshape(N, K1)
    S0 = np.bincount(rows * K1 + k0.ravel(), weights=c_ih.ravel(), minlength=N * K1).reshape(N, K1)
    Z = (Sl.T @ t.zzl + S0.T @ t.zz0).reshape(K1, N_STATE, N_STATE)
    s_inj = Sl.sum(axis=0) + S0.sum(axis=0)
    E_phi, Ef = _one_pass(cache, np.arange(K1), Z, s_inj)
    return val, -Fo + E_phi, Ef, post
