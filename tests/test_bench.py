"""The Zenoh benchmarks run end to end on a few samples: every server answers every sample and the
tables and JSON reports hold what the README quotes. (Their figures are not asserted: a benchmark
prints numbers, a test checks that the machinery producing them works.)"""
from __future__ import annotations

import json
import platform

from intentd.tools.cli import main


def test_bench_e2e_measures_the_relays_and_the_daemon_both_ways(tmp_path, capsys):
    report = tmp_path / "e2e.json"
    assert main(["bench", "e2e", "--samples", "40", "--rounds", "2", "--json", str(report)]) == 0
    out = json.loads(report.read_text())
    for server in ("relay_us", "queued_relay_us", "daemon_us", "daemon_queue_us"):
        assert out[server]["n"] == 80 and out[server]["lost"] == 0, (server, out[server])
    assert out["daemon_exit"] == [0, 0]
    # the ratios are per round, against the relay's round, and their median
    rounds = out["rounds_us"]
    for q in ("p50", "p99"):
        want = [d[q] / r[q] for d, r in zip(rounds["daemon"], rounds["relay"])]
        assert out["ratio"][f"{q}_rounds"] == want and out["ratio"][q] == sum(want) / 2
    assert all(len(r) == 2 and all(x["n"] == 40 for x in r) for r in rounds.values())
    printed = capsys.readouterr().out
    assert "queued relay" in printed and "daemon/relay" in printed and "daemon queue/relay" in printed


def test_bench_load_sweeps_the_relays_and_the_daemon(tmp_path, capsys):
    report = tmp_path / "load.json"
    assert main(["bench", "load", "--goals", "4", "--seconds", "0.25", "--max-subjects", "2",
                 "--json", str(report)]) == 0
    out = json.loads(report.read_text())
    servers = {row["server"] for row in out["levels"]}
    # after the daemon, the relay answering as many bytes as the daemon's median answer
    sized = out["against_sized_relay"]["daemon G=4"]["relay"]
    assert servers == {"relay", "queued relay", "daemon G=4", sized} and sized.endswith(" kB")
    daemon_bytes = [r["answer_bytes_p50"] for r in out["levels"] if r["server"] == "daemon G=4"]
    for row in out["levels"]:
        if row["server"] == sized:  # it answered with as many bytes, the sample's seq readable
            assert min(daemon_bytes) <= row["answer_bytes"] <= max(daemon_bytes)
            assert abs(row["answer_bytes_p50"] - row["answer_bytes"]) < 100
        elif row["server"].endswith("relay"):
            assert row["answer_bytes_p50"] < 200  # the sample's own bytes
    for row in out["levels"]:
        assert row["samples"] == int(0.25 * 120) * row["subjects"]
        assert row["latency_us"]["n"] + row["lost"] == row["samples"]
        if row["server"].startswith("daemon"):
            assert row["drops"] is not None and row["overruns"] is not None
    assert set(out["max_sustained"]) == servers
    assert "most subjects at 120 Hz" in capsys.readouterr().out


def test_bench_load_daemons_k_shards_behind_a_router_against_k_relays(tmp_path, capsys):
    report = tmp_path / "scale.json"
    # K = 2 only (two shards, two members, two relays), to keep the suite short
    assert main(["bench", "load", "--daemons", "2", "--goals", "4", "--seconds", "0.25", "--max-subjects", "2",
                 "--generators", "2", "--group", "--json", str(report)]) == 0
    out = json.loads(report.read_text())
    assert {(row["kind"], row["shards"], row["goals"]) for row in out["levels"]} == \
        {(kind, 2, None if kind == "relay" else 4) for kind in ("relay", "daemon", "group")}
    for row in out["levels"]:
        assert row["samples"] == int(0.25 * 120) * row["subjects"]  # the generators sent every sample
        assert row["latency_us"]["n"] + row["lost"] == row["samples"]
        assert row["server_cpu_us_per_sample"] is not None and row["generator_cpu_us_per_sample"] is not None
    assert set(out["max_sustained_1pct"]) == {"2"} and out["cores"]
    assert set(out["max_sustained_1pct"]["2"]["daemons"]) == {"4"}
    assert "daemons/relays" in capsys.readouterr().out


def test_bench_arm_reports_each_arm_and_solver(tmp_path, capsys):
    report = tmp_path / "arm.json"
    assert main(["bench", "arm", "--arms", "light", "--episodes", "1", "--json", str(report)]) == 0
    rows = json.loads(report.read_text())["rows"]
    assert [(r["arm"], r["ik"]) for r in rows] == [("light", "dls"), ("light", "pink")]
    for r in rows:
        assert 0.0 <= r["success_rate"] <= 1.0 and r["ik_us"]["p50"] > 0 and r["tracking_mm"]["p99"] >= 0
    assert "light   pink" in capsys.readouterr().out


def test_bench_grid_checks_its_numbers_and_reports_forecast_and_training():
    from intentd.tools.bench_grid import format_table, run_bench

    res = run_bench(size=(10, 10), goals=3, horizon=16, repeats=1, samples=60, scaling=(5,), train_episodes=24,
                    train_options={"steps_trajectory": 2, "steps_goal": 2, "hidden": (8,), "progress": False},
                    sweep_processes=(1, 2))
    assert res["value_iteration"]["max_abs_difference"] < 1e-9 and res["update"]["max_abs_difference"] < 1e-9
    assert res["update_by_goals"][0]["goals"] == 5 and res["update_by_goals"][0]["max_abs_difference"] < 1e-9
    assert res["forecast"]["cold_ms"] > 0 and res["training"]["episodes"] == 24
    assert res["training"]["steps"] == {"trajectory": 2, "goal": 2}
    # the default training, its sweep timed one candidate at a time and two at a time: the same
    # choice either way, and the table says how many processes each row used
    one, two = res["training_sweep"]
    assert (one["processes"], two["processes"]) == (1, 2) and one["candidates"] >= 2
    assert one["worker_processes"] == 0 and two["worker_processes"] >= 1  # the second row did run in parallel
    assert one["same_choice"] and two["same_choice"] and one["chosen"] == two["chosen"]
    table = format_table(res)
    assert "forecast" in table and "MEDIRL training, 24" in table
    speed = res["update_with_speed"]  # the default speed estimate timed beside the two before it
    assert min(speed["share_us"], speed["chord_us"], speed["window_us"]) > 0 and "a share of the reach" in table
    assert "1 process:" in table and "2 processes:" in table
    # what a training spends after the reward's, by part, the forecast spread among them
    assert res["training"]["spread_fit_seconds"] > 0 and res["training"]["cross_fit_seconds"] > 0
    assert table.count("the forecast spread") == 3  # the training and both sweep rows
    # the training timed again with the C heap at its defaults, in its own process: the same
    # reward to the last bit, since keeping freed memory changes no arithmetic
    defaults = res["training_heap_defaults"]
    assert res["training"]["heap_kept"] == (platform.libc_ver()[0] == "glibc")  # the kept row did keep it
    assert defaults["same_parameters"] and defaults["max_abs_parameter_difference"] == 0.0
    assert defaults["seconds"] > 0 and defaults["ratio"] > 0 and "C heap at its defaults" in table


def test_bench_update_checks_against_the_seed_recursion_and_times_the_served_settings(tmp_path):
    report = tmp_path / "update.json"
    assert main(["bench", "update", "--reaches", "2", "--goals", "4", "--json", str(report)]) == 0
    rows = json.loads(report.read_text())["rows"]
    assert {r["mode"] for r in rows} == {"known", "hypotheses", "stationary"}
    for r in rows:
        assert r["max_abs_diff"] < 1e-9 and r["served_update_p50_us"] > 0
        # the shipped model's evidence: its temperature and tail, and the kinematic cues it pools,
        # timed beside the same settings without them
        assert set(r["served_evidence"]) == {"temperature", "tail", "cues"} and r["served_cues"]
        assert r["served_no_cues_update_p50_us"] > 0
        # and without the spread hedge (the shipped model's held-out person chose none)
        assert r["served_hedge"] == 0.0 and r["served_no_hedge_update_p50_us"] > 0
        # and without the arrival, which the shipped model serves
        assert r["served_arrival"] and r["served_no_arrival_update_p50_us"] > 0
        # each forecast path timed side by side (a stationary horizon has the closed loop alone)
        assert r["forecast_closed_loop_p50_us"] > 0
        assert ("forecast_minimum_jerk_p50_us" in r) == (r["mode"] != "stationary")


def test_bench_pool_times_the_pool_beside_its_base(tmp_path, capsys):
    from intentd.daemon.model.loader import load_model
    from intentd.daemon.model.pooled import PooledGoalModel
    from intentd.protocol.modelfile import write_model_file
    from intentd.tools.bench_zenoh import write_random_model
    from tests.test_pooled_serving import SHAPE

    model = tmp_path / "pooled.json"
    base = load_model(write_random_model(tmp_path / "base.json", dt=1 / 30))
    write_model_file(model, PooledGoalModel(base, SHAPE).to_dict())
    report = tmp_path / "pool.json"
    assert main(["bench", "pool", "--model", str(model), "--goals", "3,5", "--reaches", "2", "--json", str(report)]) == 0
    rows = json.loads(report.read_text())["rows"]
    assert [r["G"] for r in rows] == [3, 5]
    for r in rows:
        assert r["samples"] == 2 * (int(0.9 * 120) - 1) and r["pooled_p50_us"] > 0 and r["base_p50_us"] > 0
        # the stream kept fewer pairs than it started with, and its arrays are counted
        assert 0 < r["pairs_at_end_median"] < r["pairs_start"] and r["stream_bytes_max"] > 0
    assert "pairs end" in capsys.readouterr().out
    # a model that is not a pool is refused with its kind named
    import pytest

    with pytest.raises(SystemExit, match="inverse-lqr model, not a pooled one"):
        main(["bench", "pool", "--model", str(tmp_path / "base.json")])
