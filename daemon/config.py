"""The daemon's configuration: TOML with documented defaults, validated key by key.

The documented default file is ``intentd.toml`` next to this module (``intentd run
--print-default-config`` prints it); every key is optional and every default lives there and in
the dataclasses below, which must agree (a test checks it). Loading is strict: an unknown key, a
wrong type or an out-of-range value raises :class:`ConfigError` naming the dotted key, so a typo
never silently falls back to a default. ``tomllib`` only parses data, nothing in a configuration
file is executed.

The Zenoh session comes from the ``[zenoh]`` keys (peer on loopback, multicast scouting off by
default) or, when ``[zenoh] config_file`` or the ``ZENOH_CONFIG`` environment variable names one, a
Zenoh JSON5 file used as is.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from intentd.protocol import keys

__all__ = [
    "ConfigError",
    "DaemonSettings",
    "ZenohSettings",
    "InputSettings",
    "ReachSettings",
    "PosteriorSettings",
    "Ros2Settings",
    "GoalSetConfig",
    "Config",
    "default_config_text",
    "load_config",
    "parse_config",
    "apply_overrides",
    "zenoh_config_json5",
    "listen_endpoints",
]

RECEIVE_MODES = ("direct", "queue")
MODES = ("peer", "client")
# where a peer listens when [zenoh] listen is empty; a client listens nowhere unless told to: it
# reaches everyone through its router, and a fixed port would collide with the router's or a
# second daemon's on the same host
PEER_DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
LOG_LEVELS = ("debug", "info", "warning", "error")


class ConfigError(ValueError):
    """An invalid configuration; ``key`` is the dotted key at fault (``""`` for the whole file)."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}" if key else message)


def _positive(v) -> bool:
    return v > 0


def _non_negative(v) -> bool:
    return v >= 0


@dataclass(frozen=True)
class DaemonSettings:
    id: str = "intentd"
    prefix: str = "intentd"
    model: str = ""
    default_goal_set: str = "table"
    budget_ms: float = 2.0
    forecast_reserve_ms: float = 0.5
    publish_every_tick: bool = False
    tick_hz: float = 30.0
    receive: str = "queue"
    status_period_s: float = 1.0
    queue_capacity: int = 8192
    max_subjects: int = 256
    latency_window: int = 4096
    log_level: str = "info"
    # the subjects this daemon serves: one key-expression chunk ("*", "cell-a-$*", a name)
    subjects: str = "*"
    # the group this daemon shares its subjects with ("" = none): see intentd.daemon.sharding
    group: str = ""


@dataclass(frozen=True)
class ZenohSettings:
    mode: str = "peer"
    # empty: the mode's own default (PEER_DEFAULT_LISTEN for a peer, nothing for a client)
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    shared_memory: bool = False
    config_file: str = ""


@dataclass(frozen=True)
class InputSettings:
    max_abs_coordinate: float = 100.0
    clock_jump_s: float = 1.0
    stale_hand_s: float = 0.5
    stale_gaze_s: float = 0.5
    forget_subject_s: float = 30.0
    calibration: str = ""
    min_confidence: float = 0.5


@dataclass(frozen=True)
class ReachSettings:
    onset_speed: float = 0.15
    end_speed: float = 0.05
    onset_hold_s: float = 0.05
    end_hold_s: float = 0.2
    speed_window_s: float = 0.05
    max_reach_s: float = 10.0


@dataclass(frozen=True)
class PosteriorSettings:
    intent_switch_hazard: float = 0.0
    use_gaze: bool = True
    gaze_average_frames: int = 4
    # head position (workspace metres) used as the eye origin of gaze samples without one, so that
    # fixations are found on gaze directions, robust to vergence depth noise; empty = none
    gaze_viewpoint: tuple[float, ...] = ()
    forecast: bool = True
    forecast_steps: int = 30
    forecast_covariance: bool = False
    # the forecast arrays' wire dtype: "f8", or "f4" for half the bytes (at 100 goals a forecast
    # is 77 kB as f8, 39 kB as f4; f4 keeps 7 significant digits, a tenth of a micrometre at 1 m)
    forecast_dtype: str = "f8"


@dataclass(frozen=True)
class AdaptationConfig:
    """Online adaptation of each subject's time scale (``daemon.model.adaptation``)."""

    enabled: bool = True
    prior_reaches: float = 1.0
    max_factor: float = 3.0
    stop_radius_m: float = 0.15
    label_window_s: float = 5.0
    # directory keeping each subject's state across restarts ("" = in memory only)
    state_dir: str = ""


@dataclass(frozen=True)
class Ros2Settings:
    enabled: bool = False
    domain_id: int = 0
    namespace: str = "/intentd"
    node: str = "intentd"
    frame_id: str = "workspace"


@dataclass(frozen=True)
class GoalSetConfig:
    name: str
    ids: tuple[str, ...]
    positions: np.ndarray  # (G, 3) metres, read-only


# value checks beyond the type: dotted key -> (predicate, what it must be)
_CHECKS: dict[str, tuple[Any, str]] = {
    "daemon.budget_ms": (_positive, "a positive number of milliseconds"),
    "daemon.forecast_reserve_ms": (_non_negative, ">= 0"),
    "daemon.status_period_s": (_positive, "a positive number of seconds"),
    "daemon.queue_capacity": (_positive, "a positive integer"),
    "daemon.tick_hz": (lambda v: 10.0 <= v <= 1000.0, "a rate in 10..1000 Hz"),
    "daemon.receive": (lambda v: v in RECEIVE_MODES, "'direct' or 'queue'"),
    "daemon.max_subjects": (lambda v: 1 <= v <= 10_000, "an integer in 1..10000"),
    "daemon.latency_window": (_positive, "a positive integer"),
    "posterior.gaze_average_frames": (lambda v: 1 <= v <= 64, "an integer in 1..64"),
    "daemon.log_level": (lambda v: v in LOG_LEVELS, f"one of {', '.join(LOG_LEVELS)}"),
    "daemon.id": (lambda v: _is_chunk(v), "one key chunk: no * $ ? # /, whitespace or leading @"),
    "daemon.prefix": (lambda v: _is_prefix(v), "key chunks separated by /, none with * $ ? #, whitespace or leading @"),
    "daemon.subjects": (lambda v: keys.subjects_chunk_problem(v) is None,
                        "one key-expression chunk: '*', a subject name, or a name with $* wildcards ('cell-a-$*')"),
    "daemon.group": (lambda v: v == "" or _is_chunk(v), "empty, or one key chunk: no * $ ? # /, whitespace or leading @"),
    "zenoh.mode": (lambda v: v in MODES, "'peer' or 'client'"),
    "input.max_abs_coordinate": (_positive, "a positive number of metres"),
    "input.clock_jump_s": (_positive, "a positive number of seconds"),
    "input.stale_hand_s": (_positive, "a positive number of seconds"),
    "input.stale_gaze_s": (_positive, "a positive number of seconds"),
    "input.forget_subject_s": (_positive, "a positive number of seconds"),
    "input.min_confidence": (lambda v: 0.0 <= v <= 1.0, "a confidence in [0, 1]"),
    "reach.onset_speed": (_positive, "a positive speed in m/s"),
    "reach.end_speed": (_positive, "a positive speed in m/s"),
    "reach.onset_hold_s": (_non_negative, ">= 0 seconds"),
    "reach.end_hold_s": (_non_negative, ">= 0 seconds"),
    "reach.speed_window_s": (_positive, "a positive number of seconds"),
    "reach.max_reach_s": (lambda v: 0 < v <= 60, "a number of seconds in (0, 60]"),
    "posterior.intent_switch_hazard": (lambda v: 0.0 <= v < 1.0, "a probability in [0, 1)"),
    "posterior.forecast_steps": (lambda v: 1 <= v <= 1000, "an integer in 1..1000 (model steps)"),
    "posterior.forecast_dtype": (lambda v: v in ("f8", "f4"), "'f8' or 'f4'"),
    "posterior.gaze_viewpoint": (lambda v: len(v) in (0, 3), "empty, or [x, y, z] in metres"),
    "adaptation.prior_reaches": (_positive, "a positive number of pseudo-reaches"),
    "adaptation.max_factor": (lambda v: 1.0 < v <= 10.0, "a factor in (1, 10]"),
    "adaptation.stop_radius_m": (_positive, "a positive distance in metres"),
    "adaptation.label_window_s": (lambda v: 0.0 <= v <= 3600.0, "a number of seconds in 0..3600"),
    "ros2.domain_id": (lambda v: 0 <= v <= 232, "a ROS_DOMAIN_ID in 0..232"),
    "ros2.namespace": (lambda v: _is_ros_namespace(v), "a ROS 2 namespace such as /intentd (tokens of letters, digits, _)"),
    "ros2.node": (lambda v: _is_ros_namespace("/" + v) and "/" not in v, "a ROS 2 node name (letters, digits, _)"),
    "ros2.frame_id": (lambda v: 0 < len(v) <= 256, "a non-empty frame name"),
}

_SECTIONS = {
    "daemon": DaemonSettings,
    "zenoh": ZenohSettings,
    "input": InputSettings,
    "reach": ReachSettings,
    "posterior": PosteriorSettings,
    "adaptation": AdaptationConfig,
    "ros2": Ros2Settings,
}


def _is_ros_namespace(v: str) -> bool:
    from intentd.protocol.ros2_msgs import topic_name_problem

    return topic_name_problem(v) is None


def _is_chunk(v: str) -> bool:
    return keys.is_valid_name(v)


def _is_prefix(v: str) -> bool:
    try:
        keys.validate_prefix(v)
    except keys.InvalidName:
        return False
    return True


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``source`` is the file it came from (None: defaults)."""

    daemon: DaemonSettings = field(default_factory=DaemonSettings)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    input: InputSettings = field(default_factory=InputSettings)
    reach: ReachSettings = field(default_factory=ReachSettings)
    posterior: PosteriorSettings = field(default_factory=PosteriorSettings)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    ros2: Ros2Settings = field(default_factory=Ros2Settings)
    goal_sets: Mapping[str, GoalSetConfig] = field(default_factory=dict)
    source: str | None = None

    @property
    def budget_s(self) -> float:
        return self.daemon.budget_ms / 1e3

    def to_dict(self) -> dict:
        """Plain data (JSON-able), for logs and the status."""
        out: dict[str, Any] = {}
        for name in _SECTIONS:
            section = getattr(self, name)
            out[name] = {f.name: (list(v) if isinstance(v := getattr(section, f.name), tuple) else v)
                         for f in fields(section)}
        out["goal_sets"] = {n: {"ids": list(g.ids), "positions": g.positions.tolist()}
                            for n, g in self.goal_sets.items()}
        return out


def default_config_text() -> str:
    """The documented default configuration file, as shipped."""
    return resources.files("intentd.daemon").joinpath("intentd.toml").read_text(encoding="utf-8")


def _convert(key: str, value: Any, annotation: str) -> Any:
    """Type-check one TOML value against the dataclass annotation (given as a string)."""
    if annotation == "bool":
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be true or false, got {value!r}")
        return value
    if annotation == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"must be an integer, got {value!r}")
        return value
    if annotation == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {value!r}")
        return value
    if annotation == "str":
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {value!r}")
        return value
    if annotation == "tuple[str, ...]":
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise ConfigError(key, f"must be a list of non-empty strings, got {value!r}")
        return tuple(value)
    if annotation == "tuple[float, ...]":
        if not isinstance(value, list) or not all(
                not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in value):
            raise ConfigError(key, f"must be a list of finite numbers, got {value!r}")
        return tuple(float(v) for v in value)
    raise AssertionError(f"no converter for {annotation}")  # a programming error, not bad input


def _section(name: str, cls, table: Any):
    if not isinstance(table, dict):
        raise ConfigError(name, "must be a table")
    known = {f.name: f for f in fields(cls)}
    values = {}
    for key, value in table.items():
        dotted = f"{name}.{key}"
        if key not in known:
            raise ConfigError(dotted, f"unknown key (known: {', '.join(known)})")
        values[key] = _convert(dotted, value, str(known[key].type))
        check = _CHECKS.get(dotted)
        if check and not check[0](values[key]):
            raise ConfigError(dotted, f"must be {check[1]}, got {values[key]!r}")
    return cls(**values)


def parse_goal_set(name: str, table: Any, key: str | None = None) -> GoalSetConfig:
    """One ``[goal_sets.NAME]`` table: ``ids`` (unique strings) and ``positions`` (G x 3, finite)."""
    key = key or f"goal_sets.{name}"
    if not _is_chunk(name):
        raise ConfigError(key, "goal set name must be one key chunk (no * $ ? # /, whitespace or leading @)")
    if not isinstance(table, dict):
        raise ConfigError(key, "must be a table with ids and positions")
    unknown = set(table) - {"ids", "positions"}
    if unknown:
        raise ConfigError(f"{key}.{sorted(unknown)[0]}", "unknown key (known: ids, positions)")
    ids = table.get("ids")
    if not isinstance(ids, list) or not ids or not all(isinstance(i, str) and i for i in ids):
        raise ConfigError(f"{key}.ids", "must be a non-empty list of non-empty strings")
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{key}.ids", "ids must be unique")
    positions = table.get("positions")
    ok = (isinstance(positions, list) and len(positions) == len(ids)
          and all(isinstance(p, list) and len(p) == 3
                  and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in p) for p in positions))
    if not ok:
        raise ConfigError(f"{key}.positions", f"must be {len(ids)} [x, y, z] number triples, one per id")
    array = np.asarray(positions, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{key}.positions", "must be finite")
    array.setflags(write=False)
    return GoalSetConfig(name=name, ids=tuple(ids), positions=array)


def parse_config(data: Mapping[str, Any], source: str | None = None) -> Config:
    """A :class:`Config` from parsed TOML; raises :class:`ConfigError` naming the key at fault."""
    if not isinstance(data, Mapping):
        raise ConfigError("", "configuration must be a table")
    sections = {}
    for name, value in data.items():
        if name == "goal_sets":
            continue
        if name not in _SECTIONS:
            raise ConfigError(name, f"unknown section (known: {', '.join([*_SECTIONS, 'goal_sets'])})")
        sections[name] = _section(name, _SECTIONS[name], value)
    goal_tables = data.get("goal_sets", {})
    if not isinstance(goal_tables, dict):
        raise ConfigError("goal_sets", "must be a table of [goal_sets.NAME] tables")
    goal_sets = {name: parse_goal_set(name, table) for name, table in goal_tables.items()}
    cfg = Config(**sections, goal_sets=goal_sets, source=source)
    _check_whole(cfg)
    return cfg


def _check_whole(cfg: Config) -> None:
    """Constraints between keys."""
    if cfg.reach.end_speed > cfg.reach.onset_speed:
        raise ConfigError("reach.end_speed", "must not exceed reach.onset_speed (hysteresis)")
    if cfg.daemon.forecast_reserve_ms >= cfg.daemon.budget_ms:
        raise ConfigError("daemon.forecast_reserve_ms", "must be below daemon.budget_ms")
    if cfg.daemon.default_goal_set and cfg.daemon.default_goal_set not in cfg.goal_sets:
        raise ConfigError("daemon.default_goal_set",
                          f"names no [goal_sets.NAME] table (have: {', '.join(cfg.goal_sets) or 'none'})")
    if cfg.zenoh.mode == "client" and not cfg.zenoh.connect and not cfg.zenoh.config_file:
        raise ConfigError("zenoh.connect", "client mode needs at least one router endpoint")
    if cfg.input.calibration:
        load_calibration(cfg)  # a bad file is a configuration error, caught before it is served
    check_zenoh_config_file(cfg.zenoh)


def check_zenoh_config_file(settings: "ZenohSettings", environ: Mapping[str, str] | None = None) -> None:
    """A named Zenoh configuration file (``config_file`` or ``ZENOH_CONFIG``) must exist and parse.

    Raises ConfigError naming the key or variable and the file, with the parser's own reason minus
    its source location (which names no file of the user's).
    """
    path = zenoh_config_file(settings, environ)
    if not path:
        return
    where = "zenoh.config_file" if settings.config_file else "ZENOH_CONFIG"
    if not os.path.isfile(path):
        raise ConfigError(where, f"Zenoh configuration file {path} does not exist")
    import zenoh  # only when a file is named: the parser is Zenoh's own

    try:
        zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        reason = re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(exc)).strip()
        raise ConfigError(where, f"{path} is not a valid Zenoh JSON5 configuration:\n{reason}") from None


def endpoints_text(settings: "ZenohSettings", environ: Mapping[str, str] | None = None) -> str:
    """``listen [..], connect [..]`` of the session, from the file when one is named (for the log)."""
    path = zenoh_config_file(settings, environ)
    if path:
        import zenoh

        conf = zenoh.Config.from_file(path)
        mode, listen, connect = (json.loads(conf.get_json(k) or "null")
                                 for k in ("mode", "listen/endpoints", "connect/endpoints"))
        origin = f" (from {path})"
    else:
        mode, listen, connect, origin = settings.mode, list(listen_endpoints(settings)), list(settings.connect), ""
    return (f"{mode or 'peer'}, listening on {', '.join(listen or []) or 'nothing'}, "
            f"connecting to {', '.join(connect or []) or 'nothing'}{origin}")


def load_calibration(cfg: Config):
    """The camera-to-workspace map of ``input.calibration`` (``intentd calibrate``), or None."""
    if not cfg.input.calibration:
        return None
    from intentd.protocol.calibration import CalibrationError, read_calibration

    try:
        return read_calibration(cfg.input.calibration)
    except (CalibrationError, OSError) as exc:
        raise ConfigError("input.calibration", str(exc)) from exc


def load_config(path: str | os.PathLike | None = None) -> Config:
    """Read a TOML file (None: the shipped defaults). Errors name the file and the key."""
    if path is None:
        text, source = default_config_text(), None
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError("", f"cannot read configuration {source}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{source or 'default configuration'}: invalid TOML: {exc}") from None
    return parse_config(data, source=source)


def apply_overrides(cfg: Config, overrides: Mapping[str, Any]) -> Config:
    """Replace dotted keys (``{"daemon.budget_ms": 1.5}``), validated like the file's own values."""
    sections = {name: getattr(cfg, name) for name in _SECTIONS}
    for dotted, value in overrides.items():
        if value is None:
            continue
        name, _, key = dotted.partition(".")
        section = sections.get(name)
        if section is None or key not in {f.name for f in fields(section)}:
            raise ConfigError(dotted, "unknown key")
        annotation = str(next(f.type for f in fields(section) if f.name == key))
        converted = _convert(dotted, value, annotation)
        check = _CHECKS.get(dotted)
        if check and not check[0](converted):
            raise ConfigError(dotted, f"must be {check[1]}, got {converted!r}")
        sections[name] = dataclasses.replace(section, **{key: converted})
    out = Config(**sections, goal_sets=cfg.goal_sets, source=cfg.source)
    _check_whole(out)
    return out


def listen_endpoints(settings: ZenohSettings) -> tuple[str, ...]:
    """The endpoints the session listens on: ``listen``, else the mode's default (a peer
    ``PEER_DEFAULT_LISTEN``, a client none)."""
    if settings.listen:
        return settings.listen
    return PEER_DEFAULT_LISTEN if settings.mode == "peer" else ()


def zenoh_config_json5(settings: ZenohSettings) -> str:
    """The Zenoh session configuration of ``[zenoh]`` as JSON5 (JSON is JSON5)."""
    return json.dumps({
        "mode": settings.mode,
        "listen": {"endpoints": list(listen_endpoints(settings))},
        "connect": {"endpoints": list(settings.connect)},
        "scouting": {"multicast": {"enabled": settings.multicast_scouting}},
        "transport": {"shared_memory": {"enabled": settings.shared_memory}},
        # HLC timestamps on every sample: a wildcard put reaching several subscribers is one sample
        "timestamping": {"enabled": {"router": True, "peer": True, "client": True}},
    })


def zenoh_config_file(settings: ZenohSettings, environ: Mapping[str, str] | None = None) -> str | None:
    """The JSON5 file to use instead of ``[zenoh]``: ``config_file``, else ``ZENOH_CONFIG``."""
    env = os.environ if environ is None else environ
    return settings.config_file or env.get("ZENOH_CONFIG") or None
