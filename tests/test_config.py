"""Configuration: documented defaults agree with the code, strict validation naming the key."""
from __future__ import annotations

import json
import tomllib
from dataclasses import fields

import numpy as np
import pytest

from intentd.daemon.config import (
    Config,
    ConfigError,
    apply_overrides,
    default_config_text,
    load_config,
    parse_config,
    zenoh_config_file,
    zenoh_config_json5,
)

SECTIONS = ("daemon", "zenoh", "input", "reach", "posterior")


def test_default_file_lists_every_key_with_the_code_defaults():
    data = tomllib.loads(default_config_text())
    code = Config()
    for name in SECTIONS:
        section = getattr(code, name)
        keys = {f.name for f in fields(section)}
        assert set(data[name]) == keys, name  # documented = implemented
        for key in keys:
            value = getattr(section, key)
            value = list(value) if isinstance(value, tuple) else value
            assert data[name][key] == value, f"{name}.{key}"
    cfg = load_config()
    assert cfg.daemon.default_goal_set == "table"
    assert cfg.goal_sets["table"].ids == ("yellow", "black", "red", "green")
    assert cfg.goal_sets["table"].positions.shape == (4, 3)
    assert not cfg.goal_sets["table"].positions.flags.writeable


def test_default_zenoh_session_is_a_loopback_peer_without_multicast():
    z = json.loads(zenoh_config_json5(load_config().zenoh))
    assert z["mode"] == "peer"
    assert z["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert z["scouting"]["multicast"]["enabled"] is False
    import zenoh

    zenoh.Config.from_json5(zenoh_config_json5(load_config().zenoh))  # zenoh accepts it


def test_zenoh_config_file_from_setting_or_environment(tmp_path):
    cfg = load_config()
    assert zenoh_config_file(cfg.zenoh, {}) is None
    assert zenoh_config_file(cfg.zenoh, {"ZENOH_CONFIG": "z.json5"}) == "z.json5"
    mine = tmp_path / "mine.json5"
    mine.write_text('{ mode: "peer" }')  # a named file must exist and parse (checked with the configuration)
    other = apply_overrides(cfg, {"zenoh.config_file": str(mine)})
    assert zenoh_config_file(other.zenoh, {"ZENOH_CONFIG": "z.json5"}) == str(mine)


@pytest.mark.parametrize(
    "text, key",
    [
        ("[daemon]\nbudget_ms = -1", "daemon.budget_ms"),
        ("[daemon]\nbudget_ms = 'fast'", "daemon.budget_ms"),
        ("[daemon]\nbudget_ms = nan", "daemon.budget_ms"),
        ("[daemon]\nbuget_ms = 2", "daemon.buget_ms"),
        ("[daemon]\nqueue_capacity = 1.5", "daemon.queue_capacity"),
        ("[daemon]\npublish_every_tick = 1", "daemon.publish_every_tick"),
        ("[daemon]\nprefix = 'a/*'", "daemon.prefix"),
        ("[daemon]\ndefault_goal_set = 'nope'", "daemon.default_goal_set"),
        ("[zenoh]\nmode = 'router'", "zenoh.mode"),
        ("[zenoh]\nmode = 'client'", "zenoh.connect"),
        ("[zenoh]\nlisten = [1]", "zenoh.listen"),
        ("[reach]\nend_speed = 0.5", "reach.end_speed"),
        ("[posterior]\nintent_switch_hazard = 1.0", "posterior.intent_switch_hazard"),
        ("[robot]\nx = 1", "robot"),
        ("[goal_sets.a]\nids = ['x', 'x']\npositions = [[0,0,0],[1,1,1]]", "goal_sets.a.ids"),
        ("[goal_sets.a]\nids = ['x']\npositions = [[0,0]]", "goal_sets.a.positions"),
        ("[goal_sets.a]\nids = ['x']\npositions = [[0,0,inf]]", "goal_sets.a.positions"),
        ("[goal_sets.a]\nids = ['x']\npositions = [[0,0,0]]\ncolour = 'red'", "goal_sets.a.colour"),
    ],
)
def test_invalid_values_name_their_key(tmp_path, text, key):
    base = "" if "default_goal_set" in text else "[daemon]\ndefault_goal_set = ''\n"
    # keep the text's own [daemon] table single: merge the base key into it
    if text.startswith("[daemon]") and base:
        text = text.replace("[daemon]\n", "[daemon]\ndefault_goal_set = ''\n", 1)
        base = ""
    path = tmp_path / "bad.toml"
    path.write_text(base + text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key
    assert key in str(info.value)


def test_unreadable_or_malformed_files_raise_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[daemon\nid = 1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(bad)


def test_file_values_and_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(
        "[daemon]\nprefix = 'lab/cell1'\nbudget_ms = 3\ndefault_goal_set = 'shelf'\n"
        "[goal_sets.shelf]\nids = ['a', 'b']\npositions = [[0.1, 0.2, 0.3], [1, 2, 3]]\n"
    )
    cfg = load_config(path)
    assert cfg.daemon.prefix == "lab/cell1" and cfg.daemon.budget_ms == 3.0
    assert cfg.source == str(path)
    np.testing.assert_array_equal(cfg.goal_sets["shelf"].positions, [[0.1, 0.2, 0.3], [1, 2, 3]])
    out = apply_overrides(cfg, {"daemon.budget_ms": 1.5, "zenoh.listen": ["unixsock-stream//tmp/x.sock"],
                                "daemon.id": None})
    assert out.daemon.budget_ms == 1.5 and out.zenoh.listen == ("unixsock-stream//tmp/x.sock",)
    assert out.daemon.id == cfg.daemon.id  # None = not given
    with pytest.raises(ConfigError) as info:
        apply_overrides(cfg, {"daemon.budget_ms": 0})
    assert info.value.key == "daemon.budget_ms"
    with pytest.raises(ConfigError):
        apply_overrides(cfg, {"daemon.nope": 1})
    assert json.dumps(out.to_dict())  # plain data


def test_parse_config_rejects_non_table():
    with pytest.raises(ConfigError):
        parse_config({"daemon": 3, "goal_sets": {}})


def test_print_default_config_prints_the_shipped_file(capsys):
    from intentd.tools.cli import main

    assert main(["run", "--print-default-config"]) == 0
    assert capsys.readouterr().out == default_config_text()


def test_check_config_refuses_a_missing_or_bad_zenoh_config_file(tmp_path, monkeypatch, capfd) -> None:
    from intentd.daemon.config import ConfigError, check_zenoh_config_file, endpoints_text
    from intentd.tools.cli import main

    missing = tmp_path / "absent.json5"
    monkeypatch.setenv("ZENOH_CONFIG", str(missing))
    assert main(["run", "--check-config"]) == 2
    assert f"ZENOH_CONFIG: Zenoh configuration file {missing} does not exist" in capfd.readouterr().err
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7447"] }, bogus')
    monkeypatch.delenv("ZENOH_CONFIG")
    settings = load_config().zenoh
    with pytest.raises(ConfigError) as info:
        check_zenoh_config_file(settings, {"ZENOH_CONFIG": str(bad)})
    text = str(info.value)
    assert str(bad) in text and "expected" in text and ".rs:" not in text  # the file, not Rust's source
    good = tmp_path / "good.json5"
    good.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7447"] }, connect: { endpoints: [] } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(good))
    assert main(["run", "--check-config"]) == 0
    described = endpoints_text(settings, {"ZENOH_CONFIG": str(good)})
    assert described == f"peer, listening on tcp/127.0.0.1:7447, connecting to nothing (from {good})"
    monkeypatch.delenv("ZENOH_CONFIG")
    cfg = apply_overrides(load_config(), {"zenoh.listen": ["tcp/127.0.0.1:9"], "zenoh.connect": ["tcp/127.0.0.1:10"]})
    assert endpoints_text(cfg.zenoh, {}) == "peer, listening on tcp/127.0.0.1:9, connecting to tcp/127.0.0.1:10"


def test_forecast_dtype_is_set_by_its_flag_and_refuses_other_dtypes():
    import argparse

    from intentd.daemon.main import add_arguments, build_config
    from intentd.daemon.config import ConfigError, parse_config

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert build_config(parser.parse_args([])).posterior.forecast_dtype == "f8"
    assert build_config(parser.parse_args(["--forecast-dtype", "f4"])).posterior.forecast_dtype == "f4"
    with pytest.raises(ConfigError) as info:
        parse_config({"posterior": {"forecast_dtype": "f2"}})
    assert "posterior.forecast_dtype" in str(info.value)
