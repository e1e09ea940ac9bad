"""One place for every rerun timeline of intentd: goals, hand, gaze, forecasts, robot, plots.

Timelines: ``sample_time`` (a duration in seconds: the hand/gaze sample time the data belongs to)
and ``tick`` (a sequence: the caller's loop counter). :meth:`Recorder.set_time` sets both; every
log call after it lands at that time (rerun keeps the time per thread, so log from one thread).

Entity paths:

=============================== ==========================================================
``world/goals``                 Points3D, one per goal, coloured by goal; the MAP goal is
                                drawn larger (Mitra's visual feedback: the predicted target
                                grows), labels are the goal ids
``world/hand``                  Points3D, the current hand position
``world/hand/trail``            LineStrips3D, the last ``trail_length`` hand positions (drawn
                                every ``trail_every`` hand samples)
``world/gaze``                  Points3D, the current gaze point (not logged when invalid)
``world/gaze/fixations``        Points3D, fixation centroids so far
``world/forecast/<goal>``       LineStrips3D, each goal's forecast mean, opacity by probability
``world/mixture``               LineStrips3D, the probability-weighted forecast
``world/takeover``              Points3D, the robot's planned takeover point (cleared when none)
``world/robot/<body>``          Transform3D of each arm body in the workspace frame
``world/robot/<body>/<geom>``   the body's geoms (static): Boxes3D, Capsules3D, Cylinders3D,
                                Ellipsoids3D, or Asset3D of the arm package's STL meshes, in the
                                body frame
``world/table``                 Boxes3D (static), the table top of the handover scene
``world/block``                 Transform3D + Boxes3D (static) of the object handed over
``plots/probability/<goal>``    Scalars, P(goal | observations)
``plots/entropy``               Scalars, posterior entropy in nats
``plots/latency_us``            Scalars, the daemon's processing time per sample
``plots/overruns``              Scalars, cumulative count of budget overruns
``events``                      TextLog, robot and daemon events
=============================== ==========================================================

Costs: a rerun log call costs 30-85 us (about 100 us on a busy 2-core machine), so per-tick
logging stays lean: points are batched into one call per entity, the robot's geoms are static
(one Transform3D per body per :meth:`Recorder.log_robot` call: call it at a display rate, not at
every physics tick), the hand trail is redrawn every few samples, and
:meth:`Recorder.log_probability_columns` writes a whole posterior history with ``send_columns``.
``flush`` runs every ``flush_interval`` seconds of wall time so a crash loses little.

Sinks: a file (``path``; the default blueprint is embedded), a viewer at a gRPC URL (``connect``)
or a spawned viewer (``spawn``; needs a display). ``rerun.RecordingStream.serve_grpc`` is not
offered here because it binds every network interface.
"""
from __future__ import annotations

import time
import uuid
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import rerun as rr

from intentd.sim_bridge.blueprint import SAMPLE_TIMELINE, TICK_TIMELINE, default_blueprint

if TYPE_CHECKING:  # pragma: no cover
    from intentd.sim_bridge.robot import Robot

NAMED_COLOURS = {
    "yellow": (235, 200, 30),
    "black": (70, 70, 70),  # dark grey: pure black vanishes on the viewer's background
    "red": (220, 40, 40),
    "green": (40, 170, 70),
    "blue": (40, 90, 220),
    "orange": (240, 140, 30),
    "purple": (140, 70, 190),
    "white": (235, 235, 235),
}
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
GOAL_RADIUS = 0.025
MAP_GOAL_RADIUS = 0.05


def goal_colours(ids: Sequence[str]) -> np.ndarray:
    """(G, 3) uint8 colours: the goal's own colour when its id names one, else a palette."""
    return np.array(
        [NAMED_COLOURS.get(g.lower(), PALETTE[i % len(PALETTE)]) for i, g in enumerate(ids)], dtype=np.uint8
    )


def part(name: str) -> str:
    """A goal id or body name as one entity-path part (escaped)."""
    return rr.escape_entity_path_part(str(name))


def _xyzw(wxyz: np.ndarray) -> rr.Quaternion:
    w, x, y, z = (float(v) for v in wxyz)
    return rr.Quaternion(xyzw=[x, y, z, w])


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by the unit quaternion (w, x, y, z): v + 2 w (u x v) + 2 u x (u x v)."""
    w, u = float(wxyz[0]), np.asarray(wxyz[1:], dtype=float)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def geom_archetype(geom) -> rr.AsComponents | None:
    """The rerun primitive for one MuJoCo geom (``robot.GeomInfo``) in its body frame."""
    colour = np.clip(np.round(np.asarray(geom.rgba) * 255), 0, 255).astype(np.uint8)
    quat = [_xyzw(geom.quat)]
    size = np.asarray(geom.size, dtype=float)
    pos = np.asarray(geom.pos, dtype=float)
    if geom.type == "box":
        return rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=quat, colors=[colour], fill_mode="solid")
    if geom.type in ("sphere", "ellipsoid"):
        half = np.full(3, size[0]) if geom.type == "sphere" else size
        return rr.Ellipsoids3D(half_sizes=[half], centers=[pos], quaternions=quat, colors=[colour], fill_mode="solid")
    if geom.type == "capsule":
        # MuJoCo: centred, half-length size[1] along local z; rerun: from 0 to `length` along z.
        start = pos + _rotate(geom.quat, np.array([0.0, 0.0, -size[1]]))
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[start], quaternions=quat,
                             colors=[colour], fill_mode="solid")
    if geom.type == "cylinder":
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[pos], quaternions=quat,
                              colors=[colour], fill_mode="solid")
    if geom.type == "mesh" and geom.mesh_file:
        # The package's STL in the body frame (MuJoCo recentres its copy; the file is drawn as authored).
        return rr.Asset3D(path=geom.mesh_file, albedo_factor=[0.85, 0.85, 0.88, 1.0])
    return None


class Recorder:
    """A rerun recording of intentd's world and plots (entity paths in the module docstring)."""

    def __init__(
        self,
        app_id: str = "intentd",
        *,
        recording_id: str | uuid.UUID | None = None,
        path: str | Path | None = None,
        connect: str | None = None,
        spawn: bool = False,
        blueprint=None,
        trail_length: int = 90,
        trail_every: int = 3,
        flush_interval: float = 1.0,
    ) -> None:
        if path is None and connect is None and not spawn:
            raise ValueError("a Recorder needs a sink: path, connect (a gRPC URL) or spawn")
        self.recording_id = str(recording_id or uuid.uuid4())
        self.rec = rr.RecordingStream(app_id, recording_id=self.recording_id)
        self.rec.set_log_time_enabled(False)
        self.blueprint = default_blueprint() if blueprint is None else blueprint
        self.path = None if path is None else Path(path)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        # Sinks are set before anything is logged, so nothing is buffered and lost.
        if self.path is not None and connect is not None:
            self.rec.set_sinks(rr.FileSink(str(self.path)), rr.GrpcSink(connect), default_blueprint=self.blueprint)
        elif self.path is not None:
            self.rec.save(self.path, default_blueprint=self.blueprint)
        elif connect is not None:
            self.rec.connect_grpc(connect, default_blueprint=self.blueprint)
        if spawn:  # a local viewer; blocks for seconds and fails without a display
            self.rec.spawn(default_blueprint=self.blueprint)
        self._trail: deque = deque(maxlen=max(2, int(trail_length)))
        self._trail_every = max(1, int(trail_every))
        self._hand_count = 0
        self._fixations: list[np.ndarray] = []
        self._robot_static_done = False
        self._overruns = 0
        self._goal_ids: tuple[str, ...] = ()
        self._goal_positions = np.zeros((0, 3))
        self._map_goal: str | None = None
        self._forecast_styled: set[str] = set()
        self._flush_interval = float(flush_interval)
        self._last_flush = time.monotonic()
        self._closed = False
        # A time from the start: data logged with no time set would become static in rerun.
        self.set_time(0.0, 0)

    # ------------------------------------------------------------------ time and housekeeping
    def set_time(self, t: float, tick: int | None = None) -> None:
        """Set ``sample_time`` (seconds) and, when given, ``tick`` for the following log calls."""
        self.t = float(t)
        self.rec.set_time(SAMPLE_TIMELINE, duration=self.t)
        if tick is not None:
            self.tick = int(tick)
            self.rec.set_time(TICK_TIMELINE, sequence=self.tick)
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval:
            self.rec.flush(timeout_sec=1.0)
            self._last_flush = now

    def flush(self) -> None:
        self.rec.flush(timeout_sec=5.0)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush and finalise the sinks (the file is complete afterwards)."""
        if not self._closed:
            self._closed = True
            self.rec.flush(timeout_sec=5.0)
            self.rec.disconnect()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ world
    def log_goals(self, ids: Sequence[str], positions: np.ndarray, probabilities: np.ndarray | None = None,
                  map_goal: str | None = None) -> None:
        """Goals as coloured points; the MAP goal (given, or the arg max of ``probabilities``) enlarged."""
        ids = tuple(ids)
        positions = np.asarray(positions, dtype=float)
        if positions.shape != (len(ids), 3):
            raise ValueError(f"{len(ids)} goal ids but positions of shape {positions.shape}")
        if map_goal is None and probabilities is not None:
            map_goal = ids[int(np.argmax(probabilities))]
        radii = np.full(len(ids), GOAL_RADIUS, dtype=np.float32)
        if map_goal is not None and map_goal in ids:
            radii[ids.index(map_goal)] = MAP_GOAL_RADIUS
        if ids != self._goal_ids or not np.array_equal(positions, self._goal_positions):
            self._goal_ids, self._goal_positions = ids, positions
            self.rec.log("world/goals", rr.Points3D(positions, radii=radii, colors=goal_colours(ids), labels=list(ids)))
        elif map_goal != self._map_goal:
            # Same goals, new MAP goal: a partial update of the radii (the rest is latest-at).
            self.rec.log("world/goals", rr.Points3D.from_fields(radii=radii))
        self._map_goal = map_goal

    def log_hand(self, p: Sequence[float]) -> None:
        """The hand point, and its trail every ``trail_every`` samples (a long strip is costly)."""
        p = np.asarray(p, dtype=float)
        self._trail.append(p)
        self._hand_count += 1
        self.rec.log("world/hand", rr.Points3D([p], radii=[0.02], colors=[(250, 190, 150)]))
        if len(self._trail) >= 2 and self._hand_count % self._trail_every == 0:
            self.rec.log("world/hand/trail", rr.LineStrips3D([np.array(self._trail)], radii=[0.004],
                                                             colors=[(250, 190, 150)]))

    def reset_trail(self) -> None:
        """Start a new hand trail (at a reach onset)."""
        self._trail.clear()
        self._hand_count = 0
        self.rec.log("world/hand/trail", rr.Clear(recursive=False))

    def log_gaze(self, p: Sequence[float] | None, valid: bool = True) -> None:
        """The gaze point; an invalid sample clears it."""
        if not valid or p is None or not np.all(np.isfinite(p)):
            self.rec.log("world/gaze", rr.Clear(recursive=False))
            return
        self.rec.log("world/gaze", rr.Points3D([np.asarray(p, float)], radii=[0.012], colors=[(80, 200, 255)]))

    def log_fixation(self, p: Sequence[float]) -> None:
        """Add a fixation centroid (all fixations so far are drawn)."""
        self._fixations.append(np.asarray(p, dtype=float))
        self.rec.log("world/gaze/fixations", rr.Points3D(np.array(self._fixations), radii=[0.018],
                                                         colors=[(40, 120, 255)]))

    def log_forecast(self, ids: Sequence[str], means: np.ndarray, probabilities: np.ndarray,
                     mixture: np.ndarray | None = None) -> None:
        """Each goal's forecast path, its opacity growing with the goal's probability."""
        means = np.asarray(means, dtype=float)
        probabilities = np.asarray(probabilities, dtype=float)
        colours = goal_colours(ids)
        alpha = np.round(40 + 215 * np.clip(probabilities, 0, 1)).astype(np.uint8)
        # Packed 0xRRGGBBAA colours convert fastest; line widths are static, logged once per entity.
        packed = (colours[:, 0].astype(np.uint32) << 24) | (colours[:, 1].astype(np.uint32) << 16) \
            | (colours[:, 2].astype(np.uint32) << 8) | alpha.astype(np.uint32)
        for g, goal in enumerate(ids):
            path = f"world/forecast/{part(goal)}"
            if path not in self._forecast_styled:
                self.rec.log(path, rr.LineStrips3D.from_fields(radii=[0.003]), static=True)
                self._forecast_styled.add(path)
            self.rec.log(path, rr.LineStrips3D.from_fields(strips=means[g:g + 1], colors=packed[g:g + 1]))
        if mixture is not None:
            if "world/mixture" not in self._forecast_styled:
                self.rec.log("world/mixture", rr.LineStrips3D.from_fields(radii=[0.005], colors=[0xFFFFFFC8]),
                             static=True)
                self._forecast_styled.add("world/mixture")
            self.rec.log("world/mixture", rr.LineStrips3D.from_fields(strips=np.asarray(mixture, float)[None]))

    def log_takeover(self, point: Sequence[float] | None) -> None:
        if point is None:
            self.rec.log("world/takeover", rr.Clear(recursive=False))
            return
        self.rec.log("world/takeover", rr.Points3D([np.asarray(point, float)], radii=[0.03],
                                                   colors=[(255, 0, 255)], labels=["takeover"]))

    def log_robot(self, robot: "Robot") -> None:
        """Per-body transforms each call; the geoms themselves once, as static data."""
        names, positions, quats = robot.body_poses()
        if not self._robot_static_done:
            for geom in robot.geoms():
                archetype = geom_archetype(geom)
                if archetype is not None:
                    self.rec.log(f"world/robot/{part(geom.body)}/{part(geom.name)}", archetype, static=True)
            table = robot.table_box()
            if table is not None:
                centre, half = table
                self.rec.log("world/table", rr.Boxes3D(half_sizes=[half], centers=[centre], colors=[(140, 115, 90, 110)],
                                                       fill_mode="solid"), static=True)
            if robot.has_scene:
                h = robot.block_half_size
                self.rec.log("world/block", rr.Boxes3D(half_sizes=[[h, h, h]], colors=[(230, 205, 25)],
                                                       fill_mode="solid"), static=True)
            self._robot_static_done = True
        for name, p, q in zip(names, positions, quats):
            self.rec.log(f"world/robot/{part(name)}", rr.Transform3D(translation=p, quaternion=_xyzw(q)))
        if robot.has_scene:
            block_p, block_q = robot.block_pose()
            self.rec.log("world/block", rr.Transform3D(translation=block_p, quaternion=_xyzw(block_q)))

    # ------------------------------------------------------------------ plots
    def log_probabilities(self, ids: Sequence[str], probabilities: np.ndarray) -> None:
        probabilities = np.asarray(probabilities, dtype=float)
        for goal, p in zip(ids, probabilities):
            self.rec.log(f"plots/probability/{part(goal)}", rr.Scalars(float(p)))

    def log_prediction(
        self,
        ids: Sequence[str],
        probabilities: np.ndarray,
        *,
        map_goal: str | None = None,
        entropy: float | None = None,
        means: np.ndarray | None = None,
        mixture: np.ndarray | None = None,
        proc_us: float | None = None,
        overrun: bool | None = None,
        goal_positions: np.ndarray | None = None,
    ) -> None:
        """Everything one prediction shows: goals (MAP enlarged), forecasts and the scalar plots."""
        ids = tuple(ids)
        probabilities = np.asarray(probabilities, dtype=float)
        if probabilities.shape != (len(ids),):
            raise ValueError(f"{len(ids)} goal ids but probabilities of shape {probabilities.shape}")
        if goal_positions is not None:
            self.log_goals(ids, goal_positions, probabilities, map_goal)
        elif self._goal_ids == ids:
            self.log_goals(ids, self._goal_positions, probabilities, map_goal)
        self.log_probabilities(ids, probabilities)
        if entropy is None:
            nz = probabilities[probabilities > 0]
            entropy = float(-np.sum(nz * np.log(nz)))
        self.rec.log("plots/entropy", rr.Scalars(float(entropy)))
        if means is not None:
            self.log_forecast(ids, means, probabilities, mixture)
        if proc_us is not None:
            self.rec.log("plots/latency_us", rr.Scalars(float(proc_us)))
        if overrun is not None:
            self._overruns += int(bool(overrun))
            self.rec.log("plots/overruns", rr.Scalars(float(self._overruns)))

    def log_prediction_message(self, message, goal_positions: np.ndarray | None = None) -> None:
        """Log an ``intentd.protocol.messages.Prediction`` (at its own sample time ``t``)."""
        self.set_time(message.t, self.tick)
        fc = message.forecast
        self.log_prediction(
            message.ids, message.prob, map_goal=message.map, entropy=message.entropy,
            means=None if fc is None else fc.mean, mixture=None if fc is None else fc.mixture,
            proc_us=message.proc_us, overrun=message.overrun, goal_positions=goal_positions,
        )

    def log_probability_columns(self, times: np.ndarray, ids: Sequence[str], probabilities: np.ndarray) -> None:
        """A whole posterior history in one ``send_columns`` call per goal (``probabilities`` (T, G))."""
        times = np.asarray(times, dtype=float)
        probabilities = np.asarray(probabilities, dtype=float)
        if probabilities.shape != (len(times), len(ids)):
            raise ValueError(f"probabilities of shape {probabilities.shape} for {len(times)} times and {len(ids)} goals")
        index = [rr.TimeColumn(SAMPLE_TIMELINE, duration=times)]
        for g, goal in enumerate(ids):
            self.rec.send_columns(f"plots/probability/{part(goal)}", indexes=index,
                                  columns=rr.Scalars.columns(scalars=probabilities[:, g]))

    def log_event(self, text: str, level: str = "INFO") -> None:
        self.rec.log("events", rr.TextLog(text, level=level))
