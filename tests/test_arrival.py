"""The reach's end at a goal (daemon/model/cues.py, Arrival): when it fires, what the pool holds
from then on, the model file, and the recipes and evaluation that serve it."""
from dataclasses import replace

import numpy as np
import pytest

from intentd.daemon.estimation import states_from_positions
from intentd.daemon.model.cues import CUE_FEATURES, DEFAULT_ARRIVAL, Arrival, CueTrack, CueWeights
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.posterior import Evidence, GoalPosterior, Horizon, log_sum_exp
from test_posterior import DT, GOALS, lqr  # noqa: F401 (lqr is a fixture)

HORIZON = Horizon("hypotheses", lengths=(12, 20, 30), log_prior=(-1.2, -0.9, -1.2))
A, B = 1, 0  # the goal reached, and the one the hand leaves for
K = len(CUE_FEATURES)


def reach_then_leave(rng, n_reach=14, n_dwell=8, n_leave=14, leave_speed=0.5):
    """Samples every DT: a minimum-jerk reach from the origin to goal A, a rest there, then a
    straight departure towards goal B at ``leave_speed`` (m/s)."""
    s = np.linspace(0, 1, n_reach)[:, None]
    reach = (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5) * GOALS[A]
    dwell = np.repeat(GOALS[A][None], n_dwell, axis=0)
    heading = (GOALS[B] - GOALS[A]) / np.linalg.norm(GOALS[B] - GOALS[A])
    leave = GOALS[A] + leave_speed * DT * np.arange(1, n_leave + 1)[:, None] * heading
    hand = np.concatenate([reach, dwell, leave]) + rng.normal(scale=0.001, size=(n_reach + n_dwell + n_leave, 3))
    return DT * np.arange(len(hand)), hand


def heading_cues(arrival: Arrival | None) -> CueWeights:
    """Cues alone (no model weight), led by the velocity's heading: a departure reads as a reach
    towards where the hand now heads."""
    coef = np.zeros(K)
    coef[CUE_FEATURES.index("cos_velocity")] = 4.0
    coef[CUE_FEATURES.index("distance")] = -2.0
    return CueWeights(model_weight=0.0, coef=tuple(coef), arrival=arrival)


def first_arrival(t, hand, arrival: Arrival) -> int:
    """The first sample at which ``arrival``'s rule holds, from its definition: slower than its
    share of the peak speed so far, within its radius of the nearest goal, that goal's distance
    from the start covered by its progress share."""
    track = CueTrack()
    for i in range(len(t)):
        track.push(t[i], hand[i])
        d = np.linalg.norm(GOALS - hand[i], axis=1)
        k = int(np.argmin(d))
        d0 = np.linalg.norm(GOALS[k] - hand[0])
        if (np.linalg.norm(track.velocity) < arrival.speed_share * track.peak_speed and d[k] <= arrival.radius_m
                and d0 - d[k] >= arrival.progress_share * d0):
            return i
    raise AssertionError("the reach never arrived")


def test_arrival_fires_only_slow_near_a_goal_once_most_of_the_way_is_covered(rng):
    t, hand = reach_then_leave(rng)
    arrival = Arrival(radius_m=0.1, stop_spread_m=0.02)
    i_a = first_arrival(t, hand, arrival)
    assert 8 <= i_a < 14 + 8  # in the reach's slow end or the rest, never during the fast middle
    track = CueTrack()
    assert track.arrival_log_likelihood(GOALS, arrival) is None  # before a sample
    for i in range(len(t)):
        track.push(t[i], hand[i])
        got = track.arrival_log_likelihood(GOALS, arrival)
        if i < i_a:
            assert got is None
        elif i == i_a:  # the stopping point's log-likelihood, an isotropic normal around each goal
            np.testing.assert_allclose(got, -0.5 * np.sum((GOALS - hand[i]) ** 2, axis=1) / 0.02 ** 2, rtol=1e-12)
            assert np.argmax(got) == A
    # a hand that starts at a goal has covered none of its way there: no arrival at rest
    still = CueTrack()
    for i in range(6):
        still.push(i * DT, GOALS[A] + rng.normal(scale=0.001, size=3))
    assert still.arrival_log_likelihood(GOALS, arrival) is None
    # a stop farther than the radius from every goal is no arrival
    short = CueTrack()
    for ti, p in zip(t[:22], 0.6 * hand[:22]):  # the same reach and rest, 40% short of A
        short.push(ti, p)
    assert short.arrival_log_likelihood(GOALS, arrival) is None
    assert short.arrival_log_likelihood(GOALS, replace(arrival, radius_m=0.3, progress_share=0.5)) is not None


def served_reach(lqr, cues, t, hand):  # noqa: F811 (lqr is the fixture's value)
    """(T, G) log posteriors, a state and a read-out per sample."""
    post = GoalPosterior(lqr, GOALS, HORIZON, evidence=Evidence(0.6, "stationary", cues=cues))
    states = states_from_positions(hand, DT)
    out = []
    for i in range(len(t)):
        post.observe(t[i], hand[i])
        post.update(states[i])
        out.append(post.log_probabilities.copy())
    return post, np.array(out)


def test_once_arrived_the_pool_holds_its_score_plus_the_stopping_point(lqr, rng):  # noqa: F811
    t, hand = reach_then_leave(rng)
    arrival = Arrival(stop_spread_m=0.05)
    _, free = served_reach(lqr, heading_cues(None), t, hand)
    post, held = served_reach(lqr, heading_cues(arrival), t, hand)
    i_a = first_arrival(t, hand, arrival)
    np.testing.assert_array_equal(held[:i_a], free[:i_a])  # the pool as before, exactly, until then
    stop = -0.5 * np.sum((GOALS - hand[i_a]) ** 2, axis=1) / 0.05 ** 2
    z = free[i_a] + stop
    for i in range(i_a, len(t)):  # held: the departure does not move it
        np.testing.assert_allclose(held[i], z - log_sum_exp(z), rtol=0, atol=1e-10)
        assert np.exp(held[i]).sum() == pytest.approx(1.0, abs=1e-12)
    # without the arrival the departure is read as a reach towards B; with it the reach ended at A
    assert np.argmax(free[-1]) == B and np.argmax(held[-1]) == A
    # a new reach forgets the hold
    post.reset()
    post.observe(0.0, hand[0])
    post.update(states_from_positions(hand[:1], DT)[0])
    assert post._cue_track.held is None


def test_arrival_round_trips_through_the_model_file_and_names_bad_values(lqr):  # noqa: F811
    cues = replace(heading_cues(Arrival(speed_share=0.15, radius_m=0.08, progress_share=0.4, stop_spread_m=0.02)))
    model = InverseLQRPredictor(lqr=lqr, horizon=HORIZON, evidence=Evidence(0.6, "stationary", cues=cues))
    again = InverseLQRPredictor.from_dict(model.to_dict())
    assert again.evidence.cues.arrival == cues.arrival and again.evidence == model.evidence
    # a file written before the arrival existed serves none
    old = cues.to_dict()
    del old["arrival"]
    assert CueWeights.from_dict(old).arrival is None
    assert "arrival" not in replace(cues, arrival=None).to_dict()
    for bad, message in (({"speed_share": 1.0}, "speed_share must be in"), ({"radius_m": 0.0}, "radius_m must be"),
                         ({"progress_share": -0.1}, "progress_share must be"),
                         ({"stop_spread_m": float("nan")}, "stop_spread_m must be"),
                         ({"stop_spread": 0.1}, "must be a table of"), ({"radius_m": "far"}, "cues.arrival")):
        with pytest.raises(ValueError, match=message):
            CueWeights.from_dict({**cues.to_dict(), "arrival": {**DEFAULT_ARRIVAL.to_dict(), **bad}})


def test_the_kept_pool_serves_the_arrival_it_is_given_and_the_ablation_undoes_it(lqr, rng):  # noqa: F811
    from intentd.tools.cue_fit import choose_pool
    from intentd.tools.evaluate import ablations
    from intentd.tools.train import TrainOptions
    from test_cues import synthetic_rows

    assert TrainOptions().arrival == DEFAULT_ARRIVAL  # what a training serves by default
    rows = synthetic_rows(rng)
    cues, report = choose_pool(rows, 100, {}, "synthetic rows", arrival=DEFAULT_ARRIVAL)
    assert cues is not None and cues.arrival == DEFAULT_ARRIVAL and report["arrival"] == DEFAULT_ARRIVAL.to_dict()
    plain, report = choose_pool(rows, 100, {}, "synthetic rows")
    assert plain == replace(cues, arrival=None) and report["arrival"] is None  # the weights are fitted without it
    model = InverseLQRPredictor(lqr=lqr, horizon=HORIZON, evidence=Evidence(0.6, "stationary", cues=cues))
    undone = ablations(model)["no_arrival"]
    assert undone.evidence.cues == plain and undone.evidence.temperature == 0.6
    assert "no_arrival" not in ablations(undone)


def test_where_no_pool_is_kept_the_evidence_alone_serves_the_arrival(lqr, rng):  # noqa: F811
    from intentd.tools.evaluate import ablations

    arrival = Arrival(stop_spread_m=0.05)
    alone = CueWeights.evidence_alone(arrival)
    assert alone.is_evidence_alone and not heading_cues(arrival).is_evidence_alone
    t, hand = reach_then_leave(rng)
    _, plain = served_reach(lqr, None, t, hand)
    _, held = served_reach(lqr, alone, t, hand)
    i_a = first_arrival(t, hand, arrival)
    np.testing.assert_allclose(held[:i_a], plain[:i_a], rtol=0, atol=1e-12)  # the posterior without cues
    z = plain[i_a] + -0.5 * np.sum((GOALS - hand[i_a]) ** 2, axis=1) / 0.05 ** 2
    np.testing.assert_allclose(held[i_a:], np.tile(z - log_sum_exp(z), (len(t) - i_a, 1)), rtol=0, atol=1e-10)
    variants = ablations(InverseLQRPredictor(lqr=lqr, horizon=HORIZON, evidence=Evidence(0.6, "stationary", cues=alone)))
    assert "no_cues" not in variants and variants["no_arrival"].evidence.cues is None
    # the recipes' one rule for it: a kept pool as fitted, none kept -> the evidence alone with the
    # arrival, and no arrival asked for -> none
    from intentd.tools.cue_fit import with_arrival_alone

    kept = heading_cues(arrival)
    assert with_arrival_alone(kept, {"how": "fitted"}, arrival) == (kept, {"how": "fitted"})
    served, report = with_arrival_alone(None, {"how": "not kept"}, arrival)
    assert served == alone and report == {"how": "not kept; the arrival served over the evidence alone",
                                          "arrival": arrival.to_dict()}
    assert with_arrival_alone(None, {"how": "not kept"}, None) == (None, {"how": "not kept"})


def test_a_known_end_waives_the_speed_rule_alone(rng):
    """A reach cut while the hand still moves fast near A (a grasp on the move): no arrival by
    the speed rule; at the known end (CueTrack.end) the stopping point names A, and the radius
    and progress conditions still hold it back where they fail."""
    t, hand = reach_then_leave(rng)
    arrival = Arrival(radius_m=0.2, stop_spread_m=0.02)
    cut = 11  # the reach's 12th of 14 samples: within 0.2 m of A, faster than 0.2 of the peak
    moving = CueTrack()
    for i in range(cut + 1):
        moving.push(t[i], hand[i])
    assert np.linalg.norm(moving.velocity) > arrival.speed_share * moving.peak_speed
    assert moving.arrival_log_likelihood(GOALS, arrival) is None
    moving.end()
    got = moving.arrival_log_likelihood(GOALS, arrival)
    np.testing.assert_allclose(got, -0.5 * np.sum((GOALS - hand[cut]) ** 2, axis=1) / 0.02 ** 2, rtol=1e-12)
    assert np.argmax(got) == A
    early = CueTrack()  # a third of the way: the progress condition still refuses
    for i in range(5):
        early.push(t[i], hand[i])
    early.end()
    assert early.arrival_log_likelihood(GOALS, replace(arrival, radius_m=10.0)) is None
    moving.reset()
    assert not moving.ended  # a new reach's end is not known


def test_an_ended_episode_moves_only_its_last_row_and_the_served_path_agrees(lqr, rng):  # noqa: F811
    """``Episode.ended`` (the last sample a known end): predict_proba's rows are the unended
    episode's but the last, which is the pool's score there plus the stopping point; the
    served posterior told ``end_reach`` gives the same row."""
    from dataclasses import replace as with_fields

    from intentd.protocol.dataset import Episode, GoalSet

    t, hand = reach_then_leave(rng)
    t, hand = t[:12], hand[:12]
    arrival = Arrival(stop_spread_m=0.05)
    model = InverseLQRPredictor(lqr=lqr, horizon=HORIZON, evidence=Evidence(0.6, "stationary", cues=heading_cues(arrival)))
    goals = GoalSet("g", tuple(f"g{k}" for k in range(len(GOALS))), GOALS)
    episode = Episode("e", "g", "g1", t, hand)
    open_, ended = model.predict_proba(episode, goals), model.predict_proba(with_fields(episode, ended=True), goals)
    np.testing.assert_array_equal(ended[:-1], open_[:-1])
    stop = -0.5 * np.sum((GOALS - hand[-1]) ** 2, axis=1) / 0.05 ** 2
    z = np.log(open_[-1]) + stop  # the pool's score at the end (its prior uniform) plus the stop
    np.testing.assert_allclose(ended[-1], np.exp(z - log_sum_exp(z)), rtol=0, atol=1e-10)
    assert np.argmax(ended[-1]) == A
    post = model.new_posterior(GOALS)
    track = model.new_track()
    for i in range(len(t)):
        post.observe(t[i], hand[i])
        for _, x in track.push(t[i], hand[i]):
            post.update(x)
    post.end_reach()
    np.testing.assert_allclose(post.probabilities, ended[-1], rtol=0, atol=1e-12)
    # without an arrival a known end changes nothing
    plain = with_fields(model, evidence=Evidence(0.6, "stationary", cues=heading_cues(None)))
    np.testing.assert_array_equal(plain.predict_proba(with_fields(episode, ended=True), goals),
                                  plain.predict_proba(episode, goals))


def test_the_evaluation_ends_whole_reaches_only():
    from intentd.protocol.dataset import Episode
    from intentd.tools.evaluate import cut_episode

    e = Episode("e", "g", "a", np.arange(5.0), np.zeros((5, 3)), ended=True)
    assert cut_episode(e, 4.0).ended and not cut_episode(e, 3.5).ended
    assert e.whole() is e and cut_episode(e, 3.5).whole().ended  # whole(): marked once, as scored
    assert not cut_episode(Episode("e", "g", "a", np.arange(5.0), np.zeros((5, 3))), 4.0).ended
