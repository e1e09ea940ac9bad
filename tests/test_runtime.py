"""The runtime in-process: real model, real codec, outputs collected from its outbox.

The daemon-level behaviour over Zenoh is in test_daemon_e2e.py; here the rules themselves are
checked sample by sample: equality with the offline path, goal-set changes, ordering, clock
jumps, gaps, budgets, staleness, reach detection, the intent-switch hazard and the counters.
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from intentd.daemon.config import parse_config
from intentd.daemon.model.inverse_lqr import InverseLQRPredictor
from intentd.daemon.model.lqr import InverseLQR
from intentd.daemon.model.posterior import Horizon
from intentd.daemon.counters import LatencyRing
from intentd.daemon.loop import Loop
from intentd.daemon.model.switching import IntentSwitchFilter
from intentd.daemon.runtime import Runtime
from intentd.daemon.inbox import GAZE, GOAL_SET, GOALS, HAND, Inbox, InboxItem
from intentd.protocol import messages as m
from intentd.protocol.dataset import Episode, GoalSet

DT = 1 / 60
GOALS3 = np.array([[0.45, 0.25, 0.05], [0.5, 0.0, 0.05], [0.45, -0.25, 0.05]])


def random_model(seed: int = 0, dt: float = DT) -> InverseLQRPredictor:
    """A well-posed inverse-LQR model from random PSD M, Mf (Muu positive definite)."""
    rng = np.random.default_rng(seed)
    F = rng.normal(size=(13, 13)) * 0.3
    H = rng.normal(size=(10, 10)) * 0.3
    M = F @ F.T + 0.5 * np.eye(13)
    Mf = H @ H.T + np.eye(10)
    lengths = (40, 80, 120)
    horizon = Horizon("hypotheses", lengths, tuple(np.log(np.full(3, 1 / 3))))
    return InverseLQRPredictor(lqr=InverseLQR(M, Mf, dt, k_max=max(lengths)), horizon=horizon)


def reach_episode(goal, t0=10.0, rate=90.0, duration=0.9, seed=1, start=(0.1, 0.0, 0.2)):
    """A minimum-jerk reach with tracker jitter and jittered sample times."""
    rng = np.random.default_rng(seed)
    n = int(duration * rate)
    t = t0 + np.arange(n) / rate + rng.uniform(-0.002, 0.002, n)
    t[0] = t0
    s = np.clip((t - t0) / duration, 0, 1)[:, None]
    start = np.asarray(start)
    p = start + (np.asarray(goal) - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return t, p + rng.normal(0, 0.001, p.shape)


class Collect:
    """An outbox that keeps what the runtime sends."""

    def __init__(self):
        self.predictions: list[tuple[str, m.Prediction]] = []
        self.payloads: list[bytes] = []  # the encoded predictions, in the same order
        self.errors: list[m.ErrorReport] = []
        self.statuses: list[m.Status] = []
        self.replies: list = []
        self.forgotten: list[str] = []

    def publish_prediction(self, subject, payload):
        self.payloads.append(payload)
        msg = m.decode_prediction(payload)
        assert not isinstance(msg, m.DecodeError), msg
        self.predictions.append((subject, msg))

    def publish_status(self, payload):
        self.statuses.append(m.decode_status(payload))

    def publish_error(self, payload):
        self.errors.append(m.decode_error(payload))

    def reply(self, query, key, payload, error=None):
        self.replies.append((key, payload, error))

    def forget_subject(self, subject):
        self.forgotten.append(subject)

    def probs(self, subject, state="reaching"):
        return np.array([p.prob for s, p in self.predictions if s == subject and p.state == state])


def hand(t, p, seq, reach=None) -> bytes:
    return m.encode_hand(m.HandSample(t=float(t), seq=seq, p=tuple(map(float, p)), reach=reach))


def feed(rt, subject, t, p, seq0=0, markers=True, prefix="intentd"):
    for i in range(len(t)):
        rt.handle(InboxItem(HAND, f"{prefix}/{subject}/hand",
                            hand(t[i], p[i], seq0 + i, "start" if markers and i == 0 else None), time.perf_counter()))


@pytest.fixture(scope="module")
def model():
    return random_model()


TABLE_CONFIG = {"daemon": {"default_goal_set": "table"},
                "goal_sets": {"table": {"ids": ["left", "centre", "right"], "positions": GOALS3.tolist()}}}


def runtime(model, **sections):
    from intentd.daemon.config import parse_config

    cfg = parse_config(TABLE_CONFIG)
    for section, values in sections.items():
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **values)})
    out = Collect()
    return Runtime(cfg, model, out), out


def test_predictions_equal_the_offline_path(model, offline):
    rt, out = runtime(model)
    episodes = [reach_episode(GOALS3[g], t0=10.0 + 5 * k, seed=k) for k, g in enumerate([0, 2, 1])]
    for k, (t, p) in enumerate(episodes):
        feed(rt, "alice", t, p, seq0=1000 * k)
    got = out.probs("alice")
    want = np.concatenate([offline(model, t, p, GOALS3) for t, p in episodes])
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-12)
    # and the predictor's own predict_proba (the GoalPredictor protocol) agrees
    t, p = episodes[0]
    ep = Episode("e", "table", "left", t, p)
    np.testing.assert_allclose(got[: len(t)], model.predict_proba(ep, GoalSet("table", ("a", "b", "c"), GOALS3)),
                               atol=1e-9, rtol=0)
    preds = [p for _, p in out.predictions if p.state == "reaching"]
    assert all(p.ids == ("left", "centre", "right") and p.goal_set == "table" for p in preds)
    assert preds[0].seq == 0 and preds[len(t)].seq == 1000
    assert all(p.map == p.ids[int(np.argmax(p.prob))] for p in preds)
    assert rt.predictions == len(out.predictions) and rt.extra["reaches"] == 3


@pytest.mark.parametrize("path", ["closed_loop", "minimum_jerk"])
def test_forecast_is_published_and_starts_at_the_hand(model, path):
    from intentd.daemon.model.paths import ForecastPath

    rt, out = runtime(model.with_settings(forecast_path=ForecastPath(path)), daemon={"budget_ms": 1000.0})
    t, p = reach_episode(GOALS3[0])
    feed(rt, "a", t, p)
    last = [p for _, p in out.predictions if p.state == "reaching"][-1]
    fc = last.forecast
    assert fc is not None and fc.mean.shape == (3, 31, 3) and fc.dt == pytest.approx(DT)
    np.testing.assert_allclose(fc.mixture, np.einsum("g,gsi->si", last.prob, fc.mean), atol=1e-9)
    assert rt.extra["forecasts_skipped"] == 0 and rt.overruns == 0
    assert rt.status().model["forecast_path"] == path  # what an integrator reads off the status


def test_f4_forecasts_carry_the_f8_paths_in_half_the_bytes(model):
    """``posterior.forecast_dtype = "f4"``: the same posteriors, the forecast arrays as f4 array maps
    (the paths equal the f8 ones to float32 rounding) and the forecast in half the bytes."""
    import msgpack

    answers = {}
    for dtype in ("f8", "f4"):
        rt, answers[dtype] = runtime(model, daemon={"budget_ms": 1000.0}, posterior={"forecast_dtype": dtype})
        t, p = reach_episode(GOALS3[0])
        feed(rt, "a", t, p)
    out8, out4 = answers["f8"], answers["f4"]
    np.testing.assert_array_equal(out4.probs("a"), out8.probs("a"))
    assert len(out8.payloads) == len(out4.payloads) == len(out8.predictions) > 0
    for (_, p8), (_, p4), b8, b4 in zip(out8.predictions, out4.predictions, out8.payloads, out4.payloads):
        if p8.forecast is None:
            assert p4.forecast is None
            continue
        wire = msgpack.unpackb(b4, raw=False)["forecast"]
        assert wire["mean"]["dtype"] == wire["mixture"]["dtype"] == "f4"
        np.testing.assert_array_equal(p4.forecast.mean, p8.forecast.mean.astype(np.float32))
        np.testing.assert_allclose(p4.forecast.mean, p8.forecast.mean, rtol=1e-6, atol=1e-7)
        forecast_bytes = 4 * (p8.forecast.mean.size + p8.forecast.mixture.size)
        assert len(b8) - len(b4) == forecast_bytes  # each number of the forecast in 4 bytes instead of 8
    assert any(p.forecast is not None for _, p in out4.predictions)


def test_short_budget_skips_the_forecast_never_the_posterior(model, offline):
    rt, out = runtime(model, daemon={"budget_ms": 0.002, "forecast_reserve_ms": 0.001})
    t, p = reach_episode(GOALS3[1])
    feed(rt, "a", t, p)
    preds = [p for _, p in out.predictions if p.state == "reaching"]
    assert all(p.forecast is None for p in preds)
    assert rt.extra["forecasts_skipped"] == len(t) - 0 and rt.extra["forecasts"] == 0
    assert rt.overruns == len(t) and all(p.overrun for p in preds)
    np.testing.assert_allclose(out.probs("a"), offline(model, t, p, GOALS3), atol=1e-9, rtol=0)


def test_goal_set_change_mid_reach_takes_effect_at_once(model, offline):
    rt, out = runtime(model)
    t, p = reach_episode(GOALS3[0])
    new = np.array([[0.4, 0.3, 0.1], [0.6, -0.1, 0.0]])
    half = len(t) // 2
    feed(rt, "bob", t[:half], p[:half])
    msg = m.GoalSetMsg(t=1.0, seq=0, name="shelf", ids=("top", "bottom"), positions=new)
    rt.handle(InboxItem(GOALS, "intentd/bob/goals", m.encode_goal_set(msg), time.perf_counter()))
    answered = out.predictions[-1][1]  # the change publishes the belief over the new goals
    assert answered.ids == ("top", "bottom") and answered.goal_set == "shelf"
    for i in range(half, len(t)):
        rt.handle(InboxItem(HAND, "intentd/bob/hand", hand(t[i], p[i], i), time.perf_counter()))
    after = np.array([p.prob for _, p in out.predictions if p.goal_set == "shelf"])
    want = offline(model, t, p, new)[half - 1:]  # the whole reach, replayed over the new goals
    np.testing.assert_allclose(after, want, atol=1e-9, rtol=0)
    assert rt.extra["goal_set_changes"] == 1


def test_named_goal_set_update_moves_subjects_on_it(model):
    rt, out = runtime(model)
    t, p = reach_episode(GOALS3[0])
    feed(rt, "c", t[:10], p[:10])
    moved = GOALS3 + 0.05
    msg = m.GoalSetMsg(t=1.0, seq=0, name="table", ids=("left", "centre", "right"), positions=moved)
    rt.handle(InboxItem(GOAL_SET, "intentd/goals/table", m.encode_goal_set(msg), time.perf_counter()))
    np.testing.assert_allclose(rt.subjects["c"].posterior.goals, moved)
    feed(rt, "newcomer", t[:3], p[:3])  # a subject that appears later gets the update too
    np.testing.assert_allclose(rt.subjects["newcomer"].posterior.goals, moved)
    wrong = m.GoalSetMsg(t=1.0, seq=1, name="other", ids=("x",), positions=[[0, 0, 0]])
    rt.handle(InboxItem(GOAL_SET, "intentd/goals/table", m.encode_goal_set(wrong), time.perf_counter()))
    assert rt.errors["goal-set-name"] == 1


def test_out_of_order_gaps_and_clock_jumps(model):
    rt, out = runtime(model)
    t, p = reach_episode(GOALS3[2])
    key = "intentd/d/hand"
    send = lambda i, tt, seq, reach=None: rt.handle(InboxItem(HAND, key, hand(tt, p[i], seq, reach), time.perf_counter()))
    send(0, t[0], 0, "start")
    send(1, t[1], 1)
    send(2, t[2], 5)  # seq 2..4 missing
    assert rt.gaps == 3
    send(3, t[1], 6)  # earlier than the previous sample: dropped
    send(3, t[2], 7)  # equal: dropped
    assert rt.out_of_order == 2 and rt.errors["out-of-order"] == 2
    assert out.errors[-1].reason == "out-of-order" and out.errors[-1].count == 2
    n = len(out.probs("d"))
    send(4, t[2] + 100.0, 8)  # the sender's clock jumped forward: held until the next sample decides
    assert "clock-jump" not in rt.errors and rt.extra["held"] == 1 and len(out.probs("d")) == n
    send(5, t[2] + 100.01, 9)  # ... which follows it: the track restarted at the held sample, both answered
    assert rt.errors["clock-jump"] == 1 and rt.extra["held"] == 0
    assert len(out.probs("d")) == n + 2 and rt.subjects["d"].reaching
    send(6, t[2] - 5.0, 10, "start")  # and back: restart again once confirmed
    send(7, t[2] - 4.99, 11)
    assert rt.errors["clock-jump"] == 2 and rt.subjects["d"].reaching
    assert len(out.probs("d")) == n + 4
    assert rt.samples == 9 and rt.extra["accepted"] + rt.extra["refused"] == rt.samples


def test_one_stray_sample_cannot_end_a_reach(model):
    """A single sample 2 s in the past (a late packet) is dropped as out-of-order once the next
    sample shows the stream went on: the reach and its belief go on, no clock jump is counted."""
    rt, out = runtime(model)
    t, p = reach_episode(GOALS3[0])
    key = "intentd/s/hand"
    send = lambda i, tt, seq, reach=None: rt.handle(InboxItem(HAND, key, hand(tt, p[i], seq, reach), time.perf_counter()))
    for i in range(10):
        send(i, t[i], i, "start" if i == 0 else None)
    send(10, t[9] - 2.0, 3)  # the stray
    for i in range(10, 20):
        send(i, t[i], i)
    assert "clock-jump" not in rt.errors and rt.out_of_order == 1
    assert rt.subjects["s"].reaching and rt.subjects["s"].samples_in_reach == 20
    assert rt.extra["reaches"] == 1 and len(out.probs("s")) == 20
    assert rt.gaps == 0  # seq 3 arrived twice; nothing went missing


def test_gaps_are_counted_across_a_clock_jump_and_a_swapped_pair_is_no_gap(model):
    rt, out = runtime(model)
    t = 10.0 + np.arange(300) / 120
    pos = np.tile([0.1, 0.0, 0.2], (300, 1))
    key = "intentd/g/hand"
    send = lambda i, seq: rt.handle(InboxItem(HAND, key, hand(t[i], pos[i], seq), time.perf_counter()))
    for i in range(20):
        send(i, i)
    for i in range(260, 280):  # 2 s of samples lost (a router outage): a jump of the sample clock
        send(i, i)
    assert rt.gaps == 240 and rt.errors["clock-jump"] == 1
    rt2, _ = runtime(model)
    send2 = lambda i, seq: rt2.handle(InboxItem(HAND, key, hand(t[i], pos[i], seq), time.perf_counter()))
    for i in (0, 1, 3, 2, 4):  # 2 and 3 swapped on the way: late, dropped, but not lost
        send2(i, i)
    assert rt2.gaps == 0 and rt2.out_of_order == 1


def test_malformed_input_is_counted_by_reason_and_reported(model):
    rt, out = runtime(model)
    bad = [
        b"\xc1garbage",
        m.msgpack.packb({"v": 1, "kind": "hand", "t": 1.0, "seq": 0, "p": [float("nan"), 0.0, 0.0]}),
        m.msgpack.packb({"v": 1, "kind": "hand", "t": 1.0, "seq": 0, "p": [1e9, 0.0, 0.0]}),
        m.msgpack.packb({"v": 1, "kind": "hand", "t": 1.0, "seq": 0, "p": "here"}),
        m.msgpack.packb({"v": 1, "kind": "gaze", "t": 1.0, "seq": 0, "valid": True}),
        m.msgpack.packb([1, 2, 3]),
    ]
    for payload in bad:
        rt.handle(InboxItem(HAND, "intentd/e/hand", payload, time.perf_counter()))
    assert rt.malformed == len(bad)
    assert rt.errors == {"malformed-msgpack": 1, "not-finite": 1, "out-of-range": 1, "bad-type": 2, "wrong-kind": 1}
    assert [e.reason for e in out.errors] == ["malformed-msgpack", "not-finite", "out-of-range", "bad-type",
                                               "wrong-kind", "bad-type"]
    assert all(e.key == "intentd/e/hand" for e in out.errors)
    rt.handle(InboxItem(HAND, "intentd/goals/hand", hand(1.0, (0, 0, 0), 0), time.perf_counter()))
    assert rt.errors["invalid-key"] == 1
    # the stream goes on
    t, p = reach_episode(GOALS3[0])
    feed(rt, "e", t, p)
    assert len(out.probs("e")) == len(t)
    status = rt.status()
    assert status.samples == len(bad) + 1 + len(t) and status.malformed == len(bad)
    assert status.model["runtime.accepted"] + status.model["runtime.refused"] == status.samples


def test_too_many_subjects_are_refused(model):
    rt, out = runtime(model, daemon={"max_subjects": 2})
    for name in ("a", "b", "c"):
        rt.handle(InboxItem(HAND, f"intentd/{name}/hand", hand(1.0, (0, 0, 0), 0, "start"), time.perf_counter()))
    assert sorted(rt.subjects) == ["a", "b"] and rt.errors["too-many-subjects"] == 1


def test_speed_detection_segments_an_unmarked_stream(model):
    rt, out = runtime(model)
    rate = 90.0
    rest1 = np.arange(0, 0.5, 1 / rate)
    t_reach, p_reach = reach_episode(GOALS3[0], t0=0.5, rate=rate, seed=3)
    t_reach, p_reach = t_reach[1:], p_reach[1:]
    rest2 = t_reach[-1] + np.arange(1, 60) / rate
    start = np.array([0.1, 0.0, 0.2])
    t = np.concatenate([rest1, t_reach, rest2])
    p = np.concatenate([np.tile(start, (len(rest1), 1)), p_reach, np.tile(p_reach[-1], (len(rest2), 1))])
    feed(rt, "f", t, p, markers=False)
    states = [p.state for _, p in out.predictions]
    assert states[0] == "reaching" and states[-1] == "idle" and states.count("idle") == 1
    assert rt.extra["reaches"] == 1
    first = out.predictions[0][1]
    assert 0.5 <= first.t < 0.7  # onset confirmed shortly after the motion began
    assert not rt.subjects["f"].reaching


def test_stale_hand_resets_and_stale_gaze_returns_prior_to_uniform(model):
    rt, out = runtime(model)
    t, p = reach_episode(GOALS3[0])
    feed(rt, "g", t[:20], p[:20])
    gaze = m.GazeSample(t=float(t[19]), seq=0, valid=True, p=tuple(GOALS3[0]))
    rt.handle(InboxItem(GAZE, "intentd/g/gaze", m.encode_gaze(gaze), time.perf_counter()))
    subject = rt.subjects["g"]
    assert subject.gaze_fresh
    now = time.perf_counter()
    rt.tick(now + 0.3)  # gaze stale after 0.5 s, hand after 0.5 s: nothing yet
    assert subject.reaching and subject.gaze_fresh
    rt.tick(now + 0.6)
    assert not subject.reaching and not subject.gaze_fresh
    assert out.predictions[-1][1].state == "idle"
    assert rt.extra["rest_resets"] == 1 and rt.extra["stale_gaze"] == 1
    assert out.statuses, "the tick puts the status"
    rt.tick(now + 31.0)
    assert "g" not in rt.subjects and out.forgotten == ["g"]


def test_gaze_prior_shifts_the_posterior(model):
    with_gaze, out_g = runtime(model, posterior={"gaze_average_frames": 1})  # the gaze below is 30 Hz already
    without, out_n = runtime(model, posterior={"gaze_average_frames": 1})
    t, p = reach_episode(GOALS3[1])
    for rt in (with_gaze, without):
        rt.handle(InboxItem(HAND, "intentd/h/hand", hand(t[0], p[0], 0, "start"), time.perf_counter()))
    # 0.4 s of steady gaze on the left goal: a fixation in the AFD prior (Mitra eq. 1)
    for k, tg in enumerate(np.arange(t[0], t[0] + 0.4, 1 / 30)):
        g = m.GazeSample(t=float(tg), seq=k, valid=True, p=tuple(GOALS3[0]))
        with_gaze.handle(InboxItem(GAZE, "intentd/h/gaze", m.encode_gaze(g), time.perf_counter()))
    for rt in (with_gaze, without):
        for i in range(1, 30):
            rt.handle(InboxItem(HAND, "intentd/h/hand", hand(t[i] + 0.4, p[i], i), time.perf_counter()))
    pg, pn = out_g.probs("h")[-1], out_n.probs("h")[-1]
    assert pg[0] > pn[0]
    np.testing.assert_allclose(pg.sum(), 1.0)


def test_intent_switch_filter_is_the_posterior_without_hazard_and_recovers_with_it():
    rng = np.random.default_rng(5)
    steps = rng.normal(0, 1, size=(50, 4))
    loglik = np.cumsum(steps, axis=0)
    zero = IntentSwitchFilter(0.0, 4)
    for row in loglik:
        zero.step(row)
    want = np.exp(loglik[-1] - loglik[-1].max())
    np.testing.assert_allclose(zero.probabilities(0.0), want / want.sum(), atol=1e-12)
    # evidence for goal 0 for 40 steps, then for goal 3: with a hazard goal 3 wins back quickly
    incr = np.where(np.arange(4) == 0, 0.0, -1.0)[None].repeat(40, 0)
    incr = np.vstack([incr, np.where(np.arange(4) == 3, 0.0, -1.0)[None].repeat(10, 0)])
    ll = np.cumsum(incr, axis=0)
    hazard, none = IntentSwitchFilter(0.05, 4), IntentSwitchFilter(0.0, 4)
    for row in ll:
        hazard.step(row)
        none.step(row)
        assert np.all(hazard.probabilities(0.0) >= 0) and math.isclose(hazard.probabilities(0.0).sum(), 1.0)
    assert np.argmax(hazard.probabilities(0.0)) == 3
    assert np.argmax(none.probabilities(0.0)) == 0
    with pytest.raises(ValueError):
        IntentSwitchFilter(1.0, 3)


def test_hazard_in_the_runtime_keeps_probabilities_valid(model, offline):
    t, p = reach_episode(GOALS3[2])
    want = offline(model, t, p, GOALS3)
    for hazard in (1e-6, 0.02):
        rt, out = runtime(model, posterior={"intent_switch_hazard": hazard})
        feed(rt, "k", t, p)
        probs = out.probs("k")
        np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-9)
        assert probs.min() > 0  # no goal is ever ruled out
    # a tiny hazard agrees with the posterior wherever it is not already near-certain
    rt, out = runtime(model, posterior={"intent_switch_hazard": 1e-9})
    feed(rt, "k", t, p)
    assert np.array_equal(out.probs("k").argmax(axis=1), want.argmax(axis=1))


def test_belief_and_status(model):
    rt, out = runtime(model)
    assert rt.belief("nobody") is None
    t, p = reach_episode(GOALS3[0])
    feed(rt, "b", t, p)
    belief = rt.belief("b")
    last = [p for _, p in out.predictions][-1]
    np.testing.assert_allclose(belief.prob, last.prob)
    np.testing.assert_allclose(np.exp(belief.log_prob), belief.prob, atol=1e-12)
    assert belief.steps == len(t) and belief.seq == last.seq and belief.state == "reaching"
    status = rt.status()
    assert status.subjects == ("b",) and status.predictions == len(t) and status.samples == len(t)
    assert status.latency_us["p50"] > 0
    assert m.decode_status(m.encode_status(status)) == status


def test_latency_ring_is_fixed_size():
    ring = LatencyRing(4)
    for v in [100, 1, 2, 3, 4]:
        ring.add(v)
    assert len(ring) == 4
    assert ring.percentiles()["max"] == 4.0  # 100 fell out of the window
    assert LatencyRing(3).percentiles() == {"p50": 0.0, "p99": 0.0, "max": 0.0}


def test_loop_drains_the_inbox_ticks_and_stops(model):
    rt, out = runtime(model, daemon={"status_period_s": 0.05})
    inbox = Inbox(capacity=8)
    loop = Loop(rt, inbox)
    t, p = reach_episode(GOALS3[0])
    for i in range(12):  # 4 more than the inbox holds: dropped and counted
        inbox.put(HAND, "intentd/l/hand", hand(t[i], p[i], i, "start" if i == 0 else None))
    assert sum(inbox.dropped.values()) == 4
    ticks = []
    original = rt.tick

    def tick(now):
        original(now)
        ticks.append(now)
        if len(ticks) == 6:
            loop.request_stop()

    rt.tick = tick
    loop.run()
    assert len(out.probs("l")) == 8 and len(ticks) == 6
    assert rt.status().drops == 4


def test_config_goal_set_absent_refuses_hand_samples(model):
    cfg = parse_config({"daemon": {"default_goal_set": ""}})
    out = Collect()
    rt = Runtime(cfg, model, out)
    rt.handle(InboxItem(HAND, "intentd/n/hand", hand(1.0, (0, 0, 0), 0, "start"), time.perf_counter()))
    assert rt.errors == {"no-goal-set": 1} and out.errors[0].reason == "no-goal-set"


def test_publish_every_tick_repeats_the_current_belief(model):
    rt, out = runtime(model, daemon={"publish_every_tick": True})
    t, p = reach_episode(GOALS3[0])
    feed(rt, "q", t[:10], p[:10])
    n = len(out.predictions)
    now = time.perf_counter()
    rt.tick(now)
    rt.tick(now + DT)
    repeated = out.predictions[n:]
    assert len(repeated) == 2 and all(x.seq == 9 and x.state == "reaching" for _, x in repeated)
    np.testing.assert_array_equal(repeated[0][1].prob, out.predictions[n - 1][1].prob)
    rt2, out2 = runtime(model)
    feed(rt2, "q", t[:10], p[:10])
    n2 = len(out2.predictions)
    rt2.tick(time.perf_counter())
    assert len(out2.predictions) == n2  # off by default


def test_forecast_reuse_between_grid_states_equals_a_fresh_forecast():
    slow = random_model(seed=2, dt=1 / 30)  # 90 Hz samples: most add no grid state
    rt, out = runtime(slow, daemon={"budget_ms": 1000.0})
    t, p = reach_episode(GOALS3[1])
    feed(rt, "r", t, p)
    assert rt.extra["forecasts_reused"] > rt.extra["forecasts"] > 0
    track, post = slow.new_track(), slow.new_posterior(GOALS3)
    published = [x for _, x in out.predictions if x.state == "reaching"]
    for i, pred in enumerate(published):
        post.observe(float(t[i]), p[i])
        for _, x in track.push(float(t[i]), p[i]):
            post.update(x)
        fresh = post.forecast(steps=30)
        np.testing.assert_allclose(pred.forecast.mean, fresh.means, atol=1e-12, rtol=0)
        np.testing.assert_allclose(pred.forecast.mixture, fresh.mixture, atol=1e-12, rtol=0)


def test_answers_between_grid_states_reuse_the_encoded_belief_and_carry_their_own_sample():
    """Samples that add no grid state leave the belief as it was: their answers come from the
    belief's encoded template, and each is still the canonical encoding of a prediction of its
    own sample (t, seq), equal in everything else to the previous answer."""
    slow = random_model(seed=2, dt=1 / 30)  # 90 Hz samples: most add no grid state
    rt, out = runtime(slow, daemon={"budget_ms": 1000.0})
    raw = []
    keep = out.publish_prediction
    out.publish_prediction = lambda subject, payload: (raw.append(payload), keep(subject, payload))
    t, p = reach_episode(GOALS3[2])
    feed(rt, "w", t, p, seq0=500)
    assert rt.extra["answers_reused"] > len(t) // 2
    preds = [x for _, x in out.predictions]
    assert [x.seq for x in preds] == list(range(500, 500 + len(t)))
    np.testing.assert_array_equal([x.t for x in preds], t)
    for payload, pred in zip(raw, preds):
        assert m.encode_prediction(pred) == payload  # canonical bytes
    from intentd.daemon.estimation import track_episode

    _, _, due = track_episode(t, p, slow.dt)
    same = [i for i in range(1, len(t)) if due[i] == due[i - 1]]
    assert len(same) > len(t) // 2
    for i in same:  # the same belief: only the per-sample fields differ
        a, b = preds[i - 1], preds[i]
        np.testing.assert_array_equal(a.prob, b.prob)
        np.testing.assert_array_equal(a.forecast.mixture, b.forecast.mixture)
        assert (a.map, a.entropy, a.state) == (b.map, b.entropy, b.state)


def test_inbox_signal_wakes_a_waiting_loop_and_is_consumed():
    import threading

    inbox = Inbox(capacity=4)
    inbox.wake()
    inbox.wake()  # a second signal before the first is consumed is one signal
    inbox.wait(0.0)  # consumes it without sleeping
    start = time.perf_counter()
    inbox.wait(0.05)  # nothing signalled: sleeps the timeout out
    assert time.perf_counter() - start >= 0.04
    woke = []

    def waiter():
        inbox.wait(60.0)
        woke.append(len(inbox))

    thread = threading.Thread(target=waiter)
    thread.start()
    time.sleep(0.05)
    assert inbox.put(HAND, "intentd/w/hand", b"x")
    thread.join(timeout=30.0)
    assert not thread.is_alive() and woke == [1]  # woken by the put, not by the 60 s timeout
    assert inbox.pop().payload == b"x" and inbox.pop() is None


def test_first_prediction_per_goal_set_is_validated_then_trusted_with_the_same_contract(model):
    rt, out = runtime(model, daemon={"budget_ms": 1000.0})
    t, p = reach_episode(GOALS3[0])
    feed(rt, "v", t[:20], p[:20])
    subject = rt.subjects["v"]
    assert subject.answer.checked_goal_set is subject.goal_set  # names and ids checked once
    msg = m.GoalSetMsg(t=1.0, seq=0, name="pair", ids=("near", "far"), positions=GOALS3[:2])
    rt.handle(InboxItem(GOALS, "intentd/v/goals", m.encode_goal_set(msg), time.perf_counter()))
    assert subject.answer.checked_goal_set is subject.goal_set and subject.goal_set.name == "pair"
    for i in range(20, len(t)):
        rt.handle(InboxItem(HAND, "intentd/v/hand", hand(t[i], p[i], i), time.perf_counter()))
    preds = [x for _, x in out.predictions]  # every one decoded by the strict decoder (Collect)
    assert {x.goal_set for x in preds} == {"table", "pair"}
    for x in preds:
        assert x.map == x.ids[int(np.argmax(x.prob))] and abs(x.entropy - m.entropy_nats(x.prob)) < 1e-12
        assert x.forecast is None or x.forecast.mean.shape[0] == len(x.ids)
    assert rt.errors.get("internal-error", 0) == 0


def test_a_forecast_beyond_the_position_bound_is_dropped_at_every_reuse(model):
    slow = random_model(seed=2, dt=1 / 30)
    rt, out = runtime(slow, daemon={"budget_ms": 1000.0})
    far = GOALS3 * 1000.0  # a hand at the 100 m bound heading for goals 400 m+ away: paths leave it
    rt.config_goal_sets["table"] = type(rt.config_goal_sets["table"])("table", ("left", "centre", "right"), far)
    t, p = reach_episode((99.9, 0.0, 0.05), start=(99.0, 0.0, 0.2))
    feed(rt, "f", t, p)
    preds = [x for _, x in out.predictions if x.state == "reaching"]
    refused = rt.errors.get("forecast-invalid", 0)
    # each refusal is one prediction without a forecast, reused grid states included
    assert refused == sum(x.forecast is None for x in preds) and refused > rt.extra["forecasts"]
    assert rt.extra["forecasts_reused"] > 0 and len(preds) == len(t) and refused < len(preds)


def test_calibration_maps_camera_frame_input_to_the_workspace(model, tmp_path):
    """Hand points published in a camera frame, with the camera-to-workspace map configured, give
    the predictions of the same points published in the workspace frame."""
    from intentd.protocol.calibration import AffineMap, write_calibration

    c, s = np.cos(0.4), np.sin(0.4)
    A = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) * 1.2
    b = np.array([0.3, -0.1, 0.05])
    path = tmp_path / "T.json"
    write_calibration(AffineMap(A=A, b=b, rms_m=0.0, max_m=0.0, n=4), path)
    plain, out_plain = runtime(model)
    calibrated, out_cal = runtime(model, input={"calibration": str(path)})
    t, p = reach_episode(GOALS3[2])
    camera = (p - b) @ np.linalg.inv(A).T  # x_c such that A x_c + b = x_w
    feed(plain, "a", t, p)
    feed(calibrated, "a", t, camera)
    np.testing.assert_allclose(out_cal.probs("a"), out_plain.probs("a"), rtol=0, atol=1e-9)
    assert not np.allclose(camera, p)


def misleading_gaze_stream(episode, goal_set, stale_gaze_s: float = 0.5, seed: int = 7):
    """An episode's hand samples (sender clock from 100 s) with 60 Hz gaze on another goal
    interleaved in time: ``(episode, inputs, priors)``, the inputs ``(kind, message)`` in the
    order to send, and per hand sample the AFD prior (Mitra eq. 1) of the gaze sent before it."""
    from intentd.daemon.gaze import GazePrior

    rng = np.random.default_rng(seed)
    t = episode.t - episode.t[0] + 100.0
    episode = dataclasses.replace(episode, t=t)
    target = goal_set.positions[(goal_set.index(episode.goal) + 1) % len(goal_set.ids)]
    gaze_t = np.arange(t[0] - 0.3, t[-1], 1 / 60)
    gaze = target + rng.normal(0.0, 0.004, (len(gaze_t), 3))
    offline = GazePrior(goal_set.positions, stale_after_s=stale_gaze_s, average_frames=1)
    inputs, priors, g = [], [], 0
    for i in range(len(t)):
        while g < len(gaze_t) and gaze_t[g] <= t[i]:
            inputs.append((GAZE, m.GazeSample(t=float(gaze_t[g]), seq=g, valid=True, p=tuple(gaze[g]))))
            offline.push(float(gaze_t[g]), gaze[g])
            g += 1
        inputs.append((HAND, m.HandSample(t=float(t[i]), seq=i, p=tuple(map(float, episode.hand[i])),
                                          reach="start" if i == 0 else None)))
        priors.append(offline.prior(max(t[i], float(gaze_t[g - 1]))))
    return episode, inputs, np.array(priors)


def encoded(kind, msg) -> bytes:
    return m.encode_gaze(msg) if kind == GAZE else m.encode_hand(msg)


def test_a_grid_model_with_gaze_equals_predict_proba_with_the_gaze_prior(small_medirl):
    """Gaze and hand samples interleaved in time through the runtime of a MEDIRL model: every
    answer equals ``predict_proba`` with, as its prior, the AFD prior (Mitra eq. 1) of the gaze
    seen so far, fused by Bayes (eq. 2)."""
    from intentd.daemon.model.served import served_model

    dataset, goal_set, grid = small_medirl
    cfg = parse_config({"daemon": {"default_goal_set": "handover"}, "posterior": {"gaze_average_frames": 1},
                        "goal_sets": {"handover": {"ids": list(goal_set.ids),
                                                   "positions": goal_set.positions.tolist()}}})
    out = Collect()
    rt = Runtime(cfg, served_model(grid), out)
    episode, inputs, priors = misleading_gaze_stream(dataset.episodes[2], goal_set, cfg.input.stale_gaze_s)
    for kind, msg in inputs:
        rt.handle(InboxItem(kind, f"intentd/g/{kind}", encoded(kind, msg), time.perf_counter()))
    got = np.array([p.prob for _, p in out.predictions if p.state == "reaching"])
    want = grid.predict_proba(episode, goal_set, prior=priors)
    np.testing.assert_allclose(got, want, atol=1e-12, rtol=0)
    assert np.abs(want - grid.predict_proba(episode, goal_set)).max() > 0.05  # the gaze moved it
    assert rt.errors.get("internal-error", 0) == 0


def test_a_bad_calibration_file_is_a_configuration_error(tmp_path):
    from intentd.daemon.config import ConfigError, parse_config

    bad = tmp_path / "T.json"
    bad.write_text('{"format": "intentd-calibration", "version": 1, "A": [[1, 0], [0, 1]]}')
    with pytest.raises(ConfigError, match="input.calibration"):
        parse_config({**TABLE_CONFIG, "input": {"calibration": str(bad)}})


def forecasting_runtime(served, goal_set) -> tuple[Runtime, Collect]:
    """A runtime serving ``served`` on ``goal_set`` with forecast covariances, under a budget no
    machine misses (so that no forecast is skipped for time), and what it publishes."""
    cfg = parse_config({"daemon": {"default_goal_set": goal_set.name, "budget_ms": 10_000.0},
                        "posterior": {"forecast_covariance": True},
                        "goal_sets": {goal_set.name: {"ids": list(goal_set.ids),
                                                      "positions": goal_set.positions.tolist()}}})
    out = Collect()
    return Runtime(cfg, served, out), out


def test_a_grid_model_is_served_per_sample_and_equals_predict_proba(small_medirl):
    """A MEDIRL model through the same runtime: every hand sample is a state, the posterior equals
    the predictor's own predict_proba row by row, and every answer after the first cell step
    carries the forecast of an offline posterior fed the same samples (a budget no machine
    misses, so that no forecast is skipped for time)."""
    from intentd.daemon.model.served import served_model

    dataset, goal_set, grid = small_medirl
    served = served_model(grid)
    rt, out = forecasting_runtime(served, goal_set)
    cfg = rt.cfg
    assert rt.answerer.forecasts and served.forecast_step_s == pytest.approx(1 / 30)
    for k, episode in enumerate(dataset.episodes[:4]):
        episode = dataclasses.replace(episode, t=episode.t - episode.t[0] + 100.0 + 5 * k)  # one clock
        before = len(out.predictions)
        feed(rt, "g", episode.t, episode.hand, seq0=1000 * k)
        answers = [p for _, p in out.predictions[before:] if p.state == "reaching"]
        got = np.array([p.prob for p in answers])
        np.testing.assert_allclose(got, grid.predict_proba(episode, goal_set), atol=1e-12, rtol=0)
        offline = served.new_posterior(goal_set.positions)
        for i, answer in enumerate(answers):
            offline.update((episode.t[i], tuple(episode.hand[i])))
            if offline.steps == 0:
                assert answer.forecast is None
                continue
            want = offline.forecast(cfg.posterior.forecast_steps, with_cov=True, weights=np.asarray(answer.prob))
            assert answer.forecast is not None, (i, rt.extra, rt.errors)
            np.testing.assert_allclose(answer.forecast.mean, want.means, atol=1e-9, rtol=0)
            np.testing.assert_allclose(answer.forecast.mixture, want.mixture, atol=1e-9, rtol=0)
            np.testing.assert_allclose(answer.forecast.cov, want.cov, atol=1e-12, rtol=0)
    assert rt.extra["forecasts"] > 0 and rt.extra["forecasts_skipped"] == 0
    assert rt.errors.get("internal-error", 0) == 0
    # a goal-set change mid-reach replays the reach's samples into the new goals' posterior
    episode = dataset.episodes[5]
    half = len(episode.t) // 2
    feed(rt, "h", episode.t[:half], episode.hand[:half], seq0=9000)
    pair = m.GoalSetMsg(t=1.0, seq=0, name="pair", ids=goal_set.ids[:2], positions=goal_set.positions[:2])
    rt.handle(InboxItem(GOALS, "intentd/h/goals", m.encode_goal_set(pair), time.perf_counter()))
    last = [p for s, p in out.predictions if s == "h"][-1]
    from intentd.protocol.dataset import GoalSet as DatasetGoalSet
    head = dataclasses.replace(episode, t=episode.t[:half], hand=episode.hand[:half])
    want = grid.predict_proba(head, DatasetGoalSet("pair", pair.ids, np.asarray(pair.positions)))[-1]
    assert last.goal_set == "pair"
    np.testing.assert_allclose(last.prob, want, atol=1e-12, rtol=0)


def test_labels_the_daemon_cannot_use_are_refused_with_a_reason(model):
    from intentd.daemon.inbox import LABEL

    def send_label(rt, **fields):
        rt.handle(InboxItem(LABEL, "intentd/lara/label", m.encode_label(m.Label(t=50.0, seq=0, **fields)),
                            time.perf_counter()))

    rt, out = runtime(model)
    send_label(rt, goal="nowhere")  # not a goal of the subject's set
    send_label(rt, goal="left")  # a goal, but no reach to label
    assert rt.errors["label-unused"] == 2 and [e.field for e in out.errors[-2:]] == ["goal", "t"]
    off, out_off = runtime(model, adaptation={"enabled": False})
    send_label(off, reset=True)
    assert off.errors["label-unused"] == 1 and off.status().taught is None
    send_label(rt, reset=True)  # a reset is always usable while adaptation is on
    assert rt.errors["label-unused"] == 2 and rt.status().model["runtime.adaptation_resets"] == 1
