"""Grid MDP, soft value iteration, policy, visitation and likelihoods (daemon/model/grid.py)."""
from __future__ import annotations

import numpy as np
import pytest

from intentd.daemon.model.grid import (
    ACTION_SETS,
    SPEED_CHORD_SAMPLES,
    CellTracker,
    GridSpec,
    causal_speeds,
    expected_arrivals,
    fill_steps,
    goal_objective,
    log_policy,
    logsumexp,
    occupancy,
    path_loglik_policy,
    path_loglik_value,
    policy,
    soft_value_iteration,
    trajectory_objective,
    trajectory_to_cells,
    walk_logliks,
)


def small_spec(nu=6, nv=6, actions="mitra5") -> GridSpec:
    return GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (nu, nv), (0.02 * nu, 0.02 * nv), actions)


def problem(seed=0, nu=6, nv=6, G=3, K=15, actions="mitra5", radius=0.0):
    spec = small_spec(nu, nv, actions)
    nxt, valid = spec.transitions()
    rng = np.random.default_rng(seed)
    goals = np.column_stack([rng.uniform(0, 0.02 * nu, G), rng.uniform(0.6, 1.0, G) * 0.02 * nv, np.zeros(G)])
    mask = spec.goal_mask(goals, radius)
    r = -rng.uniform(0.1, 2.0, (G, spec.n_states))
    return spec, nxt, valid, mask, r, K


def sample_walks(pi, nxt, mask, K, n, seed=1):
    """Walks drawn from the MaxEnt policy itself, each from a feasible random start."""
    rng = np.random.default_rng(seed)
    G, S = mask.shape
    walks, goal_index = [], []
    while len(walks) < n:
        g = len(walks) % G
        s = int(rng.integers(S))
        if mask[g, s] or pi[K, g, s].sum() == 0:
            continue
        states = [s]
        for j in range(K):
            if mask[g, s]:
                break
            p = pi[K - j, g, s]
            a = int(rng.choice(len(p), p=p / p.sum()))
            s = int(nxt[s, a])
            states.append(s)
        assert mask[g, states[-1]], "a policy walk must end in its goal region"
        walks.append(np.array(states))
        goal_index.append(g)
    return walks, np.array(goal_index)


# ---------------------------------------------------------------------- geometry
def test_cells_round_trip_and_up_is_away_from_the_user():
    spec = small_spec()
    centres = spec.centres()
    assert np.array_equal(spec.to_states(centres), np.arange(spec.n_states))
    near, far = spec.to_states(np.array([[0.05, 0.01, 0.0], [0.05, 0.11, 0.0]]))
    assert spec.state_ij([far])[0][1] > spec.state_ij([near])[0][1]
    up = [a for a, (name, _, _) in enumerate(spec.actions) if name == "up"][0]
    nxt, valid = spec.transitions()
    assert np.allclose(spec.centres([nxt[near, up]]) - spec.centres([near]), [[0.0, 0.02, 0.0]])
    # projection drops the plane normal; outside positions clamp to the border
    assert spec.to_states(np.array([[0.05, 0.01, 3.0]]))[0] == near
    assert spec.to_states(np.array([[-5.0, 9.0, 0.0]]))[0] == (spec.shape[1] - 1) * spec.shape[0]


def test_from_data_infers_forward_and_covers_points():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, 50), rng.uniform(0.4, 1.1, 50), rng.uniform(0, 0.1, 50)])
    spec = GridSpec.from_data(pts, np.array([0.0, 0.6, 0.05]), resolution=(20, 25), extent=None, plane="xy")
    assert np.allclose(spec.forward, [0, 1, 0]) and np.allclose(spec.lateral, [1, 0, 0])
    uv = spec.plane_coords(pts)
    assert np.all(uv >= 0) and np.all(uv < np.array(spec.extent))
    with pytest.raises(ValueError, match="plane"):
        GridSpec.from_data(pts, np.ones(3), plane="xx")
    assert GridSpec.from_dict(spec.to_dict()).to_dict() == spec.to_dict()
    with pytest.raises(ValueError, match="grid.shape"):
        GridSpec.from_dict({**spec.to_dict(), "shape": [3]})


def test_a_fitted_grid_lies_in_the_hand_samples_plane_and_clamps_nothing():
    """The default grid: the principal plane of the hand samples (here a table tilted by 20
    degrees about x), square cells of the given size, goals and samples inside with the margin."""
    rng = np.random.default_rng(1)
    tilt = np.deg2rad(20.0)
    lateral_w, forward_w = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.cos(tilt), np.sin(tilt)])
    plane_pts = rng.uniform(-0.3, 0.3, (400, 1)) * lateral_w + rng.uniform(0.0, 0.7, (400, 1)) * forward_w
    hand = plane_pts + rng.normal(0.0, 0.005, (400, 3)) * np.cross(lateral_w, forward_w)
    goals = np.array([[-0.25, 0.8 * np.cos(tilt), 0.8 * np.sin(tilt)], [0.3, 0.75 * np.cos(tilt), 0.75 * np.sin(tilt)]])
    pts = np.vstack([hand, goals])
    spec = GridSpec.from_data(pts, forward_w, cell_size=0.025, margin=0.05, plane_points=hand)
    assert abs(spec.normal @ np.cross(lateral_w, forward_w)) > 0.999  # the tilted table's normal
    assert spec.forward @ forward_w > 0.999
    assert spec.cell_size == pytest.approx((0.025, 0.025))
    assert spec.outside_fraction(pts) == 0.0
    uv = spec.plane_coords(pts)
    assert uv.min() >= 0.05 - 1e-9 and np.all(np.array(spec.extent) - uv.max(axis=0) >= 0.05 - 1e-9)
    # a fixed 0.3 m grid over the same data clamps most of it, and says how much
    small = GridSpec.from_data(pts, forward_w, extent=(0.3, 0.3), plane_points=hand)
    assert small.outside_fraction(pts) > 0.3
    with pytest.raises(ValueError, match="line"):
        GridSpec.from_data(pts, forward_w, plane_points=np.outer(np.linspace(0, 1, 10), forward_w))


def test_transitions_respect_the_grid_edges():
    spec = small_spec(4, 3)
    nxt, valid = spec.transitions()
    ij = spec.state_ij(np.arange(spec.n_states))
    for a, (_, du, dv) in enumerate(spec.actions):
        inside = (ij[:, 0] + du >= 0) & (ij[:, 0] + du < 4) & (ij[:, 1] + dv >= 0) & (ij[:, 1] + dv < 3)
        assert np.array_equal(valid[:, a], inside)
        moved = spec.state_ij(nxt[valid[:, a], a]) - ij[valid[:, a]]
        assert np.all(moved == [du, dv])


# ---------------------------------------------------------------------- cell walks
def test_walk_collapses_duplicates_fills_jumps_and_uses_allowed_actions():
    spec = small_spec(10, 10)
    nxt, valid = spec.transitions()
    rng = np.random.default_rng(3)
    t = np.linspace(0, 1, 40)
    hand = np.column_stack([0.03 + 0.12 * t ** 2, 0.01 + 0.18 * t, np.zeros_like(t)])
    hand[:, :2] += rng.normal(0, 0.004, (40, 2))  # jitter, including backward moves
    hand[20:] += [0.04, 0.0, 0.0]  # a lateral jump of two cells
    walk = trajectory_to_cells(spec, hand)
    assert len(walk.states) == len(walk.actions) + 1
    assert np.all(walk.states[1:] != walk.states[:-1])  # no duplicates
    assert np.all(valid[walk.states[:-1], walk.actions])
    assert np.array_equal(nxt[walk.states[:-1], walk.actions], walk.states[1:])
    rows = spec.state_ij(walk.states)[:, 1]
    assert np.all(np.diff(rows) >= 0)  # forward-only: backward jitter is clamped
    assert walk.steps_at[0] == 0 and walk.steps_at[-1] == len(walk.actions)
    assert np.all(np.diff(walk.steps_at) >= 0)
    # the tracker, fed one sample at a time, produces the same steps
    tracker = CellTracker(spec)
    steps = [st for p in hand for st in tracker.push(p)]
    assert [s for s, _ in steps] == walk.states[:-1].tolist()
    assert [a for _, a in steps] == walk.actions.tolist()


def test_fill_rule_goes_diagonal_then_straight_and_drops_unreachable_targets():
    spec = small_spec(10, 10)
    names = [n for n, _, _ in spec.actions]
    steps = fill_steps(spec, (2, 2), (5, 3))
    assert [names[a] for _, a in steps] == ["up-right", "right", "right"]
    assert fill_steps(spec, (2, 5), (2, 3)) == []  # behind a forward-only agent: dropped
    four = small_spec(10, 10, "four")
    assert len(fill_steps(four, (2, 5), (2, 3))) == 2


# ---------------------------------------------------------------------- value iteration
def brute_force_values(spec, r, mask, K):
    """V_K(s) by enumerating every admissible path of at most K steps (first entry ends it)."""
    nxt, valid = spec.transitions()
    G, S = r.shape
    V = np.full((G, S), -np.inf)
    for g in range(G):
        for s in range(S):
            if mask[g, s]:
                V[g, s] = 0.0
                continue
            scores = []
            frontier = [(s, 0.0)]
            for _ in range(K):
                new = []
                for c, score in frontier:
                    for a in range(spec.n_actions):
                        if valid[c, a]:
                            n = nxt[c, a]
                            if mask[g, n]:
                                scores.append(score + r[g, n])
                            else:
                                new.append((n, score + r[g, n]))
                frontier = new
            if scores:
                V[g, s] = logsumexp(np.array(scores))
    return V


@pytest.mark.parametrize("actions", ["mitra5", "four"])
def test_values_equal_path_enumeration(actions):
    spec, nxt, valid, mask, r, _ = problem(seed=2, nu=4, nv=3, G=2, actions=actions)
    K = 6
    V = soft_value_iteration(r, mask, nxt, valid, K)
    assert np.allclose(V[K], brute_force_values(spec, r, mask, K), rtol=0, atol=1e-12, equal_nan=False)
    assert np.array_equal(np.isfinite(V[K]), np.isfinite(brute_force_values(spec, r, mask, K)))


def test_values_closed_form_on_a_three_by_two_grid():
    spec = small_spec(3, 2)
    nxt, valid = spec.transitions()
    r = np.array([[-0.3, -0.7, -1.1, -0.2, -0.5, -0.9]])  # states j * 3 + i
    goal = 4  # cell (1, 1), top middle
    mask = np.zeros((1, 6), bool)
    mask[0, goal] = True
    V = soft_value_iteration(r, mask, nxt, valid, 2)
    rg = r[0, goal]
    # from (1, 0): up; or left/right then a diagonal; or up-left/up-right then lateral
    expected = np.log(np.exp(rg) + sum(np.exp(r[0, c] + rg) for c in (0, 2, 3, 5)))
    assert V[2, 0, 1] == pytest.approx(expected, abs=1e-14)
    assert V[1, 0, 1] == pytest.approx(rg, abs=1e-14)
    assert V[2, 0, goal] == 0.0


def test_stable_for_huge_negative_rewards_and_long_horizons():
    spec, nxt, valid, mask, _, _ = problem(seed=4, nu=12, nv=12, G=2)
    r = np.full((2, spec.n_states), -1e4)
    K = 500
    V = soft_value_iteration(r, mask, nxt, valid, K)
    assert not np.any(np.isnan(V))
    pi = policy(V, r, mask, nxt, valid)
    assert not np.any(np.isnan(pi))
    # exact for rewards this large: -1e4 per step of the shortest admissible paths plus the log
    # of their number (the longer paths are smaller by a factor e^-1e4); both by a tropical DP
    dist = np.where(mask, 0.0, np.inf)
    count = mask.astype(float)
    for _ in range(K):
        d_next = np.where(valid[None], dist[:, nxt], np.inf)  # (G, S, A)
        best = d_next.min(axis=2)
        c_next = np.where(valid[None] & (d_next == best[:, :, None]), count[:, nxt], 0.0).sum(axis=2)
        dist = np.where(mask, 0.0, best + 1)
        count = np.where(mask, 1.0, c_next)
    finite = np.isfinite(dist) & ~mask
    assert finite.sum() > 50
    assert np.array_equal(np.isfinite(V[K]), np.isfinite(dist))
    assert np.allclose(V[K][finite], -1e4 * dist[finite] + np.log(count[finite]), rtol=0, atol=1e-8)
    rows = pi[K].sum(-1)
    assert np.allclose(rows[finite], 1.0)


def test_policy_rows_sum_to_one_where_the_goal_is_reachable():
    spec, nxt, valid, mask, r, K = problem(seed=5)
    V = soft_value_iteration(r, mask, nxt, valid, K)
    pi = policy(V, r, mask, nxt, valid)
    rows = pi.sum(-1)
    live = np.isfinite(V) & ~mask[None]
    assert np.allclose(rows[1:][live[1:]], 1.0, atol=1e-12)
    assert np.all(rows[1:][~live[1:]] == 0.0)
    assert np.all(pi[:, :, ~valid] == 0.0)  # never off the grid
    assert np.all(pi[0] == 0.0)


def test_occupancy_sums_to_the_horizon():
    spec, nxt, valid, mask, r, K = problem(seed=6)
    V = soft_value_iteration(r, mask, nxt, valid, K)
    pi = policy(V, r, mask, nxt, valid)
    start = np.zeros_like(r)
    feasible = np.isfinite(V[K]) & ~mask
    s0 = [int(np.flatnonzero(feasible[g])[0]) for g in range(len(r))]
    start[np.arange(len(r)), s0] = 1.0
    D = occupancy(pi, nxt, start, mask)
    assert np.allclose(D.sum(axis=2), 1.0)  # each step is a distribution
    assert np.allclose(D[1:].sum(axis=(0, 2)), K)  # the horizon
    assert np.allclose(D[K][~mask], 0.0)  # everyone has arrived by time-to-go 0


def test_expected_arrivals_are_the_derivative_of_the_value():
    """Gaurav Lemma 2.2: d V_K(s) / d r(x) = expected arrivals in x."""
    spec, nxt, valid, mask, r, K = problem(seed=7)
    V = soft_value_iteration(r, mask, nxt, valid, K)
    pi = policy(V, r, mask, nxt, valid)
    g, s = 1, int(np.flatnonzero(np.isfinite(V[K, 1]) & ~mask[1])[0])
    sources = np.zeros((K + 1,) + r.shape)
    sources[0, g, s] = 1.0
    arrivals = expected_arrivals(pi, nxt, sources, mask)
    eps = 1e-6
    for x in range(spec.n_states):
        rp, rm = r.copy(), r.copy()
        rp[g, x] += eps
        rm[g, x] -= eps
        fd = (soft_value_iteration(rp, mask, nxt, valid, K)[K, g, s]
              - soft_value_iteration(rm, mask, nxt, valid, K)[K, g, s]) / (2 * eps)
        assert arrivals[g, x] == pytest.approx(fd, abs=1e-7)
    assert np.all(arrivals[0] == 0.0)


# ---------------------------------------------------------------------- likelihoods
def test_policy_product_equals_value_difference():
    """Mitra eq. 8: the two forms agree for deterministic transitions, on every prefix."""
    spec, nxt, valid, mask, r, K = problem(seed=8)
    V = soft_value_iteration(r, mask, nxt, valid, K)
    lp = log_policy(V, r, mask, nxt, valid)
    walks, goal_index = sample_walks(np.exp(lp), nxt, mask, K, 12)
    for w in walks:
        actions = np.array([int(np.flatnonzero((nxt[a_from] == b) & valid[a_from])[0]) for a_from, b in zip(w[:-1], w[1:])])
        for m in range(1, len(w)):
            prod = path_loglik_policy(lp, w[: m + 1], actions[:m])
            diff = path_loglik_value(V, r, w[: m + 1])
            both = np.isfinite(prod)
            assert np.array_equal(both, np.isfinite(diff))
            assert np.allclose(prod[both], diff[both], atol=1e-10)
    steps = np.array([len(w) - 1 for w in walks]) // 2 + 1
    ll = walk_logliks(V, r, walks, steps)
    for n, w in enumerate(walks):
        expect = path_loglik_value(V, r, w[: steps[n] + 1])
        assert np.array_equal(np.isfinite(ll[n]), np.isfinite(expect))
        assert np.allclose(ll[n][np.isfinite(expect)], expect[np.isfinite(expect)])


def test_walk_through_the_goal_is_impossible_under_the_strict_policy():
    spec, nxt, valid, mask, r, K = problem(seed=9, G=1)
    V = soft_value_iteration(r, mask, nxt, valid, K)
    lp = log_policy(V, r, mask, nxt, valid)
    goal = int(np.flatnonzero(mask[0])[0])
    a = int(np.flatnonzero(valid[goal])[0])
    below = [s for s in range(spec.n_states) if np.any((nxt[s] == goal) & valid[s]) and np.isfinite(V[K, 0, s])][0]
    a_in = int(np.flatnonzero((nxt[below] == goal) & valid[below])[0])
    states = np.array([below, goal, nxt[goal, a]])
    assert path_loglik_policy(lp, states, np.array([a_in, a]))[0] == -np.inf


def finite_difference(f, r, cells, eps=1e-6):
    out = []
    for g, x in cells:
        rp, rm = r.copy(), r.copy()
        rp[g, x] += eps
        rm[g, x] -= eps
        out.append((f(rp) - f(rm)) / (2 * eps))
    return np.array(out)


def test_trajectory_and_goal_objective_gradients_match_finite_differences():
    spec, nxt, valid, mask, r, K = problem(seed=10)
    V = soft_value_iteration(r, mask, nxt, valid, K)
    walks, y = sample_walks(policy(V, r, mask, nxt, valid), nxt, mask, K, 9)
    steps = np.array([max(1, (len(w) - 1) * 2 // 3) for w in walks])
    value, grad = trajectory_objective(r, mask, nxt, valid, K, walks, y)
    gvalue, ggrad = goal_objective(r, mask, nxt, valid, K, walks, steps, y)
    rng = np.random.default_rng(0)
    cells = [(int(rng.integers(3)), int(rng.integers(spec.n_states))) for _ in range(12)]
    cells += [(int(y[0]), int(walks[0][1])), (int(y[1]), int(walks[1][-1]))]
    fd = finite_difference(lambda rr: trajectory_objective(rr, mask, nxt, valid, K, walks, y)[0], r, cells)
    assert np.allclose([grad[c] for c in cells], fd, atol=1e-7)
    fd = finite_difference(lambda rr: goal_objective(rr, mask, nxt, valid, K, walks, steps, y)[0], r, cells)
    assert np.allclose([ggrad[c] for c in cells], fd, atol=1e-7)
    assert np.abs(grad).max() > 1e-3 and np.abs(ggrad).max() > 1e-3  # not vacuous
    assert value < 0 and gvalue <= 0


def test_value_iteration_rejects_bad_input():
    spec, nxt, valid, mask, r, K = problem()
    with pytest.raises(ValueError, match="finite"):
        soft_value_iteration(np.where(mask, np.nan, r), mask, nxt, valid, K)
    with pytest.raises(ValueError, match="goal_mask"):
        soft_value_iteration(r, mask[:1], nxt, valid, K)
    with pytest.raises(ValueError, match="horizon"):
        soft_value_iteration(r, mask, nxt, valid, 0)
    assert set(ACTION_SETS) >= {"mitra5", "four", "king8"}
    assert [n for n, _, _ in ACTION_SETS["mitra5"]] == ["up", "left", "right", "up-left", "up-right"]


# ---------------------------------------------------------------------- speed-binned states
def binned_spec(nu=5, nv=4, edges=(0.2, 0.5)):
    return GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (nu, nv), (0.02 * nu, 0.02 * nv), "mitra5", edges)


def test_speed_binned_transitions_move_the_cell_and_change_the_bin_by_at_most_one():
    spec = binned_spec()
    C, B = spec.n_cells, spec.n_speeds
    assert (B, spec.n_states, spec.n_actions) == (3, 3 * C, 15)
    nxt, valid = spec.transitions()
    cell_nxt, cell_valid = small_spec(5, 4).transitions()
    for state in range(spec.n_states):
        b, c = divmod(state, C)
        for action in range(spec.n_actions):
            move, change = divmod(action, 3)
            change -= 1
            ok = cell_valid[c, move] and 0 <= b + change < B
            assert valid[state, action] == ok
            if ok:
                assert nxt[state, action] == (b + change) * C + cell_nxt[c, move]
    goals = np.array([[0.05, 0.07, 0.0]])
    mask = spec.goal_mask(goals, 0.0)
    assert mask.shape == (1, spec.n_states) and mask.sum() == B  # absorbing at every speed


def test_values_of_a_speed_binned_grid_equal_path_enumeration():
    spec = binned_spec(3, 3, (0.3,))
    nxt, valid = spec.transitions()
    rng = np.random.default_rng(11)
    r = -rng.uniform(0.1, 1.5, (2, spec.n_states))
    mask = spec.goal_mask(np.array([[0.01, 0.05, 0.0], [0.05, 0.03, 0.0]]), 0.0)
    V = soft_value_iteration(r, mask, nxt, valid, 4)
    assert np.allclose(V[4], brute_force_values(spec, r, mask, 4), atol=1e-12)


def test_causal_speed_and_binned_walks_are_the_same_batch_and_streaming():
    spec = binned_spec(12, 12, (0.15, 0.3, 0.45))
    nxt, valid = spec.transitions()
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.025, 0.04, 40))
    tau = (t - t[0]) / (t[-1] - t[0])
    path = np.column_stack([0.05 + 0.1 * tau, 0.01 + 0.2 * (10 * tau**3 - 15 * tau**4 + 6 * tau**5), np.zeros(40)])
    hand = path + rng.normal(0, 0.002, path.shape)
    speeds = causal_speeds(spec, t, hand)
    # uniform motion: exactly its speed once the window is full
    line = np.column_stack([0.3 * t, 0.4 * t, np.zeros(40)])
    assert np.allclose(causal_speeds(spec, t, line)[1:], 0.5)
    walk = trajectory_to_cells(spec, hand, t)
    assert np.all(valid[walk.states[:-1], walk.actions])
    assert np.array_equal(nxt[walk.states[:-1], walk.actions], walk.states[1:])
    bins = walk.states // spec.n_cells
    assert np.all(np.abs(np.diff(bins)) <= 1)
    assert bins.max() >= 2  # the walk does speed up
    tracker = CellTracker(spec)
    steps = [st for p, ti in zip(hand, t) for st in tracker.push(p, ti)]
    assert [s for s, _ in steps] == walk.states[:-1].tolist()
    assert [a for _, a in steps] == walk.actions.tolist()
    # each step's bin moves towards the bin of the sample that caused it
    sample_bins = spec.speed_bins(speeds)
    for n in np.flatnonzero(np.diff(walk.steps_at)) + 1:
        assert abs(sample_bins[n] - bins[walk.steps_at[n]]) <= abs(sample_bins[n] - bins[walk.steps_at[n - 1]])
    with pytest.raises(ValueError, match="sample time"):
        trajectory_to_cells(spec, hand)
    with pytest.raises(ValueError, match="speed edges"):
        binned_spec(edges=(0.5, 0.2))
    assert GridSpec.from_dict(spec.to_dict()).speed_edges == spec.speed_edges


def _chord_speeds_by_definition(uv: np.ndarray, t: np.ndarray, chord: float) -> np.ndarray:
    """The chord rule read literally, one sample at a time: the latest earlier sample at least
    ``chord`` away among the SPEED_CHORD_SAMPLES before it, else the oldest of them."""
    speeds = np.zeros(len(t))
    for i in range(1, len(t)):
        window = range(max(i - SPEED_CHORD_SAMPLES, 0), i)
        far = [r for r in window if np.hypot(*(uv[i] - uv[r])) >= chord]
        r = far[-1] if far else window[0]
        speeds[i] = np.hypot(*(uv[i] - uv[r])) / (t[i] - t[r])
    return speeds


def _rest_reach_rest(rng: np.random.Generator, n: int = 90) -> tuple[np.ndarray, np.ndarray]:
    """Irregular sample times (25-40 ms) and a hand at rest, a minimum-jerk reach, at rest, 2 mm jitter."""
    t = np.cumsum(rng.uniform(0.025, 0.04, n))
    tau = np.clip((t - t[10]) / (t[70] - t[10]), 0.0, 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return t, np.column_stack([0.05 + 0.1 * s, 0.02 + 0.3 * s, np.zeros(n)]) + rng.normal(0, 0.002, (n, 3))


def _streamed_speeds(spec: GridSpec, t: np.ndarray, hand: np.ndarray) -> list[float]:
    tracker = CellTracker(spec, track_speed=True)
    streamed = []
    for p, ti in zip(hand, t):
        tracker.push(p, ti)
        streamed.append(tracker.speed)
    return streamed


def _share_speeds_by_definition(uv: np.ndarray, t: np.ndarray, chord: float | None, share: float) -> np.ndarray:
    """The share window read literally: every earlier sample of the last ``share`` of the time
    since the first, back to the chord's reference if that is older, at least the previous sample
    and at most SPEED_CHORD_SAMPLES back; the speed the norm of numpy's least-squares line slope."""
    speeds = np.zeros(len(t))
    for i in range(1, len(t)):
        oldest = max(i - SPEED_CHORD_SAMPLES, 0)
        start = next(j for j in range(i + 1) if t[j] >= t[i] - share * (t[i] - t[0]))
        if chord is not None:
            far = [r for r in range(oldest, i) if np.hypot(*(uv[i] - uv[r])) >= chord]
            start = min(start, far[-1] if far else oldest)
        start = max(min(start, i - 1), oldest)
        slope = np.polyfit(t[start:i + 1], uv[start:i + 1], 1)[0]
        speeds[i] = np.hypot(*slope)
    return speeds


def test_a_share_window_speed_follows_its_rule_batch_and_streaming_and_is_the_same_ratio_at_every_tempo():
    """The least-squares slope over a share of the reach's time (and back to the chord): the
    literal rule, the stream equal to the batch, every speed divided by s exactly when the reach
    is played s times as slowly, uniform motion read exactly; and, its purpose, on a reach twice
    as slow recorded at the same rate it averages the tracker's jitter where the chord's two-point
    difference does not."""
    rng = np.random.default_rng(8)
    t, hand = _rest_reach_rest(rng)
    n = len(t)
    for chord in (0.04, None):
        spec = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), chord, 0.25)
        speeds = causal_speeds(spec, t, hand)
        literal = _share_speeds_by_definition(spec.plane_coords(hand), t, chord, 0.25)
        assert np.allclose(speeds, literal, rtol=1e-9, atol=1e-12)
        assert np.allclose(_streamed_speeds(spec, t, hand), speeds, rtol=1e-12, atol=0)
        for slow in (0.5, 2.0):  # the same windows; the running sums round differently, by ~1e-13
            played = t[0] + slow * (t - t[0])
            assert np.allclose(causal_speeds(spec, played, hand), speeds / slow, rtol=1e-10, atol=0)
        line = np.column_stack([0.3 * t, 0.4 * t, np.zeros(n)])
        assert np.allclose(causal_speeds(spec, t, line)[1:], 0.5, rtol=1e-9)
    # the share reaches back SPEED_CHORD_SAMPLES samples at most: a long reach's window is bounded
    long_t = np.arange(200) / 120.0
    whole = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), None, 1.0)
    bent = np.column_stack([0.1 * long_t**2, np.zeros(200), np.zeros(200)])  # speed 0.2 t, exactly
    assert np.allclose(causal_speeds(whole, long_t, bent)[-1], 0.2 * (long_t[-1] - SPEED_CHORD_SAMPLES / 240.0))
    # jitter: one straight reach at 0.5 m/s twice as slow (0.25 m/s) at 30 Hz, 2 mm of noise
    chord_spec = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), 0.04)
    share_spec = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), 0.04, 0.25)
    slow_t = np.arange(48) / 30.0
    track = np.column_stack([0.25 * slow_t, np.zeros(48), np.zeros(48)])
    errors = {"chord": [], "share": []}
    for _ in range(20):
        noisy = track + rng.normal(0, 0.002, track.shape)
        for name, spec in (("chord", chord_spec), ("share", share_spec)):
            errors[name].append(causal_speeds(spec, slow_t, noisy)[24:] - 0.25)
    rms = {name: float(np.sqrt(np.mean(np.square(e)))) for name, e in errors.items()}
    assert rms["share"] < 0.6 * rms["chord"], rms
    assert GridSpec.from_dict(share_spec.to_dict()).speed_share == 0.25
    assert "speed_share" not in chord_spec.to_dict() and GridSpec.from_dict(chord_spec.to_dict()).speed_share is None
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="speed share"):
            GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), 0.04, bad)
    with pytest.raises(ValueError, match="grid.speed_share"):
        GridSpec.from_dict({**share_spec.to_dict(), "speed_share": True})


def test_a_chord_speed_follows_its_rule_batch_and_streaming_and_is_the_same_ratio_at_every_tempo():
    """Over a chord, a reach played s times as slowly has every speed divided by s exactly (the
    same reference samples), which a fixed time window does not give; a hand at rest never spans
    the chord and is measured over the last SPEED_CHORD_SAMPLES samples."""
    chord = 0.04
    spec = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), chord)
    t, hand = _rest_reach_rest(np.random.default_rng(7))
    speeds = causal_speeds(spec, t, hand)
    assert np.allclose(speeds, _chord_speeds_by_definition(spec.plane_coords(hand), t, chord), rtol=1e-12, atol=0)
    assert np.allclose(_streamed_speeds(spec, t, hand), speeds, rtol=1e-12, atol=0)
    for slow in (0.5, 2.0):
        played = t[0] + slow * (t - t[0])
        assert np.allclose(causal_speeds(spec, played, hand), speeds / slow, rtol=1e-12, atol=0)
    windowed = GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4))
    assert windowed.speed_chord is None
    assert not np.allclose(causal_speeds(windowed, t[0] + 2.0 * (t - t[0]), hand), causal_speeds(windowed, t, hand) / 2.0)
    assert GridSpec.from_dict(spec.to_dict()).speed_chord == chord
    assert "speed_chord" not in windowed.to_dict() and GridSpec.from_dict(windowed.to_dict()).speed_chord is None
    with pytest.raises(ValueError, match="speed chord"):
        GridSpec(np.zeros(3), [1, 0, 0], [0, 1, 0], (20, 20), (0.4, 0.4), "mitra5", (), -0.1)
    with pytest.raises(ValueError, match="grid.speed_chord"):
        GridSpec.from_dict({**spec.to_dict(), "speed_chord": "far"})


def test_a_fitted_grid_over_a_room_keeps_at_most_sixty_cells_a_side():
    pts = np.column_stack([np.linspace(-2.0, 2.0, 50), np.linspace(0.0, 3.5, 50), np.zeros(50)])
    spec = GridSpec.from_data(pts, np.array([0.0, 1.0, 0.0]), plane="xy", cell_size=0.025)
    assert max(spec.shape) == 60 and spec.cell_size[0] == pytest.approx(spec.cell_size[1])
    assert spec.outside_fraction(pts) == 0.0
