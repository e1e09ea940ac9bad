"""``intentd demo``: the closed loop of Mitra et al. live, one command, every part its own process.

    intentd demo                                  # 20 held-out synthetic reaches, out/demo.rrd
    intentd demo --data DIR --episodes 10 --json out/demo.json
    intentd demo --offline                        # the offline main job (train, predict, table)
    intentd demo --record session.mcap            # also the whole session as MCAP (intentd record)

What runs (Mitra et al., section 2: "the robot moves to the predicted hand trajectory for
takeover and delivers the block to the predicted target by the user"):

    intentd run         the daemon: hand (and gaze) in, goal posterior and hand-path forecast out
    intentd sim robot   the MuJoCo arm meeting the forecast hand, taking and delivering the block
    intentd sim human   the held-out episodes published as hand and gaze trackers would
    this process        ``intentd view``'s TopicRecorder writing the recording, plus the scoring

All are Zenoh peers on loopback with multicast scouting off and explicit endpoints: this process
listens on a unix socket (``--transport unix``, the default) or a free ``tcp/127.0.0.1`` port, the
daemon listens on its own and connects to this one, the robot connects to both and listens, the
human connects to all three. Zenoh peers do not forward between other peers, so the mesh is
spelt out. Every run has its own key prefix (``intentd-demo/<random>``), so concurrent runs
cannot mix; every episode is sent as one subject (``demo``), the one the robot serves.

Data: by default the shipped model (``daemon/data/handover-inverse-lqr.json``) on freshly
synthesised handover episodes (``intentd synth`` with ``--seed``, a seed other than the model's
training seed 0), their ``test`` split; ``--data DIR`` replays any v1 dataset (real ones too).
The offline tools (``intentd.tools.synth``, and ``intentd.tools.demo_offline`` for ``--offline``,
its siblings in this package) are imported only when used.

Scoring, per replayed episode i (hand samples carry the human's sequence numbers, so every
prediction is tied to the exact sample it answers):

* **accuracy at 50 %**: the MAP goal of the prediction answering the last hand sample at or
  before 50 % of the episode's duration (the newest earlier one if that prediction was dropped;
  none at all counts as wrong), against the true goal (Mitra Fig. 2a);
* **handover**: from the robot's events between this reach's onset and the next one's: success
  = a ``takeover`` event; takeover time = its ``time`` minus the onset (the first hand sample's
  ``t``); correct delivery = the ``deliver`` event's block position ``p`` lies within
  ``HandoverConfig.delivery_radius`` of the true goal and nearer to it than to any other goal;
* **time saved against the waiting baseline**: the bridge runs the predictive behaviour only, so
  the baseline (wait for the hand to rest, then go to it) is simulated in this process on the same
  recorded reach with the same arm model and handover settings
  (:func:`intentd.sim_bridge.handover.run_episode`, ``mode="wait"``); saved = baseline takeover time
  minus the live one, over the episodes where both handed over;
* **the live loop against a simulation**: the predictive behaviour is also simulated in-process,
  fed by the same model (hand only: :func:`intentd.sim_bridge.handover.predictions_from_model`);
  its takeover times should agree with the live ones;
* **daemon latency**: ``latency_us`` of the daemon's status queryable at the end (its recent
  window) and percentiles of the ``proc_us`` of the predictions received.

The arm: ``--robot`` (default the Franka Panda; ``ur5``, or the project's ``light`` arm) standing
at ``--robot-base x,y,z,yaw`` or ``auto`` (default: placed by
:func:`intentd.sim_bridge.arms.place_base` so the goals and every replayed hand sample are in
reach). Before anything starts the replayed goals and hand paths are checked against that
placement, and against the model's frame (the shipped model is in metres on a table top: goals
far outside a 3 m box, or hand paths spanning more than that, are a different unit or frame), and
the run stops with what is out of reach or out of frame instead of scoring 0 %.

Time: the robot runs on the sender's clock advanced by wall time, so handover figures mean what
they say at ``--speed 1`` only (a faster replay makes the hand faster than the arm believes).
Prediction accuracy and latency do not depend on the pace.

Stopping: at the end and on Ctrl-C or SIGTERM every child gets SIGTERM, then SIGKILL after
``STOP_TIMEOUT_S``; sessions and the recording are closed in ``finally``. A child that dies early
ends the run with its stderr tail and exit status 1.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from intentd.protocol import keys
from intentd.protocol import messages as msgs
from intentd.daemon.config import DaemonSettings
from intentd.protocol.dataset import Dataset, Episode, read_dataset, write_dataset
from intentd.sim_bridge.handover import HandoverConfig
from intentd.sim_bridge.human import select_episodes
from intentd.sim_bridge.session import add_robot_arguments, base_from_args, session_config
from intentd.sim_bridge.view import TopicRecorder

SUBJECT = "demo"
DAEMON_ID = "demo"
SYNTH_SUBJECTS = 8
TEST_FRACTION = 0.15  # of a synthesised dataset (intentd.tools.synth._splits)
STOP_TIMEOUT_S = 10.0
READY_TIMEOUT_S = 60.0  # a cold start on a loaded 2-core machine: imports, MuJoCo, the model
STDERR_TAIL_LINES = 25
ACCURACY_FRACTION = 0.5
ROBOT_RATE_HZ = 100.0
SETTLE_S = 1.0  # after the human's last sample and gap: the last events and states arrive
FRAME_BOX_M = 3.0  # a workspace in metres fits in this box around the user; larger is another unit or frame


class DemoError(RuntimeError):
    """The demo cannot go on (a child died, a timeout); the message says which and why."""


# ---------------------------------------------------------------------- children
@dataclass
class Child:
    """One child process; stdout and stderr go to ``log_path`` (read back for the tail)."""

    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    _log: object = None

    @property
    def command(self) -> str:
        """``intentd <command>`` of the child, for messages."""
        words = [w for w in self.argv[3:] if not w.startswith("-")][:2]
        return "intentd " + " ".join(words if words[:1] == ["sim"] else words[:1])

    def start(self, env: dict) -> None:
        self._log = open(self.log_path, "wb")
        # A process session of its own (setsid): a terminal's Ctrl-C reaches this process only,
        # which then stops the children in order (human, robot, daemon).
        self.proc = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     stdin=subprocess.DEVNULL, start_new_session=True)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, lines: int = STDERR_TAIL_LINES) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int | None:
        """SIGTERM, wait up to ``timeout``, then SIGKILL; returns the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout)
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.proc.returncode


def cli(*words: str) -> list[str]:
    """An ``intentd`` command run by this interpreter (the venv's, whatever PATH holds)."""
    return [sys.executable, "-m", "intentd.tools.cli", *words]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoints(transport: str, workdir: Path) -> dict[str, str]:
    """Listen endpoints of this process (``view``), the daemon and the robot."""
    if transport == "unix":
        return {name: f"unixsock-stream/{workdir / (name + '.sock')}" for name in ("view", "daemon", "robot")}
    return {name: f"tcp/127.0.0.1:{free_tcp_port()}" for name in ("view", "daemon", "robot")}


# ---------------------------------------------------------------------- what comes back
@dataclass
class Collected:
    """Decoded messages of the demo's subject, as TopicRecorder hands them over."""

    hand_t: dict[int, float] = field(default_factory=dict)  # hand seq -> t
    starts: list[tuple[int, float]] = field(default_factory=list)  # (seq, t) of reach="start" samples
    predictions: dict[int, msgs.Prediction] = field(default_factory=dict)  # hand seq -> its answer
    published: int = 0  # every prediction received (the daemon also re-publishes at a reach's end)
    events: list[msgs.RobotEvent] = field(default_factory=list)
    states: int = 0
    errors: list = field(default_factory=list)

    def __call__(self, kind: str, subject, message) -> None:
        if kind == "hand" and subject == SUBJECT:
            self.hand_t[message.seq] = message.t
            if message.reach == "start":
                self.starts.append((message.seq, message.t))
        elif kind == "prediction" and subject == SUBJECT:
            self.published += 1
            # The first prediction of a sequence number answers that sample; a later one with the
            # same number is the daemon's idle prediction when the reach ends.
            self.predictions.setdefault(message.seq, message)
        elif kind == "robot/event" and subject == SUBJECT:
            self.events.append(message)
        elif kind == "robot/state" and subject == SUBJECT:
            self.states += 1
        elif kind == "error":
            self.errors.append(message)


# ---------------------------------------------------------------------- scoring
def percentiles(values, qs=(50, 99)) -> dict[str, float] | None:
    """``{"p50": ..., "p99": ..., "max": ...}`` of ``values`` (None when there are none)."""
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return None
    out = {f"p{q}": float(np.percentile(v, q)) for q in qs}
    out["max"] = float(v.max())
    return out


def sample_at_fraction(t: np.ndarray, fraction: float) -> int:
    """Index of the last sample at or before ``fraction`` of the episode's duration."""
    elapsed = t - t[0]
    return int(np.nonzero(elapsed <= fraction * (t[-1] - t[0]) + 1e-9)[0][-1])


def landed_goal(p, goal_ids, goal_positions: np.ndarray, radius: float) -> str | None:
    """The goal a block at ``p`` lies at: the nearest one, if within ``radius`` (else None)."""
    d = np.linalg.norm(np.asarray(goal_positions, dtype=float) - np.asarray(p, dtype=float), axis=1)
    k = int(np.argmin(d))
    return goal_ids[k] if d[k] <= radius else None


def score_episodes(episodes: list[Episode], dataset: Dataset, got: Collected, config: HandoverConfig,
                   simulated: list[dict] | None = None) -> list[dict]:
    """Per-episode results (module docstring): accuracy at 50 %, handover from the robot's events."""
    results = []
    seq0 = 0
    onsets = [got.hand_t.get(s) for s in np.cumsum([0] + [len(e.t) for e in episodes])[:-1]]
    for i, e in enumerate(episodes):
        goals = dataset.goals_of(e)
        k = sample_at_fraction(e.t, ACCURACY_FRACTION)
        answered = [s for s in range(seq0, seq0 + k + 1) if s in got.predictions]
        at_half = got.predictions[answered[-1]] if answered else None
        onset = onsets[i]
        row = {
            "episode": e.episode, "goal": e.goal, "samples": int(len(e.t)),
            "predictions": sum(1 for s in range(seq0, seq0 + len(e.t)) if s in got.predictions),
            "map_at_50": None if at_half is None else at_half.map,
            "exact_sample_at_50": bool(answered and answered[-1] == seq0 + k),
            "correct_at_50": bool(at_half is not None and at_half.map == e.goal),
            "takeover_s": None, "delivered": None, "correct_delivery": False, "missed": False,
            "baseline_takeover_s": None,
        }
        if onset is not None:
            following = [t for t in onsets[i + 1:] if t is not None]
            end = following[0] if following else math.inf
            mine = [ev for ev in got.events if onset <= ev.t < end]
            takeover = next((ev for ev in mine if ev.event == "takeover"), None)
            deliver = next((ev for ev in mine if ev.event == "deliver"), None)
            row["missed"] = any(ev.event == "miss" for ev in mine)
            if takeover is not None:
                row["takeover_s"] = float(takeover.time - onset)
            if deliver is not None:
                row["delivered"] = landed_goal(deliver.p, goals.ids, goals.positions, config.delivery_radius)
                row["correct_delivery"] = row["delivered"] == e.goal
        if simulated is not None:
            row.update(simulated[i])
        results.append(row)
        seq0 += len(e.t)
    return results


def summarise(rows: list[dict], got: Collected, status: msgs.Status | None, with_baseline: bool = True) -> dict:
    """The run's figures from the per-episode rows, the predictions received and the daemon's status.

    Rates are over every replayed episode (an episode without a takeover counts as a failure);
    medians over the episodes that have the value; time saved over those where both handed over.
    """
    n = len(rows)
    takeovers = [r["takeover_s"] for r in rows if r["takeover_s"] is not None]
    saved = [r["baseline_takeover_s"] - r["takeover_s"] for r in rows
             if r["takeover_s"] is not None and r["baseline_takeover_s"] is not None]
    base = [r["baseline_takeover_s"] for r in rows if r["baseline_takeover_s"] is not None]
    rate = lambda xs: float(np.mean(xs)) if n else float("nan")  # noqa: E731
    median = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    proc = [p.proc_us for p in got.predictions.values()]
    summary = {
        "episodes": n,
        "accuracy_at_50": rate([r["correct_at_50"] for r in rows]),
        "predictions": len(got.predictions),
        "predictions_published": got.published,
        "hand_samples_seen": len(got.hand_t),
        "handover": {
            "success_rate": rate([r["takeover_s"] is not None for r in rows]),
            "median_takeover_s": median(takeovers),
            "correct_delivery_rate": rate([r["correct_delivery"] for r in rows]),
            "misses": sum(r["missed"] for r in rows),
            "robot_states": got.states,
            "robot_events": len(got.events),
        },
        "baseline": None if not with_baseline else {
            "how": "waiting baseline simulated in-process on the same reaches (the bridge runs the predictive robot)",
            "success_rate": rate([r["baseline_takeover_s"] is not None for r in rows]),
            "median_takeover_s": median(base),
            "compared": len(saved),
            "median_time_saved_s": median(saved),
            "mean_time_saved_s": float(np.mean(saved)) if saved else None,
        },
        "simulated_predictive": None if not any("simulated_takeover_s" in r for r in rows) else {
            "how": "the predictive robot simulated in-process with the same model, hand only: a check on the live loop",
            "success_rate": rate([r.get("simulated_takeover_s") is not None for r in rows]),
            "median_takeover_s": median([r["simulated_takeover_s"] for r in rows
                                         if r.get("simulated_takeover_s") is not None]),
        },
        "takeover_rules": takeover_rules(rows),
        "latency_us": {
            "status": None if status is None else {k: float(v) for k, v in status.latency_us.items()},
            "proc_us": percentiles(proc),
        },
        "overruns": sum(p.overrun for p in got.predictions.values()),
        "forecasts": sum(p.forecast is not None for p in got.predictions.values()),
        "daemon_errors": len(got.errors),
    }
    if status is not None:
        summary["daemon"] = {k: getattr(status, k) for k in
                             ("samples", "predictions", "malformed", "overruns", "drops", "gaps", "out_of_order")}
    return summary


def takeover_rules(rows: list[dict]) -> dict | None:
    """The mean-path rule against the spread rule on the same simulated reaches: median takeover
    time (s from onset, over the reaches handed over), missed handovers (no takeover) and wrong
    deliveries (handed over, not delivered to the true goal). None unless both were simulated."""
    if not any("spread_takeover_s" in r for r in rows):
        return None
    out = {"how": "both rules simulated in-process on the same reaches with the same model, hand only"}
    for rule, prefix in (("mean", "simulated"), ("spread", "spread")):
        times = [r[f"{prefix}_takeover_s"] for r in rows if r.get(f"{prefix}_takeover_s") is not None]
        out[rule] = {
            "median_takeover_s": float(np.median(times)) if times else None,
            "missed": sum(r.get(f"{prefix}_takeover_s") is None for r in rows),
            "wrong_deliveries": sum(r.get(f"{prefix}_takeover_s") is not None
                                    and not r.get(f"{prefix}_correct_delivery") for r in rows),
            "episodes": len(rows),
        }
    return out


def simulated_takeovers(episodes: list[Episode], dataset: Dataset, config: HandoverConfig, control_rate: float,
                        model=None, robot_name: str = "light", base=None, spread=None) -> list[dict]:
    """Takeover times (s from onset, None without one) of simulated runs on each recorded reach.

    ``baseline_takeover_s``: the waiting baseline. ``simulated_takeover_s`` (when ``model`` is
    given): the predictive behaviour fed by ``model`` in-process, hand only
    (:func:`intentd.sim_bridge.handover.predictions_from_model`), a check on the live loop; with
    ``simulated_correct_delivery``. With ``spread`` (the calibration of the forecast covariance)
    also ``spread_takeover_s`` and ``spread_correct_delivery``: the same reach under the spread
    takeover rule (``HandoverConfig.rule = "spread"``), everything else equal.
    Same arm, same handover settings, simulated time.
    """
    from dataclasses import replace

    from intentd.sim_bridge.handover import predictions_from_model, run_episode
    from intentd.sim_bridge.robot import Robot

    robot = Robot.load(robot=robot_name, base=base, control_dt=1.0 / control_rate)
    out = []
    for e in episodes:
        goals = dataset.goals_of(e)
        row = {"baseline_takeover_s": run_episode(robot, e.t, e.hand, goals.ids, goals.positions, e.goal,
                                                  mode="wait", config=config).handover_time}
        if model is not None:
            source = predictions_from_model(model, goals.ids, goals.positions)
            run = run_episode(robot, e.t, e.hand, goals.ids, goals.positions, e.goal, mode="predict",
                              predictions=source, config=config)
            row["simulated_takeover_s"], row["simulated_correct_delivery"] = run.handover_time, run.correct_delivery
        if model is not None and spread is not None:
            source = predictions_from_model(model, goals.ids, goals.positions, spread=spread)
            run = run_episode(robot, e.t, e.hand, goals.ids, goals.positions, e.goal, mode="predict",
                              predictions=source, config=replace(config, rule="spread"))
            row["spread_takeover_s"], row["spread_correct_delivery"] = run.handover_time, run.correct_delivery
        out.append(row)
    return out


def spread_calibration(model, dataset: Dataset, replayed: list[Episode]):
    """The spread rule's calibration of ``model``'s forecast covariance: (spread function,
    description), or (None, None) without one. An inverse-LQR model's is fitted here
    (:func:`intentd.tools.forecast_eval.fit_model_spread`) on the dataset's ``valid`` episodes
    (``train`` when there are none) that are not replayed, since the shipped model's was fitted
    by likelihood; a grid or MEDIRL model's is the one its model file carries, as the daemon
    serves it (none when the file has none)."""
    from intentd.tools import forecast_eval

    if getattr(model, "kind", "") != "inverse-lqr":
        from intentd.daemon.model.served import served_model

        if getattr(model, "spread", None) is None:
            return None, None
        how = model.training.get("forecast_spread", {}).get("how", "")
        return served_model(model).forecast_spread, {"source": "the model file", "how": how, **model.spread.to_dict()}

    ids = {e.episode for e in replayed}
    for split in ("valid", "train"):
        pool = [e for e in dataset.split(split) if e.episode not in ids]
        if pool:
            calibration = forecast_eval.fit_model_spread(model, dataset, pool)
            return calibration.for_posterior, {"split": split, "episodes": len(pool), **calibration.to_dict()}
    return None, None


def format_summary(s: dict) -> str:
    def num(v, fmt="{:.3f}", unit=""):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v) + unit

    h, b, lat = s["handover"], s["baseline"], s["latency_us"]
    lines = [
        f"episodes replayed             {s['episodes']}",
        f"accuracy at 50% of the reach  {num(100 * s['accuracy_at_50'], '{:.1f}', ' %')}"
        f"  ({s['predictions']} predictions, {s['forecasts']} with a forecast)",
        f"handover success rate         {num(100 * h['success_rate'], '{:.1f}', ' %')}  ({h['misses']} missed; "
        f"live takeover rule: {s.get('takeover_rule', 'mean')})",
        f"median takeover time          {num(h['median_takeover_s'], unit=' s')}  (reach onset to handover)",
        f"correct-delivery rate         {num(100 * h['correct_delivery_rate'], '{:.1f}', ' %')}",
    ]
    if b is not None:
        lines += [
            f"waiting baseline              success {num(100 * b['success_rate'], '{:.1f}', ' %')}, "
            f"median takeover {num(b['median_takeover_s'], unit=' s')} (simulated on the same reaches)",
            f"time saved against it         median {num(b['median_time_saved_s'], unit=' s')}, "
            f"mean {num(b['mean_time_saved_s'], unit=' s')} over {b['compared']} episodes",
        ]
    sim = s.get("simulated_predictive")
    if sim is not None:
        lines.append(f"predictive robot, simulated   success {num(100 * sim['success_rate'], '{:.1f}', ' %')}, "
                     f"median takeover {num(sim['median_takeover_s'], unit=' s')} (same model in-process, hand only)")
    rules = s.get("takeover_rules")
    if rules is not None:
        m, sp = rules["mean"], rules["spread"]
        conf = rules.get("confidence")
        lines += [
            f"takeover rule (simulated)     {'mean path, P(MAP) >= ' + format(rules.get('threshold', 0.8), 'g'):26s}"
            f"spread, capture >= {conf if conf is None else format(conf, 'g')}",
            f"  median takeover             {num(m['median_takeover_s'], unit=' s'):26s}{num(sp['median_takeover_s'], unit=' s')}",
            f"  missed handovers            {m['missed']:<26d}{sp['missed']}",
            f"  wrong deliveries            {m['wrong_deliveries']:<26d}{sp['wrong_deliveries']}",
        ]
    pr = lat["proc_us"]
    budget = s.get("budget_ms")
    over = f"{s['overruns']} of {s['predictions']} predictions over the {num(budget, '{:g}', ' ms')} budget"
    if pr is None:
        lines.append(f"daemon latency                n/a; {over}")
    else:
        lines.append(f"daemon latency                p50 {pr['p50']:.0f} us, p99 {pr['p99']:.0f} us, max {pr['max']:.0f} us "
                     f"per prediction; {over}")
        if budget is not None and pr["p99"] > 1e3 * budget:
            lines.append(f"                              (p99 over budget: {os.cpu_count()} cores shared by the daemon, "
                         "robot, human and this recorder; `intentd bench e2e` measures the daemon alone)")
    return "\n".join(lines)


# ---------------------------------------------------------------------- the run
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--offline", action="store_true",
                        help="run the offline main job instead (synthesise, train, predict, accuracy table)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="a v1 dataset to replay (default: freshly synthesised handover episodes)")
    parser.add_argument("--split", default="test",
                        help="split to replay: train, valid, test or all (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=20,
                        help="episodes to replay (default: %(default)s; 0: the whole split)")
    parser.add_argument("--seed", type=int, default=7,
                        help="seed of the synthesised episodes (default: %(default)s; the shipped model saw seed 0)")
    parser.add_argument("--model", default=None, metavar="PATH",
                        help="model file for the daemon (default: the shipped one)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="replay speed factor (default: %(default)s; the handover figures assume 1)")
    parser.add_argument("--gap", type=float, default=2.5,
                        help="seconds between episodes, for the robot to deliver and go home (default: %(default)s)")
    parser.add_argument("--no-gaze", action="store_true", help="replay hand samples only")
    parser.add_argument("--skip-checks", action="store_true",
                        help="replay data that does not look like the workspace frame (metres, +z up) anyway")
    add_robot_arguments(parser, base="auto")
    parser.add_argument("--no-baseline", action="store_true", help="skip the simulated waiting baseline")
    parser.add_argument("--takeover-rule", choices=("mean", "spread"), default="mean",
                        help="the live robot's takeover rule: the MAP goal's mean path (default), or the spread "
                             "of the daemon's forecast (the daemon then serves its covariances, calibrated "
                             "when the model carries a spread calibration)")
    parser.add_argument("--budget-ms", type=float, default=None,
                        help="the daemon's per-sample budget (default: its configuration's)")
    parser.add_argument("--transport", choices=("unix", "tcp"), default="unix",
                        help="loopback endpoints: unix sockets or free tcp/127.0.0.1 ports (default: %(default)s)")
    parser.add_argument("--rrd", default="out/demo.rrd", metavar="PATH", help="recording file (default: %(default)s)")
    viewer = parser.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true",
                        help="also show the run in a spawned rerun viewer (needs a display)")
    viewer.add_argument("--connect", default=None, metavar="URL",
                        help="also stream to a rerun viewer at this gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy")
    parser.add_argument("--json", default=None, metavar="PATH", help="write the summary and per-episode rows as JSON")
    parser.add_argument("--record", default=None, metavar="FILE.mcap",
                        help="also record every key of the run into this MCAP file, as `intentd record` does")


def _offline(args: argparse.Namespace) -> int:
    from intentd.tools import demo_offline

    parser = argparse.ArgumentParser()
    demo_offline.add_arguments(parser)
    return int(demo_offline.run(parser.parse_args([])) or 0)


def _progress(text: str) -> None:
    print(f"intentd demo: {text}", file=sys.stderr, flush=True)


def _episodes_for(args: argparse.Namespace, workdir: Path) -> tuple[Path, Dataset, list[Episode], str]:
    """The dataset directory to replay, the dataset, the selected episodes and a description."""
    if args.data is not None:
        path = Path(args.data)
        dataset = read_dataset(path)
        return path, dataset, select_episodes(dataset, args.split, args.episodes), f"{path} ({args.split} split)"
    from intentd.tools.synth import synthesise

    wanted = args.episodes if args.episodes > 0 else 20
    count = max(20, int(math.ceil(wanted / TEST_FRACTION)) + 1)
    dataset = synthesise("handover", count, SYNTH_SUBJECTS, args.seed)
    while len(select_episodes(dataset, args.split, wanted)) < wanted:  # rounding of the split sizes
        count += 10
        dataset = synthesise("handover", count, SYNTH_SUBJECTS, args.seed)
    path = workdir / "handover"
    write_dataset(dataset, path)
    episodes = select_episodes(dataset, args.split, args.episodes)
    return path, dataset, episodes, f"the {args.split} split of {count} synthesised handover episodes (seed {args.seed})"


class DemoSetupError(ValueError):
    """The replay cannot make sense (out of reach, out of frame); the message says what and why."""


def check_placement(args: argparse.Namespace, dataset: Dataset, episodes: list[Episode], frame: bool = True):
    """The robot's base for the run, after checking the data's frame and its reachability.

    Raises DemoSetupError naming the unit/frame problem, the goals or the share of hand samples
    out of reach, and what to do.
    """
    from intentd.sim_bridge.arms import PlacementError, build_arm, place_base, reach_of, shoulder_offset

    goals = {g: p for e in episodes for g, p in zip(dataset.goals_of(e).ids, dataset.goals_of(e).positions)}
    goal_points = np.array(list(goals.values()), dtype=float)
    hand = np.concatenate([e.hand for e in episodes])
    hand = hand[np.all(np.isfinite(hand), axis=1)]
    span = np.ptp(np.concatenate([goal_points, hand]), axis=0)
    far = np.abs(goal_points).max()
    if frame and far > FRAME_BOX_M or np.any(span > FRAME_BOX_M):
        raise DemoSetupError(
            f"the data is not in the workspace frame in metres: goals lie up to {far:.3g} from the origin and the "
            f"hand paths span {span[0]:.3g} x {span[1]:.3g} x {span[2]:.3g}; the model and the robot work in metres "
            f"on a table top within {FRAME_BOX_M:g} m (import the data with its unit and a calibration, e.g. "
            "`intentd import ... --calibration`)")
    spread = np.ptp(goal_points, axis=0)
    flat = int(np.argmin(spread))
    if frame and len(goal_points) >= 3 and flat != 2 and spread[flat] < 0.06 and spread[2] > 4 * max(spread[flat], 0.01):
        axis = "xyz"[flat]
        raise DemoSetupError(
            f"the data is not in the workspace frame: its {len(goal_points)} goals all lie at {axis} = "
            f"{goal_points[:, flat].mean():.3f} m (spread {100 * spread[flat]:.1f} cm) while their heights z span "
            f"{spread[2]:.2f} m, so the table plane is {axis} = const and +z is not up (a camera's frame?). The "
            "models and the robot use the workspace frame: +z up, the table top at z = 0, the user at the origin. "
            "Import the data with a calibration that maps it (`intentd calibrate`, then the importer's "
            "--calibration), or pass --skip-checks to replay it as it is")
    try:
        base = base_from_args(args)
        if base == "auto":
            base = place_base(np.concatenate([goal_points, hand]), args.robot)
    except (ValueError, PlacementError, FileNotFoundError) as error:
        raise DemoSetupError(str(error)) from None
    _, _, desc = build_arm(args.robot)
    base = base or desc.default_base
    shoulder = shoulder_offset(args.robot)[:3]
    at_goals = reach_of(goal_points, base, desc, shoulder)
    if not at_goals.all_inside:
        out = [f"{g} by {d:.2f} m" for g, d, ok in zip(goals, at_goals.beyond_m, at_goals.inside) if not ok]
        raise DemoSetupError(f"the {args.robot} at base {base.text()} cannot reach goals {', '.join(out)} "
                             "(try --robot-base auto, or place it with --robot-base x,y,z,yaw)")
    at_hand = reach_of(hand, base, desc, shoulder)
    share = 1.0 - float(np.mean(at_hand.inside))
    if share > 0.0:
        raise DemoSetupError(f"the {args.robot} at base {base.text()} cannot reach {100 * share:.0f} % of the hand "
                             f"samples (the farthest by {at_hand.beyond_m.max():.2f} m): the handover would fail "
                             "there (try --robot-base auto)")
    return base


def _query_status(session: zenoh.Session, prefix: str, timeout: float = 2.0) -> msgs.Status | None:
    for reply in session.get(keys.status_key(prefix, DAEMON_ID), timeout=timeout):
        if reply.ok is not None:
            status = msgs.decode_status(reply.ok.payload.to_bytes())
            if isinstance(status, msgs.Status):
                return status
    return None


def child_commands(args: argparse.Namespace, prefix: str, ends: dict[str, str], data_dir: Path, count: int,
                   config: HandoverConfig, base=None) -> dict[str, list[str]]:
    """The daemon's, robot's and human's command lines: the full loopback mesh, one prefix."""
    rule = args.takeover_rule
    daemon = cli("run", "--prefix", prefix, "--daemon-id", DAEMON_ID, "--listen", ends["daemon"],
                 "--connect", ends["view"], *(["--forecast-covariance"] if rule == "spread" else []))
    if args.model:
        daemon += ["--model", args.model]
    if args.budget_ms is not None:
        daemon += ["--budget-ms", str(args.budget_ms)]
    robot = cli("sim", "robot", "--prefix", prefix, "--subject", SUBJECT, "--listen", ends["robot"],
                "--connect", ends["view"], "--connect", ends["daemon"], "--rate", str(ROBOT_RATE_HZ),
                "--threshold", str(config.threshold), "--margin", str(config.margin),
                "--capture-radius", str(config.capture_radius), "--robot", getattr(args, "robot", "panda"),
                "--rule", rule, "--confidence", str(config.confidence),
                *([] if base is None else [f"--robot-base={base.text()}"]))  # "=": a negative x is not an option
    human = cli("sim", "human", "--data", str(data_dir), "--episodes", args.split, "--limit", str(count),
                "--speed", str(args.speed), "--gap", str(args.gap), "--subject", SUBJECT, "--prefix", prefix,
                "--wait-subscribers", "20", *(["--no-gaze"] if args.no_gaze else []),
                "--connect", ends["view"], "--connect", ends["daemon"], "--connect", ends["robot"])
    return {"daemon": daemon, "robot": robot, "human": human}


def _episode_line(i: int, r: dict) -> str:
    took = f"takeover after {r['takeover_s']:.2f} s" if r["takeover_s"] is not None else "no takeover"
    base = "" if r["baseline_takeover_s"] is None else f" (baseline {r['baseline_takeover_s']:.2f} s)"
    return (f"episode {i} {r['episode']}: goal {r['goal']}, MAP at 50% {r['map_at_50']}, {took}, "
            f"delivered to {r['delivered']}{base}")


def run(args: argparse.Namespace) -> int:
    if args.offline:
        return _offline(args)
    if args.speed <= 0 or args.gap < 0 or args.episodes < 0:
        print("intentd demo: --speed must be positive, --gap and --episodes non-negative", file=sys.stderr)
        return 2
    wall0 = time.perf_counter()
    stop = {"signal": None}

    def on_signal(signum, _frame):  # the loop below notices and stops everything in order
        stop["signal"] = signum

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    # short: unix socket paths are limited to 107 bytes
    workdir = Path(tempfile.mkdtemp(prefix="intentd-demo-", dir="/tmp" if os.path.isdir("/tmp") else None))
    children: list[Child] = []
    session = recorder = mcap_recorder = None
    try:
        try:
            data_dir, dataset, episodes, source = _episodes_for(args, workdir)
        except (ValueError, OSError) as error:  # DatasetError is a ValueError
            print(f"intentd demo: {error}", file=sys.stderr)
            return 2
        if not episodes:
            print(f"intentd demo: no episodes in split {args.split!r}", file=sys.stderr)
            return 2
        _progress(f"replaying {len(episodes)} episodes: {source}")
        try:
            base = check_placement(args, dataset, episodes, frame=not args.skip_checks)
        except DemoSetupError as error:
            print(f"intentd demo: {error}", file=sys.stderr)
            return 2
        _progress(f"robot: {args.robot} at base {base.text()} (x, y, z m, yaw deg); every goal and hand sample in reach")
        if args.speed != 1.0:
            _progress(f"speed {args.speed:g}: the robot runs in real time, so its handover figures assume speed 1")
        prefix = f"intentd-demo/{uuid.uuid4().hex[:12]}"
        ends = endpoints(args.transport, workdir)
        config = HandoverConfig()

        from intentd.sim_bridge.recorder import Recorder

        viewer_url = args.connect
        if args.spawn:  # a viewer of its own; the recording streams to it and to the file
            import rerun as rr

            rr.spawn(port=9876, connect=False)
            viewer_url = "rerun+http://127.0.0.1:9876/proxy"
        session = zenoh.open(session_config([], [ends["view"]]))
        recorder = Recorder("intentd-demo", path=args.rrd, connect=viewer_url)
        got = Collected()
        if args.record:  # before any child starts, so the recording holds the whole session
            from intentd.tools.mcap_log import SessionWriter
            from intentd.tools.record import SessionRecorder

            mcap_recorder = SessionRecorder(session, SessionWriter(args.record, prefix, recorder="intentd demo")).start()
            _progress(f"recording the session into {args.record}")
        topics = TopicRecorder(session, prefix, recorder, subject=SUBJECT, listeners=[got], log=_progress,
                               robot_name=args.robot, robot_base=base)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        commands = child_commands(args, prefix, ends, data_dir, len(episodes), config, base)
        daemon, robot, human = (Child(name, argv, workdir / f"{name}.log") for name, argv in commands.items())

        def check(*alive: Child) -> None:
            if stop["signal"] is not None:
                raise KeyboardInterrupt
            for child in alive:
                if not child.running():
                    raise DemoError(f"the {child.name} ({child.command}) exited early with status "
                                    f"{child.proc.returncode}; its output ends:\n{child.tail()}")

        def wait_until(condition, timeout: float, what: str, *alive: Child) -> None:
            deadline = time.monotonic() + timeout
            while not condition():
                check(*alive)
                topics.poll()
                if time.monotonic() > deadline:
                    raise DemoError(f"timed out after {timeout:.0f} s waiting for {what}")
                time.sleep(0.05)

        announced = [0]  # episodes whose onset has been reported

        def pump(seconds: float | None, *alive: Child, until=None) -> None:
            """Log what arrives while the children run (``until`` a child exits, or ``seconds``)."""
            end = None if seconds is None else time.monotonic() + seconds
            while (until is None or until.running()) and (end is None or time.monotonic() < end):
                check(*alive)
                if topics.poll() == 0:
                    time.sleep(0.01)
                while len(got.starts) > announced[0]:
                    announced[0] += 1
                    e = episodes[announced[0] - 1] if announced[0] <= len(episodes) else None
                    _progress(f"episode {announced[0]}/{len(episodes)}"
                              + (f" {e.episode} (goal {e.goal})" if e else ""))

        children.append(daemon)
        daemon.start(env)
        _progress(f"started the daemon, pid {daemon.pid} (prefix {prefix})")
        wait_until(lambda: _query_status(session, prefix, 0.5) is not None, READY_TIMEOUT_S,
                   "the daemon's status queryable", daemon)
        children.append(robot)
        robot.start(env)
        _progress(f"started the robot bridge, pid {robot.pid}")
        # Nothing but the robot subscribes to predictions outside this process: a publisher here
        # matches once the robot's subscription has arrived.
        probe = session.declare_publisher(keys.prediction_key(prefix, "probe"))
        wait_until(lambda: "ready" in robot.log_text() and probe.matching_status.matching,
                   READY_TIMEOUT_S, "the robot bridge's subscriptions", daemon, robot)
        probe.undeclare()
        children.append(human)
        human.start(env)
        _progress(f"started the human, pid {human.pid}: replaying {len(episodes)} episodes at speed {args.speed:g}")
        pump(None, daemon, robot, until=human)
        if human.proc.returncode != 0:
            raise DemoError(f"the human ({human.command}) exited with status {human.proc.returncode}; "
                            f"its output ends:\n{human.tail()}")
        pump(SETTLE_S, daemon, robot)
        status = _query_status(session, prefix)
        for child in reversed(children):
            child.stop()
        topics.poll()
        if mcap_recorder is not None:
            mcap_recorder.close()

        simulated = calibration = None
        if not args.no_baseline:
            from intentd.daemon.model.loader import load_model

            _progress("simulating the waiting baseline (and the predictive robot) on the same reaches")
            model = load_model(args.model)
            spread, calibration = spread_calibration(model, dataset, episodes)
            if calibration is not None:
                _progress(f"forecast spread calibrated on {calibration['episodes']} {calibration['split']} episodes"
                          if "episodes" in calibration else f"forecast spread from {calibration['source']}")
            simulated = simulated_takeovers(episodes, dataset, config, ROBOT_RATE_HZ, model,
                                            robot_name=args.robot, base=base, spread=spread)
        rows = score_episodes(episodes, dataset, got, config, simulated)
        for i, row in enumerate(rows, 1):
            _progress(_episode_line(i, row))
        summary = summarise(rows, got, status, with_baseline=simulated is not None)
        summary.update(budget_ms=args.budget_ms if args.budget_ms is not None else DaemonSettings().budget_ms,
                       robot=args.robot, robot_base=base.text(), takeover_rule=args.takeover_rule)
        if summary.get("takeover_rules") is not None:
            summary["takeover_rules"].update(threshold=config.threshold, confidence=config.confidence,
                                             calibration=calibration)
        summary.update(source=source, model=args.model or "shipped default (daemon/data/handover-inverse-lqr.json)",
                       speed=args.speed, rrd=str(args.rrd), prefix=prefix,
                       children={c.name: c.pid for c in children}, wall_s=time.perf_counter() - wall0)
        if topics.problems:
            summary["ignored_input"] = dict(topics.problems)
        print(format_summary(summary))
        print(f"recording: {args.rrd}  (wall time {summary['wall_s']:.0f} s)")
        if mcap_recorder is not None:
            w = mcap_recorder.writer
            print(f"session: {args.record}  ({w.messages} messages on {w.channels} channels; "
                  f"`intentd replay {args.record} --prefix P` republishes its inputs)")
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps({"summary": summary, "per_episode": rows}, indent=2) + "\n")
        return 0
    except KeyboardInterrupt:
        print("intentd demo: interrupted; stopping every process", file=sys.stderr)
        return 130
    except DemoError as error:
        print(f"intentd demo: {error}", file=sys.stderr)
        return 1
    finally:
        for child in reversed(children):
            try:
                child.stop()
            except Exception as error:  # keep stopping the others
                print(f"intentd demo: stopping {child.name}: {error}", file=sys.stderr)
        try:
            if mcap_recorder is not None:
                mcap_recorder.close()
                mcap_recorder.writer.close()
            if recorder is not None:
                recorder.close()
        finally:
            if session is not None:
                session.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            shutil.rmtree(workdir, ignore_errors=True)
