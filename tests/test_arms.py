"""The real arms (Panda, UR5 from example-robot-data) and the light one: the same kinematics and
dynamics in MuJoCo and pinocchio wherever the base stands, pink IK within the limits, base
placement, and the demo's up-front checks."""
from __future__ import annotations

import argparse
import dataclasses

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from intentd.sim_bridge.arms import (
    ARMS,
    BasePose,
    PlacementError,
    build_arm,
    parse_base,
    place_base,
    reach_of,
    shoulder_offset,
)
from intentd.sim_bridge.robot import GRIPPER_SITE, Robot, RobotLimits
from intentd.sim_bridge.session import ROBOTS

BASE = BasePose(0.31, 1.17, 0.02, -63.0)  # anywhere but a default


def test_the_command_line_names_every_arm() -> None:
    assert set(ROBOTS) == set(ARMS)


@pytest.mark.parametrize("name", ARMS)
def test_forward_kinematics_and_gravity_agree_between_mujoco_and_pinocchio(name) -> None:
    spec, model, desc = build_arm(name, BASE)
    mj = spec.compile()
    data, pdata = mujoco.MjData(mj), model.createData()
    site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, GRIPPER_SITE)
    rng = np.random.default_rng(11)
    for _ in range(10):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        data.qpos[:] = q
        data.qvel[:] = 0.0
        mujoco.mj_forward(mj, data)
        pin.framesForwardKinematics(model, pdata, q)
        for b in range(1, mj.nbody):  # every body that is a pinocchio frame, and the tool point
            f = model.getFrameId(mj.body(b).name)
            if f < model.nframes:
                np.testing.assert_allclose(pdata.oMf[f].translation, data.xpos[b], atol=1e-9)
                np.testing.assert_allclose(pdata.oMf[f].rotation, data.xmat[b].reshape(3, 3), atol=1e-9)
        np.testing.assert_allclose(pdata.oMf[model.getFrameId(GRIPPER_SITE)].translation, data.site_xpos[site],
                                   atol=1e-9)
        np.testing.assert_allclose(pin.computeGeneralizedGravity(model, pdata, q), data.qfrc_bias, atol=1e-9)
    # the base is where it was asked to be
    root = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, desc.base_body)
    np.testing.assert_allclose(data.xpos[root], [BASE.x, BASE.y, BASE.z], atol=1e-12)


def test_panda_holds_its_pose_with_gravity_compensation_and_sags_without() -> None:
    sag = {}
    for compensate in (True, False):
        robot = Robot.load(robot="panda", scene=False)
        robot.gravity_compensation = compensate
        start = robot.gripper_position()
        for _ in range(100):  # one second of holding the home set-point
            robot.hold()
        sag[compensate] = float(np.linalg.norm(robot.gripper_position() - start))
    assert sag[True] < 1e-3 < sag[False]


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_pink_ik_reaches_targets_within_joint_position_and_speed_limits(name) -> None:
    robot = Robot.load(robot=name, limits=RobotLimits(ik_solver="pink"))
    assert robot.limits.ik_solver == "pink" and RobotLimits().ik_solver == "pink"  # the default
    dt = robot.control_dt
    for target in (np.array([0.2, 0.7, 0.15]), np.array([-0.2, 0.93, 0.08])):
        q_prev = robot.q_cmd.copy()
        for _ in range(200):
            report = robot.step_to(target)
            assert np.all(np.abs(robot.q_cmd - q_prev) <= robot.qdot_max * dt + 1e-9)
            assert np.all(robot.q_cmd >= robot.q_min - 1e-9) and np.all(robot.q_cmd <= robot.q_max + 1e-9)
            q_prev = robot.q_cmd.copy()
        assert not report.clamped
        assert np.linalg.norm(robot.gripper_position() - target) < 3e-3


def test_parse_base() -> None:
    assert parse_base("0.1,1.2,0,-90") == BasePose(0.1, 1.2, 0.0, -90.0)
    assert parse_base("auto") == "auto"
    for bad in ("1,2,3", "a,b,c,d", "1,2,3,nan"):
        with pytest.raises(ValueError):
            parse_base(bad)


def test_auto_placement_reaches_every_point_or_says_why() -> None:
    from intentd.tools.synth import synthesise

    data = synthesise("handover", 30, 3, 1)
    points = np.concatenate([e.hand for e in data.episodes] + [g.positions for g in data.goal_sets.values()])
    for name in ("panda", "light"):
        base = place_base(points, name)
        _, _, desc = build_arm(name)
        reach = reach_of(points, base, desc, shoulder_offset(name)[:3])
        assert reach.all_inside
        horizontal = np.linalg.norm(points[:, :2] - [base.x, base.y], axis=1)
        assert horizontal.min() >= 0.12  # not standing on a goal or in the hand's way
    spread = np.array([[-1.5, 0.0, 0.05], [1.5, 0.0, 0.05], [0.0, 1.5, 0.05]])
    with pytest.raises(PlacementError, match=r"no base placement for the panda reaches all 3 points.*farthest by"):
        place_base(spread, "panda")


def test_panda_hands_over_in_simulated_time() -> None:
    from tests.test_handover import GOALS, POSITIONS, confident_in, hand_samples, scripted_predictions

    from intentd.sim_bridge.handover import run_episode

    times, hand = hand_samples(2)
    base = place_base(np.concatenate([hand, POSITIONS]), "panda")
    robot = Robot.load(robot="panda", base=base)
    result = run_episode(robot, times, hand, GOALS, POSITIONS, "red", mode="predict",
                         predictions=scripted_predictions(confident_in(2)))
    assert result.success and result.correct_delivery


def _demo_args(**kw) -> argparse.Namespace:
    return argparse.Namespace(**{"robot": "panda", "robot_base": "auto", **kw})


def test_demo_checks_frame_and_reach_before_starting() -> None:
    from intentd.protocol.dataset import Dataset, GoalSet
    from intentd.tools.demo import DemoSetupError, check_placement
    from intentd.tools.synth import synthesise

    data = synthesise("handover", 20, 2, 3)
    episodes = data.episodes[:4]
    assert isinstance(check_placement(_demo_args(), data, episodes), BasePose)
    with pytest.raises(DemoSetupError, match=r"cannot reach goals .* by [0-9.]+ m"):
        check_placement(_demo_args(robot_base="0,3,0,0"), data, episodes)
    # the same data in a camera's frame: y up (a Kinect's), the table at y = const
    swap = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    goal_sets = {n: GoalSet(g.name, g.ids, g.positions @ swap.T + [0, 0, 0.6]) for n, g in data.goal_sets.items()}
    camera = Dataset("camera", goal_sets, [dataclasses.replace(e, hand=e.hand @ swap.T + [0, 0, 0.6]) for e in episodes])
    with pytest.raises(DemoSetupError, match=r"not in the workspace frame: .* lie at y ="):
        check_placement(_demo_args(), camera, camera.episodes)
    centimetres = Dataset("cm", {n: GoalSet(g.name, g.ids, 100 * g.positions) for n, g in data.goal_sets.items()},
                          [dataclasses.replace(e, hand=100 * e.hand) for e in episodes])
    with pytest.raises(DemoSetupError, match="not in the workspace frame in metres"):
        check_placement(_demo_args(), centimetres, centimetres.episodes)


def test_real_arms_are_drawn_with_their_stl_meshes() -> None:
    import rerun as rr

    from intentd.sim_bridge.recorder import geom_archetype

    for name in ("panda", "ur5"):
        geoms = Robot.load(robot=name).geoms()
        meshes = [g for g in geoms if g.type == "mesh"]
        assert len(meshes) >= 6 and all(g.mesh_file.endswith(".stl") for g in meshes)
        assert all(isinstance(geom_archetype(g), rr.Asset3D) for g in meshes)


def test_sim_robot_auto_base_is_placed_at_the_first_hand_sample() -> None:
    import zenoh

    from intentd.sim_bridge.bridge import RobotBridge, add_arguments
    from intentd.sim_bridge.session import session_config
    from tests.test_handover import GOALS, POSITIONS

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with zenoh.open(session_config([], [])) as session:
        args = parser.parse_args(["--robot", "panda", "--robot-base", "auto"])
        bridge = RobotBridge(session, args)
        assert bridge.robot is None  # waits for a goal set and a hand
        bridge.pending_goals = (GOALS, POSITIONS)
        bridge._place(np.array([0.0, 0.25, 0.1]))
        assert bridge.robot is not None and bridge.behaviour is not None and bridge.pending_goals is None
        assert bridge.robot.workspace.contains(POSITIONS + [0.0, 0.0, 0.05]).all()  # above each goal, over the floor
        args = parser.parse_args(["--robot", "panda", "--robot-base", "auto"])
        far = RobotBridge(session, args)
        far.pending_goals = (GOALS, POSITIONS * 4)
        with pytest.raises(PlacementError):
            far._place(np.array([0.0, 0.25, 0.1]))
        bridge.close()
        far.close()
