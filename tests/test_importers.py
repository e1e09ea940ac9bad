"""Importers of the recorded data sets: restricted unpickling, mapping to dataset v1, real files."""
from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np
import pytest

from intentd.protocol.calibration import AffineMap, write_calibration
from intentd.protocol.dataset import read_dataset
from intentd.tools import import_intent_traj, import_jov
from intentd.tools.cli import main
from intentd.tools.import_intent_traj import UnsafePickleError, load_kinect_pickle

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KINECT_FILE = SHARED_DATA / "intent-traj-kinect" / "human_kinect.pkl"
JOV_ROOT = SHARED_DATA / "jov2023-vr-objects"


# ---------------------------------------------------------------------------------------------
# Intent_Traj Kinect pickle


class JoblibLikePickler(pickle._Pickler):
    """Writes arrays the way joblib's NumpyPickler does: a NumpyArrayWrapper record whose BUILD is
    followed by the raw array bytes (optionally with joblib >= 1.2 alignment padding)."""

    def __init__(self, file, align=False):
        super().__init__(file, protocol=3)
        self.align = align

    def save(self, obj, save_persistent_id=True):
        if isinstance(obj, np.ndarray):
            fortran = obj.flags.f_contiguous and not obj.flags.c_contiguous
            self.write(pickle.GLOBAL + b"joblib.numpy_pickle\nNumpyArrayWrapper\n")
            self.write(pickle.EMPTY_TUPLE + pickle.NEWOBJ)
            meta = {"subclass": np.ndarray, "shape": obj.shape, "order": "F" if fortran else "C",
                    "dtype": obj.dtype, "allow_mmap": True}
            if self.align:
                meta["numpy_array_alignment_bytes"] = 16
            super().save(meta)
            self.write(pickle.BUILD)
            if self.align:
                self.write(bytes([3]) + b"\0\0\0")
            self.write(obj.tobytes(order="F" if fortran else "C"))
            return
        super().save(obj, save_persistent_id)


def joblib_bytes(obj, align=False) -> bytes:
    buffer = io.BytesIO()
    JoblibLikePickler(buffer, align=align).dump(obj)
    return buffer.getvalue()


# goal positions in cm, as in the source
GOAL_CM = {0: [23.7, -4.4, 86.1], 1: [15.4, -5.3, 60.2], 3: [28.0, -5.5, 74.1],
           4: [-26.4, -4.9, 71.5], 6: [-14.5, -8.7, 51.8], 9: [-1.1, -6.1, 55.2]}
START_CM = np.array([-9.0, -6.0, 77.0])


def kinect_fixture(seed=0):
    """The source structure in miniature: every action twice in train, once in valid and test."""
    rng = np.random.default_rng(seed)
    data, stamp = {}, 1562347000
    for split, reps in (("train", 2), ("valid", 1), ("test", 1)):
        part = {"traj": [], "speed": [], "feature": [], "action": [], "id": []}
        for action in range(12):
            for _ in range(reps):
                end = np.array(GOAL_CM.get(action, [0.0, 0.0, 70.0])) + rng.normal(0, 1.0, 3)
                n = int(rng.integers(8, 15))
                traj = (START_CM + np.linspace(0, 1, n)[:, None] * (end - START_CM)).astype(np.float32)
                part["traj"].append(traj)
                speed = np.vstack([np.zeros((1, 3)), np.diff(traj.astype(np.float64), axis=0)])
                part["speed"].append(speed)
                part["feature"].append(np.asfortranarray(speed))  # exercises order "F"
                part["action"].append(action)
                part["id"].append(f"{action}_{stamp}.p.detect3")
                stamp += 7
        data[split] = part
    return data


def test_restricted_unpickler_reads_joblib_arrays_exactly():
    data = kinect_fixture()
    for align in (False, True):
        loaded = load_kinect_pickle(joblib_bytes(data, align=align))
        for split in data:
            assert loaded[split]["action"] == data[split]["action"] and loaded[split]["id"] == data[split]["id"]
            for key in ("traj", "speed", "feature"):
                for a, b in zip(loaded[split][key], data[split][key]):
                    assert a.dtype == b.dtype and np.array_equal(a, b)


def test_crafted_pickles_are_refused_without_running_code(tmp_path):
    marker = tmp_path / "ran"
    command = f"touch {marker}".encode()
    os_system = b"cos\nsystem\n(S'" + command + b"'\ntR."

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    cases = {
        "os.system": os_system,
        "via __reduce__": pickle.dumps({"train": Evil()}, protocol=3),
        "builtins.eval": b"cbuiltins\neval\n(S'1+1'\ntR.",
        "numpy other": b"cnumpy\nload\n(S'x'\ntR.",
    }
    for name, payload in cases.items():
        with pytest.raises(UnsafePickleError, match="refused global"):
            load_kinect_pickle(payload)
    assert not marker.exists()
    # calling the admitted ndarray name (an inert marker) fails cleanly, allocates nothing
    with pytest.raises(pickle.UnpicklingError):
        load_kinect_pickle(b"cnumpy\nndarray\n(J\x00\xca\x9a;\x85tR.")
    # object arrays would need nested pickles: refused
    with pytest.raises(UnsafePickleError, match="plain numeric"):
        load_kinect_pickle(joblib_bytes([np.array([1, "a"], dtype=object)]))
    # a shape whose byte count overflows 64 bits reads nothing and fails cleanly
    huge = joblib_bytes([np.zeros((2, 3), np.float32)]).replace(b"K\x02K\x03\x86", b"\x8a\x08" + (2**62).to_bytes(8, "little") + b"K\x08\x86")
    assert huge != joblib_bytes([np.zeros((2, 3), np.float32)])
    with pytest.raises(pickle.UnpicklingError, match="larger than the file"):
        load_kinect_pickle(huge)
    # a file cut inside an array
    fixture = kinect_fixture()
    stream = joblib_bytes(fixture)
    first_array = stream.index(fixture["train"]["traj"][0].tobytes())
    with pytest.raises(pickle.UnpicklingError, match="ends inside an array"):
        load_kinect_pickle(stream[: first_array + 10])
    with pytest.raises(pickle.UnpicklingError, match="damaged"):
        load_kinect_pickle(stream[: first_array - 1])  # ends before the first BUILD
    # the command refuses too, writes nothing and says why
    bad, out = tmp_path / "evil.pkl", tmp_path / "out"
    bad.write_bytes(os_system)
    assert main(["import", "intent-traj", str(bad), str(out)]) == 2
    assert not out.exists() and not marker.exists()


def test_import_intent_traj_maps_to_dataset_v1(tmp_path, capsys):
    data = kinect_fixture()
    source, out = tmp_path / "human_kinect.pkl", tmp_path / "kinect"
    source.write_bytes(joblib_bytes(data))
    assert main(["import", "intent-traj", str(tmp_path), str(out)]) == 0  # a folder finds the file
    assert "wrote" in capsys.readouterr().out
    dataset = read_dataset(out)
    goals = dataset.goal_sets["card-making"]
    assert goals.ids == ("card", "red_sharpie", "baymax_card", "scissors", "glue_stick", "black_sharpie")
    for goal_id, action in zip(goals.ids, (0, 1, 3, 4, 6, 9)):
        ends = [traj[-1] for traj, a in zip(data["train"]["traj"], data["train"]["action"]) if a == action]
        assert np.allclose(goals.positions[goals.index(goal_id)], np.mean(np.array(ends, float) * 0.01, axis=0))
    # only reach-to-take actions become episodes: 6 goals x (2 train + 1 valid + 1 test)
    assert len(dataset.episodes) == 24
    assert {(e.split, e.subject) for e in dataset.episodes} == {("train", "A"), ("valid", "A"), ("test", "B")}
    by_id = {e.episode: e for e in dataset.episodes}
    for split, part in data.items():
        for traj, action, name in zip(part["traj"], part["action"], part["id"]):
            stem = name.removesuffix(".p.detect3")
            if action not in (0, 1, 3, 4, 6, 9):
                assert stem not in by_id
                continue
            episode = by_id[stem]
            assert episode.goal == import_intent_traj.GOALS[action]
            assert np.array_equal(episode.hand, traj.astype(np.float64) * 0.01)  # cm -> m
            assert np.array_equal(episode.t, np.arange(len(traj)) / 20.0)
            assert episode.gaze is None
    assert dataset.extra["rate_hz"] == 20.0


def test_import_intent_traj_applies_calibration(tmp_path):
    data = kinect_fixture(seed=1)
    source, out, calibration = tmp_path / "k.pkl", tmp_path / "out", tmp_path / "T.json"
    source.write_bytes(joblib_bytes(data))
    A = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    b = np.array([0.5, 0.0, -0.2])
    write_calibration(AffineMap(A, b, 0.001, 0.002, 10), calibration)
    assert main(["import", "intent-traj", str(source), str(out), "--calibration", str(calibration), "--rate", "30"]) == 0
    dataset = read_dataset(out)
    first = dataset.episodes[0]
    traj = next(t for t, n in zip(data["train"]["traj"], data["train"]["id"]) if n.startswith(first.episode))
    assert np.allclose(first.hand, (traj * 0.01) @ A.T + b)
    assert np.allclose(first.t[1], 1 / 30)
    assert dataset.extra["calibration"]["b"] == b.tolist()


def test_malformed_structure_is_reported(tmp_path, capsys):
    data = kinect_fixture()
    data["valid"]["action"].pop()
    source = tmp_path / "k.pkl"
    source.write_bytes(joblib_bytes(data))
    assert main(["import", "intent-traj", str(source), str(tmp_path / "out")]) == 2
    assert "valid: traj, action and id lists differ in length" in capsys.readouterr().err


@pytest.mark.skipif(not KINECT_FILE.is_file(), reason=f"real data absent: {KINECT_FILE} (see shared/data/README.md)")
def test_real_kinect_file(tmp_path):
    data = load_kinect_pickle(KINECT_FILE)
    dataset = import_intent_traj.build_dataset(data)
    counts = {s: sum(e.split == s for e in dataset.episodes) for s in ("train", "valid", "test")}
    assert counts == {"train": 260, "valid": 37, "test": 59}
    positions = dataset.goal_sets["card-making"].positions
    distances = np.linalg.norm(positions[:, None] - positions[None], axis=2)[np.triu_indices(6, 1)]
    assert distances.min() == pytest.approx(0.128, abs=0.001)  # README: min inter-goal 12.8 cm
    assert 0.15 < import_intent_traj.reach_sanity(dataset) < 0.45  # metres: cm was the right unit
    # actor B's endpoints lie 2-7 cm from actor A's goal positions (README)
    goals = dataset.goal_sets["card-making"]
    for goal in goals.ids:
        ends = [e.hand[-1] for e in dataset.episodes if e.split == "test" and e.goal == goal]
        assert 0.01 < np.linalg.norm(np.mean(ends, axis=0) - goals.positions[goals.index(goal)]) < 0.08
    import_intent_traj.write_dataset(dataset, tmp_path / "out")
    assert len(read_dataset(tmp_path / "out").episodes) == 356


# ---------------------------------------------------------------------------------------------
# JoV VR recordings

TRIAL_HEADER = ("experiment,ppid,session_num,trial_num,scene,target,response_mode,target_pos_x,target_pos_y,"
                "target_pos_z,t_response_start,t_response_end,VR_move_location_0,Eye_gaze_location_0")
MOVE_HEADER = "time,head_pos_x,head_pos_y,head_pos_z,right_pos_x,right_pos_y,right_pos_z,grab_force,grab,trigger"
GAZE_HEADER = "time,ori_x,ori_y,ori_z,gaze_x,gaze_y,gaze_z,gaze_object,pupil_l"
TARGETS = {"K01_L04": (-1.087051, 0.883797, 1.18928), "K01_L12": (0.050392, 0.908097, 1.171279),
           "O02_L01": (0.024424, 0.523493, -1.377002)}


def write_session(root, folder, ppid, session, trials, trackers=True):
    """trials: (trial number, target, response start, response end, grab interval or None, with files)."""
    directory = root / "data" / folder / str(ppid) / session
    (directory / "session_info").mkdir(parents=True)
    rows = [TRIAL_HEADER]
    scene, mode = folder.split("_")
    for number, target, start, end, grab, files in trials:
        move = f"Pilot/{ppid}/{session}/trackers/VR_move_T{number:03d}.csv"
        gaze = f"Pilot/{ppid}/{session}/trackers/Eye_gaze_T{number:03d}.csv"
        x, y, z = TARGETS[target]
        rows.append(f"Pilot,{ppid},1,{number},{target[:3]},{target},{mode},{x},{y},{z},{start},{end},{move},{gaze}")
        if trackers and files:
            (directory / "trackers").mkdir(exist_ok=True)
            times = np.round(np.arange(0.0, end + 1.0, 0.25), 5)  # 4 Hz keeps the fixture readable
            lines = [MOVE_HEADER]
            for t in times:
                grabbing = grab is not None and grab[0] <= t <= grab[1]
                lines.append(f"{t},0,1.6,0,{0.1 * t},{1.0 + 0.01 * t},{-0.2 * t},0,{grabbing},False")
            (directory / "trackers" / f"VR_move_T{number:03d}.csv").write_text("\n".join(lines) + "\n")
            lines = [GAZE_HEADER]
            for k, t in enumerate(times):
                point = "-99999,-99999,-99999" if k % 5 == 2 else f"{x + 0.01 * t},{y},{z}"
                lines.append(f"{t},0,0,0,{point},Table,3.1")
            (directory / "trackers" / f"Eye_gaze_T{number:03d}.csv").write_text("\n".join(lines) + "\n")
    (directory / "trial_results.csv").write_text("\n".join(rows) + "\n")
    return directory


def jov_fixture(root):
    write_session(root, "kitchen_cube", 9, "S001", [
        (1, "K01_L04", 1.0, 4.0, (2.5, 3.25), True),
        (2, "K01_L12", 1.0, 4.0, None, True),  # never grabs during the response: skipped
        (3, "K01_L12", 1.0, 4.0, (2.0, 3.0), False),  # tracker files missing: skipped
    ])
    write_session(root, "kitchen_cube", 12, "S002", [(1, "K01_L12", 0.5, 3.0, (1.0, 2.0), True)])
    write_session(root, "kitchen_cube", 5, "S001", [(1, "K01_L04", 1.0, 4.0, (2.0, 3.0), True)], trackers=False)
    write_session(root, "office_cube", 11, "S001", [(1, "O02_L01", 1.0, 4.0, (2.0, 3.0), True)], trackers=False)
    write_session(root, "kitchen_laser", 9, "S003", [(1, "K01_L04", 1.0, 4.0, (2.0, 3.0), True)])


def test_import_jov_maps_trials_to_episodes(tmp_path, capsys):
    jov_fixture(tmp_path)
    out = tmp_path / "jov"
    assert main(["import", "jov", str(tmp_path), str(out)]) == 0
    err = capsys.readouterr().err
    assert "skipped 2 of 4 session(s): no trackers/ folder" in err
    assert "skipped 1 of 4 trial(s): no grab sample in the response" in err
    assert "skipped 1 of 4 trial(s): tracker file missing" in err
    dataset = read_dataset(out)
    assert list(dataset.goal_sets) == ["K01"]  # the office scene has no episode
    goals = dataset.goal_sets["K01"]
    assert goals.ids == ("K01_L04", "K01_L12")
    assert np.array_equal(goals.positions, np.array([TARGETS["K01_L04"], TARGETS["K01_L12"]]))
    first, second = dataset.episodes
    assert first.episode == "K01-cube-9-S001-T001" and first.goal == "K01_L04" and first.subject == "9"
    # from t_response_start (1.0) to the last grab sample (3.25), times relative to the start
    assert np.allclose(first.t, np.arange(1.0, 3.26, 0.25) - 1.0)
    source_t = first.t + 1.0
    assert np.allclose(first.hand, np.column_stack([0.1 * source_t, 1.0 + 0.01 * source_t, -0.2 * source_t]))
    invalid = np.isnan(first.gaze).any(axis=1)
    assert np.array_equal(first.gaze_t, first.t)
    assert invalid.tolist() == [round(t / 0.25) % 5 == 2 for t in source_t]  # -99999 -> NaN
    assert np.allclose(first.gaze[~invalid, 0], TARGETS["K01_L04"][0] + 0.01 * source_t[~invalid])
    # split rule auto: per scene the highest-numbered participant (12, not 9 as text would sort) is test
    assert (first.split, second.split) == ("train", "test") and second.subject == "12"
    assert dataset.extra["mode"] == "cube"


def test_import_jov_split_options_mode_and_calibration(tmp_path):
    jov_fixture(tmp_path)
    dataset, _ = import_jov.build_dataset(tmp_path / "data", test_subjects="none")
    assert {e.split for e in dataset.episodes} == {""}
    dataset, _ = import_jov.build_dataset(tmp_path, test_subjects="9")
    assert [e.split for e in dataset.episodes] == ["test", "train"]
    dataset, _ = import_jov.build_dataset(tmp_path, participants={"12"})
    assert [e.subject for e in dataset.episodes] == ["12"]
    laser, _ = import_jov.build_dataset(tmp_path, mode="laser")
    assert [e.episode for e in laser.episodes] == ["K01-laser-9-S003-T001"]
    A, b = np.diag([2.0, 1.0, 1.0]), np.array([0.0, 0.0, 1.0])
    plain, _ = import_jov.build_dataset(tmp_path)
    calibrated, _ = import_jov.build_dataset(tmp_path, calibration=AffineMap(A, b, 0.0, 0.0, 4))
    for p, c in zip(plain.episodes, calibrated.episodes):
        assert np.allclose(c.hand, p.hand @ A.T + b)
        assert np.array_equal(np.isnan(c.gaze), np.isnan(p.gaze))
        assert np.allclose(c.gaze[~np.isnan(p.gaze)], (p.gaze @ A.T + b)[~np.isnan(p.gaze)])
    assert np.allclose(calibrated.goal_sets["K01"].positions, plain.goal_sets["K01"].positions @ A.T + b)


def test_import_jov_bad_input_is_reported_and_nothing_written(tmp_path, capsys):
    session = write_session(tmp_path, "kitchen_cube", 9, "S001", [(1, "K01_L04", 1.0, 4.0, (2.0, 3.0), True)])
    move = session / "trackers" / "VR_move_T001.csv"
    original = move.read_text().splitlines()
    lines = list(original)
    fields = lines[3].split(",")
    fields[5] = "one"  # right_pos_y
    lines[3] = ",".join(fields)
    move.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["import", "jov", str(tmp_path), str(out)]) == 2
    assert "VR_move_T001.csv: line 4 column right_pos_y: not a number: 'one'" in capsys.readouterr().err
    assert not out.exists()
    lines = list(original)
    lines[3] = lines[3].replace("False,False", "maybe,False")
    move.write_text("\n".join(lines) + "\n")
    assert main(["import", "jov", str(tmp_path), str(out)]) == 2
    assert "VR_move_T001.csv: line 4 column grab: expected True or False" in capsys.readouterr().err
    assert not out.exists()
    # one target at two positions
    write_session(tmp_path, "kitchen_cube", 10, "S001", [(1, "K01_L04", 1.0, 4.0, (2.0, 3.0), True)])
    results = tmp_path / "data" / "kitchen_cube" / "10" / "S001" / "trial_results.csv"
    results.write_text(results.read_text().replace("-1.087051", "-1.2"))
    with pytest.raises(import_jov.JovFormatError, match="K01_L04 at"):
        import_jov.goal_sets_of(import_jov.find_sessions(tmp_path / "data", "cube"))
    assert main(["import", "jov", str(tmp_path / "nowhere"), str(out)]) == 2
    assert "no */*_cube/*/*/trial_results.csv" in capsys.readouterr().err


@pytest.mark.skipif(not (JOV_ROOT / "data" / "kitchen_cube" / "10" / "S002" / "trackers").is_dir(),
                    reason=f"real data absent: {JOV_ROOT} (see shared/data/README.md)")
def test_real_jov_session():
    dataset, report = import_jov.build_dataset(JOV_ROOT, participants={"10"})
    assert len(dataset.episodes) == 50 and report.skipped_trials == {}
    assert report.sessions == 16 and report.sessions_not_selected == 15
    assert report.sessions_without_trackers == []  # participant 10 has its trackers
    goals = dataset.goal_sets["K01"]
    assert len(goals.ids) == 10
    ends = [np.linalg.norm(e.hand[-1] - goals.positions[goals.index(e.goal)]) for e in dataset.episodes]
    assert np.median(ends) < 0.2  # README: right hand at last grab 0.12 m (median) from the target
    near = [np.any(np.linalg.norm(e.gaze[~np.isnan(e.gaze).any(axis=1)] - goals.positions[goals.index(e.goal)],
                                  axis=1) < 0.3) for e in dataset.episodes]
    assert np.mean(near) >= 0.95  # README: gaze comes within 0.3 m of the target in every trial
    assert all(np.all(np.diff(e.t) > 0) and e.t[0] >= 0 for e in dataset.episodes)
