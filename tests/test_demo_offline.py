"""The offline main job end to end, small: synthesise, train both objectives, print the table."""
import argparse

from intentd.tools import demo_offline


def test_offline_job_prints_the_accuracy_table(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    demo_offline.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path / "out"), "--episodes", "120", "--subjects", "4", "--seed", "2"])
    assert demo_offline.run(args) == 0
    out = capsys.readouterr().out
    rows = {line[:28].strip(): [float(v) for v in line[28:].split()] for line in out.splitlines()
            if line[:28].strip() in ("nearest goal", "trajectory likelihood", "goal likelihood",
                                     "shipped default model")}
    assert set(rows) == {"nearest goal", "trajectory likelihood", "goal likelihood", "shipped default model"}
    assert all(len(v) == 5 and all(0 <= x <= 100 for x in v) for v in rows.values())
    assert rows["nearest goal"][-1] == 100.0  # at the end of a reach the hand is at its goal
    assert rows["goal likelihood"][-1] >= 80.0
    assert (tmp_path / "out" / "model-both.json").exists() and (tmp_path / "out" / "handover" / "hand.csv").exists()
