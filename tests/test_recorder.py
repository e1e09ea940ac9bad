"""The rerun recorder: a real recording written to disk and read back with RrdReader."""
from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import rerun as rr

from intentd.sim_bridge.blueprint import default_blueprint
from intentd.sim_bridge.recorder import GOAL_RADIUS, MAP_GOAL_RADIUS, Recorder, goal_colours
from intentd.sim_bridge.robot import Robot

IDS = ("yellow", "black", "red", "green")
POSITIONS = np.array([[-0.45, 1.06, 0.0], [-0.30, 0.90, 0.0], [0.30, 0.90, 0.0], [0.45, 1.06, 0.0]])


def rows(path: Path, entity: str, column: str) -> list[tuple[dict, object]]:
    """(timeline values, component value) for every row of ``entity`` carrying ``column``."""
    out = []
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if column not in batch.schema.names:
            continue
        times = {name: batch.column(name).cast("int64").to_pylist()  # durations as ns
                 for name in ("sample_time", "tick") if name in batch.schema.names}
        values = batch.column(column).to_pylist()
        for i, value in enumerate(values):
            out.append(({k: v[i] for k, v in times.items()}, value))
    return out


def summary(path: Path) -> str:
    return str(rr.chunk.RrdReader(path).stream().collect().summary())


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.load()


@pytest.fixture(scope="module")
def recording(tmp_path_factory, robot: Robot) -> tuple[Path, dict]:
    """A short session: 20 ticks of hand, gaze, predictions with forecasts, robot and takeover."""
    path = tmp_path_factory.mktemp("rec") / "session.rrd"
    rng = np.random.default_rng(0)
    logged = {"prob": [], "latency": [], "hand": []}
    with Recorder(path=path, recording_id="recorder-test", flush_interval=0.0) as rec:
        rec.set_time(0.0, 0)
        rec.log_goals(IDS, POSITIONS)
        for k in range(20):
            t = k / 30
            rec.set_time(t, k)
            hand = np.array([0.01 * k, 0.2 + 0.02 * k, 0.1])
            rec.log_hand(hand)
            logged["hand"].append(hand)
            rec.log_gaze(POSITIONS[2] + rng.normal(0, 0.01, 3), valid=(k % 7 != 3))
            prob = rng.dirichlet(np.ones(4))
            means = np.linspace(hand, POSITIONS, 15, axis=1)  # (G, S, 3)
            rec.log_prediction(IDS, prob, means=means, mixture=np.einsum("g,gsi->si", prob, means),
                               proc_us=100.0 + k, overrun=(k in (5, 12)))
            logged["prob"].append(prob)
            logged["latency"].append(100.0 + k)
            rec.log_robot(robot)
            rec.log_takeover([0.2, 0.6, 0.12] if k >= 10 else None)
        rec.log_fixation(POSITIONS[2])
        rec.log_event("takeover at 0.60 s")
        rec.log_probability_columns(np.array([1.0, 1.1, 1.2]), IDS, np.array([[0.7, 0.1, 0.1, 0.1]] * 3))
    return path, logged


def test_entities_and_timelines(recording) -> None:
    path, _ = recording
    text = summary(path)
    for entity in ("/world/goals", "/world/hand", "/world/hand/trail", "/world/gaze", "/world/gaze/fixations",
                   "/world/forecast/red", "/world/forecast/yellow", "/world/mixture", "/world/takeover",
                   "/world/robot/upper_arm", "/world/robot/upper_arm/upper_arm_link", "/world/block",
                   "/plots/probability/red", "/plots/entropy", "/plots/latency_us", "/plots/overruns", "/events"):
        assert entity + " " in text, entity
    hand = rows(path, "/world/hand", "Points3D:positions")
    assert len(hand) == 20
    assert [r[0]["tick"] for r in hand] == list(range(20))
    np.testing.assert_allclose([r[0]["sample_time"] for r in hand], np.arange(20) / 30 * 1e9, atol=1)  # ns


def test_logged_values_read_back(recording) -> None:
    path, logged = recording
    red = [r for r in rows(path, "/plots/probability/red", "Scalars:scalars") if "tick" in r[0]]
    np.testing.assert_allclose([v[0] for _, v in red], [p[2] for p in logged["prob"]])
    latency = rows(path, "/plots/latency_us", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for _, v in latency], logged["latency"])
    overruns = [v[0] for _, v in rows(path, "/plots/overruns", "Scalars:scalars")]
    assert overruns[4] == 0 and overruns[5] == 1 and overruns[-1] == 2
    entropy = [v[0] for _, v in rows(path, "/plots/entropy", "Scalars:scalars")]
    expected = [-np.sum(p * np.log(p)) for p in logged["prob"]]
    np.testing.assert_allclose(entropy, expected, rtol=1e-12)
    hand = [v[0] for _, v in rows(path, "/world/hand", "Points3D:positions")]
    np.testing.assert_allclose(hand, logged["hand"], atol=1e-6)  # positions are float32
    # The bulk history written with send_columns.
    bulk = [r for r in rows(path, "/plots/probability/yellow", "Scalars:scalars") if "tick" not in r[0]]
    assert [r[0]["sample_time"] for r in bulk] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
    np.testing.assert_allclose([v[0] for _, v in bulk], 0.7)


def test_map_goal_is_enlarged_and_forecast_opacity_follows_probability(recording) -> None:
    path, logged = recording
    radii = [v for _, v in rows(path, "/world/goals", "Points3D:radii")]
    last = radii[-1]
    map_index = int(np.argmax(logged["prob"][-1]))
    assert last[map_index] == pytest.approx(MAP_GOAL_RADIUS)
    assert all(r == pytest.approx(GOAL_RADIUS) for i, r in enumerate(last) if i != map_index)
    colours = [v for _, v in rows(path, "/world/forecast/red", "LineStrips3D:colors")]
    alpha = [c[0] & 0xFF for c in colours]  # rerun packs RGBA into one u32
    expected = np.round(40 + 215 * np.array([p[2] for p in logged["prob"]]))
    np.testing.assert_array_equal(alpha, expected)


def test_takeover_cleared_then_shown(recording) -> None:
    path, _ = recording
    cleared = rows(path, "/world/takeover", "Clear:is_recursive")
    shown = rows(path, "/world/takeover", "Points3D:positions")
    assert len(cleared) == 10 and len(shown) == 10
    assert min(r[0]["tick"] for r in shown) == 10
    invalid_gaze = rows(path, "/world/gaze", "Clear:is_recursive")
    assert [r[0]["tick"] for r in invalid_gaze] == [3, 10, 17]


def test_blueprint_is_embedded(recording) -> None:
    path, _ = recording
    reader = rr.chunk.RrdReader(path)
    assert len(reader.blueprints()) == 1
    assert [r.recording_id for r in reader.recordings()] == ["recorder-test"]


def test_robot_geoms_match_mujoco(recording, robot: Robot) -> None:
    """Capsule endpoints from the recording equal MuJoCo's geom endpoints in the world frame."""
    path, _ = recording
    m, d = robot.model, robot.data
    body = "upper_arm"
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "upper_arm_link")
    start = np.array(rows(path, f"/world/robot/{body}/upper_arm_link", "Capsules3D:translations")[0][1][0])
    length = rows(path, f"/world/robot/{body}/upper_arm_link", "Capsules3D:lengths")[0][1][0]
    translation = np.array(rows(path, f"/world/robot/{body}", "Transform3D:translation")[-1][1][0])
    x, y, z, w = rows(path, f"/world/robot/{body}", "Transform3D:quaternion")[-1][1][0]
    gx, gy, gz, gw = rows(path, f"/world/robot/{body}/upper_arm_link", "Capsules3D:quaternions")[0][1][0]

    def matrix(w, x, y, z):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, np.array([w, x, y, z]))
        return R.reshape(3, 3)

    R = matrix(w, x, y, z)
    world_start = translation + R @ start
    # rerun: the capsule runs from its translation along its own rotated +z for `length`.
    world_end = world_start + R @ matrix(gw, gx, gy, gz) @ np.array([0.0, 0.0, length])
    axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
    half = m.geom_size[g][1]
    np.testing.assert_allclose(world_start, d.geom_xpos[g] - half * axis, atol=1e-5)
    np.testing.assert_allclose(world_end, d.geom_xpos[g] + half * axis, atol=1e-5)
    static = rows(path, f"/world/robot/{body}/upper_arm_link", "Capsules3D:radii")
    assert static[0][0] == {} and static[0][1][0] == pytest.approx(m.geom_size[g][0])  # static: no timeline
    assert "Boxes3D:half_sizes" in summary(path).split("/world/robot/gripper_body/palm ")[1].splitlines()[0]


def test_sinks_and_validation(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs a sink"):
        Recorder()
    rec = Recorder(path=tmp_path / "sub" / "x.rrd")
    rec.set_time(0.5, 1)
    with pytest.raises(ValueError, match="positions of shape"):
        rec.log_goals(IDS, POSITIONS[:2])
    with pytest.raises(ValueError, match="probabilities of shape"):
        rec.log_prediction(IDS, np.ones(3) / 3)
    rec.log_goals(IDS, POSITIONS)
    rec.close()
    rec.close()  # idempotent
    assert "/world/goals " in summary(tmp_path / "sub" / "x.rrd")


def test_goal_colours_and_blueprint() -> None:
    colours = goal_colours(("red", "mystery", "GREEN"))
    assert tuple(colours[0]) == (220, 40, 40) and tuple(colours[2]) == (40, 170, 70)
    assert colours.dtype == np.uint8 and colours.shape == (3, 3)
    assert isinstance(default_blueprint(), rr.blueprint.Blueprint)


def test_nothing_is_static_by_accident(tmp_path: Path) -> None:
    """Logging before the first set_time lands at time 0, not in the static store."""
    path = tmp_path / "early.rrd"
    with Recorder(path=path) as rec:
        rec.log_goals(IDS, POSITIONS)
        rec.reset_trail()
    goals = rows(path, "/world/goals", "Points3D:positions")
    assert len(goals) == 1 and goals[0][0] == {"sample_time": 0, "tick": 0}
    assert "static=True" not in [line for line in summary(path).splitlines() if line.startswith("/world/goals ")][0]
