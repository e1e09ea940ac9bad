"""Fixation detection, target assignment and the AFD gaze prior (Mitra eq. 1) on hand-built traces."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from intentd.daemon.gaze import (
    FixationDetector,
    GazePrior,
    afd_prior,
    assign_targets,
    detect_fixations,
    downsample_average,
    gaze_prior_at,
)

RATE = 30.0  # Hz, Mitra's gaze rate after 4-frame averaging
TARGETS = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.3, 1.0], [-0.3, 0.0, 1.0]])


def build_trace(segments, rate=RATE, noise=0.001, seed=0):
    """Gaze trace from segments ("fix", target point, n samples) / ("sac", n samples) / ("nan", n).

    A saccade moves linearly from the previous fixation point to the next one. Returns t, points and
    the true fixations as (first sample index, last sample index, point).
    """
    rng = np.random.default_rng(seed)
    points, truth = [], []
    fix_points = [np.asarray(s[1], float) for s in segments if s[0] == "fix"]
    k = 0  # index of the next fixation point
    for seg in segments:
        if seg[0] == "fix":
            p, n = np.asarray(seg[1], float), seg[2]
            truth.append((len(points), len(points) + n - 1, p))
            points += list(p + noise * rng.standard_normal((n, 3)))
            k += 1
        elif seg[0] == "sac":
            a, b, n = fix_points[k - 1], fix_points[k], seg[1]
            for s in range(1, n + 1):
                points.append(a + (b - a) * s / (n + 1))
        else:
            points += [np.full(3, np.nan)] * seg[1]
    points = np.array(points)
    return np.arange(len(points)) / rate, points, truth


THREE = [("fix", TARGETS[0], 15), ("sac", 2), ("fix", TARGETS[1], 9), ("sac", 2), ("fix", TARGETS[2], 12)]


@pytest.mark.parametrize("method", ["ivt", "idt"])
def test_three_fixations_with_saccades_found_exactly(method):
    t, points, truth = build_trace(THREE)
    fixations = detect_fixations(t, points, method=method)
    assert len(fixations) == 3
    for fixation, (first, last, point) in zip(fixations, truth):
        assert fixation.start == t[first] and fixation.end == t[last]
        assert fixation.n_samples == last - first + 1
        assert fixation.duration == pytest.approx(t[last] - t[first])
        assert np.linalg.norm(fixation.centroid - point) < 0.002
        assert fixation.origin is None


@pytest.mark.parametrize("method", ["ivt", "idt"])
def test_angular_mode_with_eye_origin(method):
    t, points, truth = build_trace(THREE)
    origins = np.zeros_like(points)
    fixations = detect_fixations(t, points, origins, method=method)
    assert [(f.start, f.end) for f in fixations] == [(t[a], t[b]) for a, b, _ in truth]
    assert all(np.allclose(f.origin, 0.0) for f in fixations)


@pytest.mark.parametrize("method", ["ivt", "idt"])
def test_angular_threshold_differs_from_linear(method):
    # a far gaze point drifting 1 m/s at 10 m is 5.7 deg/s (2.9 deg over 0.5 s): a fixation by
    # angle, a blur by speed (1 m/s > 0.5 m/s; 10 cm in 100 ms > 3 cm dispersion radius)
    t = np.arange(15) / RATE
    points = np.column_stack([1.0 * t, np.zeros_like(t), np.full_like(t, 10.0)])
    angular = detect_fixations(t, points, np.zeros_like(points), method=method, max_dispersion_deg=2.0)
    linear = detect_fixations(t, points, method=method)
    assert len(angular) == 1 and angular[0].n_samples == 15
    assert linear == []


@pytest.mark.parametrize("method", ["ivt", "idt"])
def test_long_blink_splits_a_fixation_short_gap_is_bridged(method):
    # a 200 ms blink (6 invalid samples) inside the middle fixation ends it: two fixations on B
    long_blink = [("fix", TARGETS[0], 15), ("sac", 2), ("fix", TARGETS[1], 6), ("nan", 6),
                  ("fix", TARGETS[1], 6), ("sac", 2), ("fix", TARGETS[2], 12)]
    t, points, truth = build_trace(long_blink)
    fixations = detect_fixations(t, points, method=method)
    assert [(f.start, f.end) for f in fixations] == [(t[a], t[b]) for a, b, _ in truth]
    # a 2-sample gap (67 ms < 75 ms) is bridged: B is one fixation of 6 + 6 valid samples
    short_gap = [("fix", TARGETS[0], 15), ("sac", 2), ("fix", TARGETS[1], 6), ("nan", 1),
                 ("fix", TARGETS[1], 6), ("sac", 2), ("fix", TARGETS[2], 12)]
    t, points, truth = build_trace(short_gap)
    fixations = detect_fixations(t, points, method=method)
    assert len(fixations) == 3
    assert fixations[1].start == t[truth[1][0]] and fixations[1].end == t[truth[2][1]]
    assert fixations[1].n_samples == 12


@pytest.mark.parametrize("method", ["ivt", "idt"])
def test_too_short_fixation_is_not_emitted(method):
    # a 2-sample glance (33 ms) between two fixations is below min_duration (100 ms)
    segments = [("fix", TARGETS[0], 10), ("sac", 1), ("fix", TARGETS[3], 2), ("sac", 1), ("fix", TARGETS[1], 10)]
    t, points, _ = build_trace(segments, noise=0.0)
    fixations = detect_fixations(t, points, method=method)
    assert len(fixations) == 2
    assert np.allclose(fixations[0].centroid, TARGETS[0]) and np.allclose(fixations[1].centroid, TARGETS[1])


@pytest.mark.parametrize("method", ["ivt", "idt"])
def test_streaming_emits_each_fixation_when_it_ends(method):
    t, points, truth = build_trace(THREE)
    detector = FixationDetector(method)
    emitted_at = []
    for i in range(len(t)):
        for _ in detector.push(t[i], points[i]):
            emitted_at.append(i)
    # A and B end at the first saccade sample after them; C is still running until flush
    assert emitted_at == [truth[0][1] + 1, truth[1][1] + 1]
    current = detector.current()
    assert current is not None and current.start == t[truth[2][0]]
    assert [f.start for f in detector.flush()] == [t[truth[2][0]]]
    assert detector.current() is None and detector.flush() == []


def test_gap_of_invalid_samples_closes_fixation_as_soon_as_it_exceeds_max_gap():
    detector = FixationDetector("ivt")
    for i in range(6):
        assert detector.push(i / RATE, TARGETS[0]) == []
    assert detector.push(6 / RATE, [np.nan] * 3) == []  # 33 ms since last valid: may still bridge
    assert detector.push(7 / RATE, [np.nan] * 3) == []  # 67 ms
    (fixation,) = detector.push(8 / RATE, [np.nan] * 3)  # 100 ms > 75 ms: ended
    assert fixation.n_samples == 6 and fixation.end == 5 / RATE


def test_noise_does_not_split_fixations():
    t, points, truth = build_trace(THREE, noise=0.003, seed=3)  # 3 mm per axis at 30 Hz
    for method in ("ivt", "idt"):
        fixations = detect_fixations(t, points, method=method, max_dispersion_m=0.015)
        assert len(fixations) == 3, method
        assert [f.start for f in fixations] == [t[a] for a, _, _ in truth]


def test_bad_input_raises_and_loses_nothing():
    detector = FixationDetector("ivt")
    detector.push(0.0, TARGETS[0])
    detector.push(0.05, TARGETS[0])
    with pytest.raises(ValueError, match="increase strictly"):
        detector.push(0.05, TARGETS[0])
    with pytest.raises(ValueError, match="shape"):
        detector.push(0.1, [1.0, 2.0])
    with pytest.raises(ValueError, match="origin"):
        detector.push(0.1, TARGETS[0], origin=np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        detector.push(float("nan"), TARGETS[0])
    detector.push(0.1, TARGETS[0])  # state intact: the run continues
    (fixation,) = detector.flush()
    assert fixation.n_samples == 3 and fixation.start == 0.0 and fixation.end == 0.1
    with pytest.raises(ValueError, match="method"):
        FixationDetector("hmm")
    with pytest.raises(ValueError, match="max_gap_s"):
        FixationDetector(max_gap_s=0)


def test_downsample_average_four_frames():
    t = np.arange(10) / 120.0
    points = np.arange(30, dtype=float).reshape(10, 3)
    points[1] = np.nan  # excluded from block 0's mean
    points[4:8] = np.nan  # block 1 has no valid frame
    tb, pb = downsample_average(t, points, factor=4)
    assert tb.tolist() == [t[3], t[7]]  # last frame time; the trailing 2 frames are dropped
    assert np.allclose(pb[0], np.mean(np.arange(30, dtype=float).reshape(10, 3)[[0, 2, 3]], axis=0))
    assert np.all(np.isnan(pb[1]))
    with pytest.raises(ValueError):
        downsample_average(t, points, factor=0)


def test_assign_targets_radius_and_angle():
    centroids = np.array([[0.02, 0.0, 1.0], [0.15, 0.0, 1.0], [0.0, 0.6, 2.0]])
    assert assign_targets(centroids, TARGETS, radius_m=0.1).tolist() == [0, -1, -1]
    # the third point lies on the ray from the eye through target 2 (depth error of 1 m): by angle it is 2
    eye = np.zeros((3, 3))
    assert assign_targets(centroids, TARGETS, origins=eye, max_angle_deg=5.0).tolist() == [0, -1, 2]
    assert assign_targets(np.zeros((0, 3)), TARGETS).shape == (0,)


def test_afd_prior_is_mitra_eq1_with_floor():
    # target 0: one 0.5 s fixation (AFD 0.5); target 1: 0.3 s and 0.2 s (AFD 0.25); 2, 3: none
    p = afd_prior([0.5, 0.3, 0.2, 0.4], [0, 1, 1, -1], 4, eps=0.1)
    expected = 0.9 * np.array([2 / 3, 1 / 3, 0.0, 0.0]) + 0.1 / 4
    assert np.allclose(p, expected) and p.sum() == pytest.approx(1.0)
    assert afd_prior([0.5], [0], 4, eps=0.0).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert np.allclose(afd_prior([], [], 4), 0.25)  # no fixation: uniform
    assert np.allclose(afd_prior([0.4], [-1], 4), 0.25)  # only unassigned fixations: uniform
    # the floor lets an unfixated target win once a strong hand likelihood is fused (Mitra eq. 2)
    likelihood = np.array([0.01, 0.01, 1.0, 0.01])
    posterior = p * likelihood / np.sum(p * likelihood)
    assert np.argmax(posterior) == 2
    assert np.argmax(afd_prior([0.5, 0.3, 0.2], [0, 1, 1], 4, eps=0.0) * likelihood) != 2
    with pytest.raises(ValueError):
        afd_prior([0.1], [0], 4, eps=1.5)


def test_gaze_prior_streaming_current_horizon_staleness_reset():
    prior = GazePrior(TARGETS, eps=0.1, horizon_s=2.0, stale_after_s=0.5)
    assert np.allclose(prior.prior(0.0), 0.25)  # nothing yet
    # 1 s on target 1: from 100 ms on, the fixation in progress already steers the prior
    for i in range(31):
        prior.push(i / RATE, TARGETS[1])
    p = prior.prior(1.0)
    assert p.sum() == pytest.approx(1.0) and np.argmax(p) == 1
    assert p[1] == pytest.approx(0.9 + 0.025) and p[0] == pytest.approx(0.025)
    without_current = GazePrior(TARGETS, include_current=False)
    for i in range(31):
        without_current.push(i / RATE, TARGETS[1])
    assert np.allclose(without_current.prior(1.0), 0.25)
    # saccade to target 3 for 0.4 s, then tracking lost: stale after 0.5 s
    for i in range(31, 44):
        prior.push(i / RATE, TARGETS[3])
    p = prior.prior(43 / RATE)
    assert p[1] > p[3] > p[0]  # AFD 1 s vs 0.37 s
    assert np.allclose(prior.prior(43 / RATE + 0.6), 0.25)
    # gaze returns to target 3 at t = 3.5 s: the fixation on 1 (ended at 1 s) is beyond the 2 s horizon
    for i in range(105, 115):
        prior.push(i / RATE, TARGETS[3])
    p = prior.prior(114 / RATE)
    assert np.argmax(p) == 3 and p[1] == pytest.approx(0.025)
    prior.reset()
    assert np.allclose(prior.prior(114 / RATE), 0.25)
    prior.push(0.0, TARGETS[0])  # after reset time may start again


def random_trace(seed, n=240, rate=RATE):
    """Fixations on random targets with saccades, blinks, noise and unassigned glances.

    Segment lengths scale with ``rate`` so that durations stay those of a 30 Hz trace."""
    rng = np.random.default_rng(seed)
    k = max(1, round(rate / RATE))
    segments = []
    while sum(s[-1] for s in segments) < n:
        point = TARGETS[rng.integers(len(TARGETS))] if rng.random() < 0.8 else rng.uniform(-1, 1, 3)
        if segments:
            segments.append(("sac", k * int(rng.integers(1, 3))))
        segments.append(("fix", point, k * int(rng.integers(1, 20))))
        if rng.random() < 0.3:
            segments.append(("nan", k * int(rng.integers(1, 8))))
            segments.append(("fix", point, k * int(rng.integers(1, 10))))
    t, points, _ = build_trace(segments, rate=rate, noise=0.002, seed=seed)
    t = t + rng.uniform(0, 0.004 / k, len(t))  # jittered clock, still increasing
    return t, points


@pytest.mark.parametrize("method", ["ivt", "idt"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("include_current", [True, False])
@pytest.mark.parametrize("with_origin", [False, True])
@pytest.mark.parametrize("horizon_s, stale_after_s", [(3.0, 0.4), (0.3, 1.0)])
def test_gaze_prior_at_equals_streaming_and_is_causal(method, seed, include_current, with_origin, horizon_s,
                                                      stale_after_s):
    gaze_t, gaze = random_trace(seed)
    rng = np.random.default_rng(100 + seed)
    # eye origins: a head drifting slowly about the origin (angles then differ from positions)
    origins = 0.05 * np.sin(gaze_t[:, None] * [0.5, 0.7, 0.3]) if with_origin else None
    hand_t = np.sort(rng.uniform(-0.5, gaze_t[-1] + 2.0, 90))
    hand_t[10] = gaze_t[50]  # a query exactly at a gaze sample time sees that sample
    hand_t.sort()
    options = dict(method=method, horizon_s=horizon_s, stale_after_s=stale_after_s, include_current=include_current)
    batch = gaze_prior_at(hand_t, gaze_t, gaze, TARGETS, gaze_origin=origins, **options)
    assert batch.shape == (90, 4) and np.allclose(batch.sum(axis=1), 1.0)
    assert np.all(batch >= 0.1 / 4 - 1e-12)  # the floor
    # the streaming accumulator, fed sample by sample and asked at each hand time
    streaming = GazePrior(TARGETS, **options)
    rows, j = [], 0
    for time in hand_t:
        while j < len(gaze_t) and gaze_t[j] <= time:
            streaming.push(gaze_t[j], gaze[j], None if origins is None else origins[j])
            j += 1
        rows.append(streaming.prior(time))
    # I-VT batch is computed independently in closed form: equal up to rounding of sums
    assert np.allclose(batch, np.array(rows), rtol=0, atol=1e-12)
    assert len({tuple(np.round(r, 9)) for r in batch}) >= 3  # the trace does move the prior
    # causal: scrambling the gaze after hand_t[k] leaves rows 0..k unchanged
    k = 45
    later = gaze_t > hand_t[k]
    scrambled = gaze.copy()
    scrambled[later] = rng.uniform(-1, 1, (later.sum(), 3))
    again = gaze_prior_at(hand_t, gaze_t, scrambled, TARGETS, gaze_origin=origins, **options)
    assert np.array_equal(again[: k + 1], batch[: k + 1])
    # query order does not matter
    shuffled = np.random.default_rng(3).permutation(len(hand_t))
    assert np.array_equal(
        gaze_prior_at(hand_t[shuffled], gaze_t, gaze, TARGETS, gaze_origin=origins, **options), batch[shuffled]
    )


def test_gaze_prior_at_with_eye_origins_uses_angles():
    # gaze points 1 m behind the targets along the eye ray: too far for the radius, right by angle
    t, points, _ = build_trace(THREE, noise=0.0)
    far = points * 2.0
    origins = np.zeros_like(points)
    by_angle = gaze_prior_at([t[-1]], t, far, TARGETS, gaze_origin=origins)
    by_radius = gaze_prior_at([t[-1]], t, far, TARGETS)
    assert np.allclose(by_radius, 0.25)
    assert by_angle[0, 0] > by_angle[0, 1] > 0.025 and by_angle[0, 3] == pytest.approx(0.025)


def test_four_frame_averaging_rescues_ivt_on_noisy_120hz_gaze():
    # Mitra's setting: 120 Hz gaze; 3 mm noise per axis makes frame-to-frame speed ~0.9 m/s
    segments = [("fix", TARGETS[0], 60), ("sac", 4), ("fix", TARGETS[1], 36), ("sac", 4), ("fix", TARGETS[2], 48)]
    t, points, truth = build_trace(segments, rate=120.0, noise=0.003, seed=5)
    raw = detect_fixations(t, points)
    tb, pb = downsample_average(t, points, factor=4)
    averaged = detect_fixations(tb, pb)
    assert len(raw) < 3  # the raw stream is one long "saccade"
    assert len(averaged) == 3
    for fixation, (_, _, point) in zip(averaged, truth):
        assert np.linalg.norm(fixation.centroid - point) < 0.005


@pytest.mark.parametrize("method", ["ivt", "idt"])
@pytest.mark.parametrize("with_origin", [False, True])
def test_streaming_averaging_equals_batch(method, with_origin):
    gaze_t, gaze = random_trace(11, n=960, rate=120.0)
    origins = 0.05 * np.sin(gaze_t[:, None] * [0.5, 0.7, 0.3]) if with_origin else None
    hand_t = np.sort(np.random.default_rng(4).uniform(0.0, gaze_t[-1] + 0.5, 70))
    options = dict(method=method, average_frames=4, horizon_s=3.0)
    batch = gaze_prior_at(hand_t, gaze_t, gaze, TARGETS, gaze_origin=origins, **options)
    streaming = GazePrior(TARGETS, **options)
    rows, j = [], 0
    for time in hand_t:
        while j < len(gaze_t) and gaze_t[j] <= time:
            streaming.push(gaze_t[j], gaze[j], None if origins is None else origins[j])
            j += 1
        rows.append(streaming.prior(time))
    assert np.allclose(batch, np.array(rows), rtol=0, atol=1e-12)
    assert len({tuple(np.round(r, 9)) for r in batch}) >= 3
    # a block enters only once its fourth frame is in
    prior = GazePrior(TARGETS, average_frames=4)
    for i in range(3):
        prior.push(i / 120.0, TARGETS[0])
    assert prior.detector.last_valid_t is None
    prior.push(3 / 120.0, TARGETS[0])
    assert prior.detector.last_valid_t == 3 / 120.0
    with pytest.raises(ValueError, match="increase strictly"):
        prior.push(3 / 120.0, TARGETS[0])
    with pytest.raises(ValueError, match="average_frames"):
        GazePrior(TARGETS, average_frames=0)


JOV_SESSION = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "jov2023-vr-objects"


@pytest.mark.skipif(not (JOV_SESSION / "data" / "kitchen_cube" / "10" / "S002" / "trackers").is_dir(),
                    reason=f"real data absent: {JOV_SESSION} (see shared/data/README.md)")
def test_real_vr_gaze_points_at_the_target():
    # 50 recorded VR trials (10 candidate targets): at the release the gaze prior's argmax is the
    # true target far above chance (0.1) once 90 Hz hit points are averaged to 30 Hz
    from intentd.tools.import_jov import build_dataset

    dataset, _ = build_dataset(JOV_SESSION, participants={"10"})
    options = dict(average_frames=3, speed_threshold_m_s=1.0, radius_m=0.3)
    hits, raw_hits = [], []
    for episode in dataset.episodes:
        goals = dataset.goals_of(episode)
        truth = goals.index(episode.goal)
        for store, opts in ((hits, options), (raw_hits, {})):
            p = gaze_prior_at(episode.t, episode.gaze_t, episode.gaze, goals.positions, **opts)
            assert np.allclose(p.sum(axis=1), 1.0)
            store.append(np.argmax(p[-1]) == truth and np.ptp(p[-1]) > 0)
    assert np.mean(hits) >= 0.7  # measured 0.84
    assert np.mean(raw_hits) < np.mean(hits)  # raw 90 Hz points break I-VT fixations apart (0.32)


def test_detector_copies_samples_so_a_reused_buffer_is_safe():
    # a caller (e.g. a message decoder) refills one buffer per sample: the jump from A to B must
    # still be seen as a saccade
    detector = FixationDetector("ivt")
    buffer = np.empty(3)
    fixations = []
    for i in range(10):
        buffer[:] = TARGETS[0] if i < 5 else TARGETS[1]
        fixations += detector.push(i / RATE, buffer)
    fixations += detector.flush()
    assert [f.n_samples for f in fixations] == [5, 5]
    assert np.allclose(fixations[0].centroid, TARGETS[0]) and np.allclose(fixations[1].centroid, TARGETS[1])


# -- depth noise: fixations on gaze directions from a viewpoint ---------------------------------


def test_depth_noise_hides_fixations_unless_found_on_directions():
    """Vergence depth jitter of 4 cm per sample (binocular 3D gaze) exceeds the point-speed
    threshold on its own: without an origin the prior stays uniform. The viewpoint estimated from
    training gaze alone (the meeting point of the stretched clouds' axes) lies near the simulated
    eyes, and fixations found on directions from it give the gaze prior back."""
    from intentd.daemon.gaze import estimate_viewpoint
    from intentd.tools.evaluate import episode_gaze_prior, fitted_gaze_options
    from intentd.tools.synth import SCENE_DEFINITIONS, synthesise

    ds = synthesise("handover", 48, 3, 7, gaze_depth_noise=0.04)
    train, test = ds.episodes[:32], ds.episodes[32:]
    options = fitted_gaze_options(train, ds)
    eye = np.asarray(SCENE_DEFINITIONS["handover"].eye)
    # the rays meet at shallow angles, so depth along them is loose; their directions are what count
    assert np.linalg.norm(options["viewpoint"] - eye) < 0.2
    goals = ds.goal_sets["handover"].positions
    to_goals = [(g - options["viewpoint"]) / np.linalg.norm(g - options["viewpoint"]) for g in goals]
    from_eye = [(g - eye) / np.linalg.norm(g - eye) for g in goals]
    assert max(np.degrees(np.arccos(np.clip(a @ b, -1, 1))) for a, b in zip(to_goals, from_eye)) < 8.0  # sin 8 deg: 14% of the depth jitter leaks
    right = {"none": [], "viewpoint": []}
    informed = {"none": [], "viewpoint": []}
    for e in test:
        goals = ds.goals_of(e)
        for name, opts in (("none", {}), ("viewpoint", options)):
            prior = episode_gaze_prior(e, goals, **opts)
            row = prior[len(prior) // 2]
            right[name].append(np.argmax(row) == goals.index(e.goal) and np.ptp(row) > 0)
            informed[name].append(np.ptp(prior[-1]) > 0)
    assert np.mean(informed["none"]) < 0.5  # mostly no fixation at all
    assert np.mean(right["viewpoint"]) >= 0.9 and np.mean(informed["viewpoint"]) == 1.0
    # round clouds (no depth spread) tell nothing: no viewpoint rather than a made-up one
    rng = np.random.default_rng(0)
    targets = np.array([[0.0, 1.0, 0.0], [0.5, 1.0, 0.0]])
    round_clouds = np.concatenate([t + rng.normal(0, 0.01, (200, 3)) for t in targets])
    assert estimate_viewpoint(round_clouds, targets) is None


def test_viewpoint_is_the_origin_of_samples_without_one():
    targets = np.array([[0.0, 1.0, 0.0], [0.4, 1.0, 0.0]])
    head = np.array([0.0, 0.0, 0.4])
    t = np.arange(60) / 30.0
    points = np.tile(targets[1], (60, 1))
    with_view = gaze_prior_at(t, t, points, targets, viewpoint=head)
    explicit = gaze_prior_at(t, t, points, targets, gaze_origin=np.tile(head, (60, 1)))
    np.testing.assert_allclose(with_view, explicit, rtol=0, atol=0)
    streamed = GazePrior(targets, viewpoint=head)
    for ti, p in zip(t, points):
        streamed.push(ti, p)
    np.testing.assert_allclose(streamed.prior(t[-1]), explicit[-1], rtol=1e-12)
    with pytest.raises(ValueError):
        GazePrior(targets, viewpoint=[0.0, np.nan, 1.0])
