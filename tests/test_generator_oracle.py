"""The synthetic generator's own posterior: its model of a reach is the generator's, its
posterior is a distribution in every row, causal, and it refuses data it was not built for."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from intentd.protocol.dataset import Dataset
from intentd.tools import evaluate, synth
from intentd.tools.baselines import DirectionBaseline
from intentd.tools.evaluate import METHODS, MethodUnavailable, cut_episode
from intentd.tools.generator_oracle import GeneratorOracle
from intentd.tools.metrics import fraction_rows


@pytest.fixture(scope="module")
def handover():
    return synth.synthesise("handover", 48, 4, seed=21)


@pytest.fixture(scope="module")
def oracle(handover):
    return GeneratorOracle().fit(handover.episodes, handover)


def _drawn_reaches(person, goal, duration, t, count, seed):
    """Reaches to ``goal`` of exactly ``duration`` drawn by the generator's own code, at times ``t``."""
    rng = np.random.default_rng(seed)
    rest = np.asarray(synth.SCENE_DEFINITIONS["handover"].rest)
    out = np.empty((count, len(t), 3))
    for k in range(count):
        start = rest + rng.normal(0.0, synth.START_SD_M, 3)
        aim = goal + rng.normal(0.0, synth.AIM_SD_M)
        t_fine, path = synth._reach_path(rng, person, start, aim, duration)
        clamped = np.minimum(t, duration)
        out[k] = np.column_stack([np.interp(clamped, t_fine, path[:, a]) for a in range(3)])
        out[k] += rng.normal(0.0, person.track_jitter, (len(t), 3))
    return out


def test_the_reach_model_has_the_generators_mean_and_covariance(oracle, handover):
    """Mean and covariance of one duration node against 1500 reaches the generator draws: the
    mean within a millimetre, every standard deviation within 6%, and the mean squared whitened
    residual per coordinate 1 (its sampling sd here is about 0.004)."""
    person = oracle.people_["s02"]
    goal = handover.goal_sets["handover"].positions[2]
    nodes = oracle._nodes(person, goal)
    node = nodes.chunk(len(nodes) // 2 + 6, len(nodes) // 2 + 7)  # a little slower than nominal
    duration = float(node.duration[0])
    t = np.arange(0.0, duration + 0.1, 1.0 / 30.0)  # through the arrival and the rest after it
    mean, cov = oracle.moments(node, t, goal)
    drawn = _drawn_reaches(person, goal, duration, t, 1500, seed=5)
    assert np.max(np.abs(drawn.mean(axis=0) - mean[0])) < 1e-3
    sd_model = np.sqrt(np.diag(cov[0]))
    sd_drawn = drawn.reshape(len(drawn), -1).std(axis=0)
    assert np.all(np.abs(sd_drawn / sd_model - 1.0) < 0.06)
    factor = np.linalg.cholesky(cov[0])
    white = np.linalg.solve(factor, (drawn.reshape(len(drawn), -1) - mean[0].reshape(-1)).T)
    assert abs(np.mean(white**2) - 1.0) < 0.03
    # and the motor noise matters: without it the same reaches are far from the model
    no_motor = oracle.moments(replace(node, motor_gain_sq=np.zeros(1)), t, goal)[1]
    white = np.linalg.solve(np.linalg.cholesky(no_motor[0]), (drawn.reshape(len(drawn), -1) - mean[0].reshape(-1)).T)
    assert np.mean(white**2) > 1.1


@pytest.mark.parametrize("tempo_factor", [1.0, 2.0])
def test_the_new_persons_durations_are_the_populations(tempo_factor):
    """The population's log-duration nodes carry the distribution of durations the generator
    gives new people (its mean and spread within 0.01); with the tempo unknown, of new people
    whose population is anywhere from twice as fast to twice as slow."""
    oracle = GeneratorOracle(knows="population", tempo_factor=tempo_factor).fit(
        [], synth.synthesise("handover", 4, 2, seed=1))
    goal = np.asarray(synth.HANDOVER_GOALS["green"])
    nodes = oracle._nodes(None, goal)
    weights = np.exp(nodes.log_weight)
    assert abs(weights.sum() - 1.0) < 1e-12
    log_duration = np.log(nodes.duration)
    node_mean = float(weights @ log_duration)
    node_sd = float(np.sqrt(weights @ (log_duration - node_mean) ** 2))
    rng = np.random.default_rng(3)
    scene = synth.SCENE_DEFINITIONS["handover"]
    distance = float(np.linalg.norm(goal - np.asarray(scene.rest)))
    drawn = []
    for _ in range(3000):
        tempo = float(np.exp(rng.uniform(-1.0, 1.0) * np.log(tempo_factor)))
        person = synth._subjects(rng, 1, scene, speed=tempo)[0]
        drawn.append(np.log(synth._duration(rng, person, distance, scene.target_width, tempo)))
    assert abs(node_mean - np.mean(drawn)) < 0.01
    assert abs(node_sd - np.std(drawn)) < 0.01


@pytest.mark.parametrize("knows", ["person", "population"])
def test_rows_are_distributions_and_causal(handover, knows):
    oracle = GeneratorOracle(knows=knows).fit(handover.episodes, handover)
    episode = handover.episodes[5]
    goals = handover.goals_of(episode)
    full = oracle.predict_proba(episode, goals)
    assert full.shape == (len(episode.t), len(goals.ids))
    assert np.all(np.isfinite(full)) and np.allclose(full.sum(axis=1), 1.0, atol=1e-12)
    fresh = GeneratorOracle(knows=knows).fit(handover.episodes, handover)  # no cached reach
    seen = cut_episode(episode, float(episode.t[len(episode.t) // 2]))
    assert np.allclose(fresh.predict_proba(seen, goals), full[: len(seen.t)], atol=1e-12)
    # a prior is fused by Bayes: a goal with prior zero gets probability zero
    prior = np.array([0.0, 1.0, 1.0, 1.0]) / 3.0
    fused = oracle.predict_proba(episode, goals, prior=prior)
    assert np.all(fused[:, 0] == 0.0) and np.allclose(fused.sum(axis=1), 1.0)


def test_each_reach_is_most_likely_under_its_own_person(oracle, handover):
    """`synth.population` rebuilds the very people the seed drew: a whole reach is more likely
    under its own person's habits than under the others', on average over the reaches."""
    margins = []
    for episode in handover.episodes[:16]:
        goals = handover.goals_of(episode)
        true = goals.index(episode.goal)
        own = oracle.log_likelihood(episode, goals)[-1, true]
        others = []
        for name in oracle.people_:
            if name != episode.subject:
                as_other = replace(episode, subject=name, episode=f"{episode.episode}-{name}")
                others.append(oracle.log_likelihood(as_other, goals)[-1, true])
        margins.append(own - max(others))
    assert np.mean(margins) > 0 and np.mean(np.array(margins) > 0) >= 0.75


def test_the_ceiling_is_above_a_baseline(oracle, handover):
    """At 40-60% of the reach the generator's posterior has a lower log loss than `direction`
    fitted on the same people, on their other reaches."""
    train = [e for e in handover.episodes if e.split != "test"]
    test = [e for e in handover.episodes if e.split == "test"] or handover.episodes[:8]
    direction = DirectionBaseline().fit(train, handover)
    fractions = np.array([0.4, 0.5, 0.6])
    loss = {"oracle": [], "direction": []}
    for episode in test:
        goals = handover.goals_of(episode)
        true = goals.index(episode.goal)
        rows = fraction_rows(episode.t, fractions)
        for name, model in (("oracle", oracle), ("direction", direction)):
            loss[name].append(-np.log(model.predict_proba(episode, goals)[rows, true]))
    assert np.mean(loss["oracle"]) < np.mean(loss["direction"]) - 0.2


def test_it_refuses_what_it_was_not_built_for(oracle, handover):
    real = Dataset(name="recorded", goal_sets=handover.goal_sets, episodes=handover.episodes[:4])
    with pytest.raises(ValueError, match="written by `intentd synth`"):
        GeneratorOracle().fit(real.episodes, real)
    with pytest.raises(ValueError, match="written by `intentd synth`"):
        oracle.for_test_set(real)
    for broken in ({"scene": "handover"}, {"scene": "kitchen", "subjects": 4, "seed": 1},
                   {"scene": "handover", "subjects": "4", "seed": 1}):
        with pytest.raises(ValueError, match="written by `intentd synth`"):
            GeneratorOracle().fit([], Dataset(name="odd", goal_sets=handover.goal_sets, episodes=[],
                                              extra={"synth": broken}))
    with pytest.raises(MethodUnavailable):
        METHODS["generator_oracle"].fit(real.episodes, real, 0)
    stranger = replace(handover.episodes[0], subject="s99")
    with pytest.raises(ValueError, match="not one of the generator's people"):
        oracle.predict_proba(stranger, handover.goals_of(stranger))
    with pytest.raises(ValueError, match="knows"):
        GeneratorOracle(knows="everything")
    with pytest.raises(ValueError, match="tempo_factor"):
        GeneratorOracle(knows="person", tempo_factor=2.0)


def test_it_scores_the_test_sets_people(oracle, handover):
    """Another `intentd synth` run's people are other people: the posterior for them is built
    from that run's generator, and equals one fitted on it directly."""
    other_seed = synth.synthesise("handover", 8, 4, seed=22)
    assert oracle.for_test_set(handover) is oracle
    bound = oracle.for_test_set(other_seed)
    episode = other_seed.episodes[0]
    direct = GeneratorOracle().fit([], other_seed).predict_proba(episode, other_seed.goals_of(episode))
    assert np.array_equal(bound.predict_proba(episode, other_seed.goals_of(episode)), direct)
    assert not np.allclose(oracle.predict_proba(episode, other_seed.goals_of(episode)), direct)


def test_scored_when_named_unavailable_on_recorded_data(handover):
    assert "generator_oracle" not in evaluate._method_names(None)
    assert evaluate._method_names(["generator_oracle"]) == ["generator_oracle"]
    other_seed = synth.synthesise("handover", 12, 4, seed=22)
    result = evaluate.evaluate(handover, handover.episodes, other_seed, other_seed.episodes[:3],
                               methods=["generator_oracle", "direction"], fractions=np.array([0.5, 1.0]),
                               forecast=False)
    assert "generator_oracle" in result.scores and "direction" in result.scores
    recorded = Dataset(name="recorded", goal_sets=other_seed.goal_sets, episodes=other_seed.episodes)
    result = evaluate.evaluate(handover, handover.episodes, recorded, recorded.episodes[:3],
                               methods=["generator_oracle", "direction"], fractions=np.array([0.5, 1.0]),
                               forecast=False)
    assert "generator_oracle" in result.unavailable and "direction" in result.scores
