"""The run as Foxglove sees it: decoded protocol messages made into Foxglove's own messages.

Pure: messages and the world in, Foxglove message objects (``foxglove.messages``) or plain
JSON-able dicts out, each with the topic it goes on; no socket, no clock (the caller gives
every message's log time, ns since the epoch). ``cfot export --foxglove`` and ``cfot monitor
--foxglove`` both feed a :class:`SceneBuilder` and log what it returns.

Frames: one frame ``map``, east-north-up (x east, y north, z up), as Foxglove's 3D panel
draws a map from above; the protocol's NED [north, east] becomes (x, y) = (east, north),
and a yaw psi (from north, clockwise) a rotation of pi/2 - psi about z. Each vessel also
has a frame of its own (``object``, ``asv1``...), x forward, y to port, z up, given by
``/tf`` (FrameTransforms); the scene itself is drawn in ``map``, so it shows without them.

Topics (schema in brackets; ``foxglove.*`` are Foxglove's, ``cfot.plot.*`` JSON Schemas of ours):

- ``/cfot/harbour`` [foxglove.SceneUpdate]: what stands still: the planned reference path,
  the static obstacles (a disc and the object's safety ring), the moving obstacles' routes;
- ``/cfot/scene`` [foxglove.SceneUpdate]: at each plant state, the hulls, the towlines
  (tie to ASV), the moving obstacles and a label of the time; at each coordinator plan, the
  object's predicted path over the horizon (entity ``object_plan``);
- ``/tf`` [foxglove.FrameTransforms] and ``/cfot/pose/<vessel>`` [foxglove.PoseInFrame];
- ``/cfot/negotiation`` [cfot.plot.Negotiation]: per step, the ADMM iterations, the step's
  time, the final residuals and tolerances, the reused predictions, the residuals per iteration;
- ``/cfot/towlines`` [cfot.plot.Towlines]: per step, each line's tension, span and angle;
- ``/cfot/agent/<i>/residuals`` [cfot.plot.AgentResiduals]: each ASV's residuals per iteration;
- ``/cfot/log`` [foxglove.Log]: heartbeats' status lines, liveliness changes and refused samples.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)
from matplotlib.colors import to_rgba

from cfot.figures import ASV_COLOURS, OBSTACLE_COLOUR, TOWLINE_COLOURS
from cfot.figures import Limits as _FigureLimits
from cfot.plant.formation import TowGeometry, hull_polygon
from cfot.protocol.messages import AsvPrediction, CoordinatorPlan, Heartbeat, Message, ObjectCommand, PlantState
from cfot.world import World

FRAME = "map"
HARBOUR, SCENE, TF, LOG = "/cfot/harbour", "/cfot/scene", "/tf", "/cfot/log"
NEGOTIATION, TOWLINES = "/cfot/negotiation", "/cfot/towlines"
HULL_HEIGHT = 0.0  # m: the scene is a map, drawn flat at the water line
LINE_M = 0.04  # m, the thickness of a towline or a path in the scene
DISC_HEIGHT = 0.3  # m, of an obstacle's cylinder
RING_POINTS = 72
LIMITS = _FigureLimits()  # the hull sizes the figures draw


def pose_topic(vessel: str) -> str:
    """``/cfot/pose/object``, ``/cfot/pose/asv1``..."""
    return f"/cfot/pose/{vessel}"


def residuals_topic(asv: int) -> str:
    return f"/cfot/agent/{asv}/residuals"


def _number() -> dict:
    return {"type": "number"}


def _numbers() -> dict:
    return {"type": "array", "items": {"type": "number"}}


def _per_line(names: Sequence[str]) -> dict:
    return {"type": "object", "properties": {name: _number() for name in names}, "required": list(names), "additionalProperties": False}


def plot_schemas(line_names: Sequence[str]) -> dict[str, dict]:
    """The JSON Schema of each plot topic's messages (its ``title`` is the schema's name)."""
    negotiation = {
        "title": "cfot.plot.Negotiation", "type": "object", "additionalProperties": False,
        "properties": {
            "step": {"type": "integer", "minimum": 0}, "time_s": _number(), "iterations": {"type": "integer", "minimum": 0},
            "step_ms": _number(), "primal_residual": _number(), "dual_residual": _number(),
            "primal_tolerance": _number(), "dual_tolerance": _number(), "reused_predictions": _numbers(),
            "primal_residuals": _numbers(), "dual_residuals": _numbers(),
        },
    }
    negotiation["required"] = list(negotiation["properties"])
    towlines = {
        "title": "cfot.plot.Towlines", "type": "object", "additionalProperties": False,
        "properties": {"step": {"type": "integer", "minimum": 0}, "time_s": _number(), "tension_n": _per_line(line_names),
                       "span_m": _per_line(line_names), "angle_deg": _per_line(line_names)},
    }
    towlines["required"] = list(towlines["properties"])
    agent = {
        "title": "cfot.plot.AgentResiduals", "type": "object", "additionalProperties": False,
        "properties": {"asv": {"type": "integer", "minimum": 1}, "step": {"type": "integer", "minimum": 0},
                       "iteration": {"type": "integer", "minimum": 0}, "primal_residual": _number(), "dual_residual": _number(),
                       "primal_tolerance": _number(), "dual_tolerance": _number(), "converged": {"type": "boolean"}},
    }
    agent["required"] = list(agent["properties"])
    return {NEGOTIATION: negotiation, TOWLINES: towlines, "agent": agent}


# ---------------------------------------------------------------- geometry
def timestamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def point(north: float, east: float, up: float = 0.0) -> Point3:
    """A place of the NED plane in the map frame (x east, y north)."""
    return Point3(x=float(east), y=float(north), z=float(up))


def heading(yaw: float) -> Quaternion:
    """The rotation of a vessel of NED yaw ``yaw`` (rad from north, clockwise) in the map frame."""
    angle = math.pi / 2 - float(yaw)
    return Quaternion(x=0.0, y=0.0, z=math.sin(angle / 2), w=math.cos(angle / 2))


def vessel_pose(state: np.ndarray) -> Pose:
    """The pose of a vessel state [north, east, yaw, ...] in the map frame."""
    return Pose(position=Vector3(x=float(state[1]), y=float(state[0]), z=0.0), orientation=heading(state[2]))


def colour(name: str, alpha: float = 1.0) -> Color:
    r, g, b, _ = to_rgba(name)
    return Color(r=r, g=g, b=b, a=alpha)


def _hull(pose: np.ndarray, length: float, width: float, fill: Color) -> tuple[TriangleListPrimitive, LinePrimitive]:
    """A hull (plant.formation.hull_polygon: a rectangle with a pointed bow) as a filled fan and its outline."""
    corners = [point(n, e, HULL_HEIGHT) for n, e in hull_polygon(pose, length, width)]  # convex: a fan from the bow
    triangles = TriangleListPrimitive(points=[p for i in range(1, len(corners) - 1) for p in (corners[0], corners[i], corners[i + 1])],
                                      color=fill)
    outline = LinePrimitive(type=LinePrimitiveLineType.LineLoop, points=corners, thickness=0.02, color=Color(r=0, g=0, b=0, a=1))
    return triangles, outline


def _ring(north: float, east: float, radius: float) -> list[Point3]:
    angles = np.linspace(0.0, 2 * math.pi, RING_POINTS, endpoint=False)
    return [point(north + radius * math.cos(a), east + radius * math.sin(a)) for a in angles]


def _disc(north: float, east: float, radius: float, fill: Color) -> CylinderPrimitive:
    pose = Pose(position=Vector3(x=float(east), y=float(north), z=DISC_HEIGHT / 2), orientation=Quaternion(w=1.0))
    return CylinderPrimitive(pose=pose, size=Vector3(x=2 * radius, y=2 * radius, z=DISC_HEIGHT), bottom_scale=1.0, top_scale=1.0, color=fill)


def _entity(ns: int, name: str, **primitives: Any) -> SceneEntity:
    return SceneEntity(timestamp=timestamp(ns), frame_id=FRAME, id=name, **primitives)


# ---------------------------------------------------------------- the scenes
@dataclass(frozen=True)
class Harbour:
    """What the scene needs of the world: the geometry, the hulls, what stands still and the moving obstacles' sizes."""

    geometry: TowGeometry
    reference_ne: np.ndarray  # [R, 2], the planned reference path
    statics: np.ndarray  # [S, 3]: north, east, radius
    routes: tuple[tuple[tuple[float, float], tuple[float, float]], ...]  # each moving obstacle's start and end (north, east)
    moving_radii: tuple[float, ...]
    object_safety: float  # m, drawn as a ring about each static obstacle
    object_size: tuple[float, float]  # m, length and width
    asv_size: tuple[float, float]

    @classmethod
    def of(cls, world: World) -> Harbour:
        from cfot.plant.vessel import OBJECT_LIMITS

        g, sc = world.geometry, world.scenario
        return cls(g, np.asarray(world.reference.position, float), sc.static_array(),
                   tuple((tuple(m.start), tuple(m.end)) for m in sc.moving_obstacles), tuple(float(m.radius) for m in sc.moving_obstacles),
                   OBJECT_LIMITS.safety_distance, (g.object_length, g.object_width), (LIMITS.asv_length, LIMITS.asv_width))


def harbour_scene(harbour: Harbour, ns: int) -> SceneUpdate:
    """The reference path, the static obstacles with the object's safety ring, the moving obstacles' routes."""
    grey = colour("grey")
    entities = [_entity(ns, "reference_path", lines=[LinePrimitive(
        type=LinePrimitiveLineType.LineStrip, points=[point(n, e) for n, e in harbour.reference_ne], thickness=LINE_M, color=grey)])]
    for s, (n, e, r) in enumerate(harbour.statics):
        ring = LinePrimitive(type=LinePrimitiveLineType.LineLoop, points=_ring(n, e, r + harbour.object_safety), thickness=LINE_M, color=grey)
        entities.append(_entity(ns, f"static_obstacle/{s + 1}", cylinders=[_disc(n, e, r, colour("dimgrey", 0.8))], lines=[ring]))
    for q, (start, end) in enumerate(harbour.routes):
        route = LinePrimitive(type=LinePrimitiveLineType.LineStrip, points=[point(*start), point(*end)], thickness=LINE_M,
                              color=colour(OBSTACLE_COLOUR, 0.6))
        entities.append(_entity(ns, f"moving_obstacle_route/{q + 1}", lines=[route]))
    return SceneUpdate(entities=entities)


def vessels_scene(harbour: Harbour, state: PlantState, step: int, ns: int) -> SceneUpdate:
    """The hulls, the towlines, the moving obstacles and the time, as the plant measured them."""
    obj, asvs = state.object_state, state.asv_states
    triangles, outline = _hull(obj[:3], *harbour.object_size, colour("lightgrey"))
    entities = [_entity(ns, "object", triangles=[triangles], lines=[outline])]
    for i, asv in enumerate(asvs):
        triangles, outline = _hull(asv[:3], *harbour.asv_size, colour(ASV_COLOURS[i % len(ASV_COLOURS)], 0.9))
        entities.append(_entity(ns, f"asv/{i + 1}", triangles=[triangles], lines=[outline]))
    g = harbour.geometry
    if asvs.shape[0] == g.n_asv:
        ties = g.ties_in_ned(obj[:3])
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, points=[point(*ties[j]), point(*asvs[g.line_asv[j], :2])],
                               thickness=LINE_M, color=colour(TOWLINE_COLOURS[j % len(TOWLINE_COLOURS)]))
                 for j in range(g.n_lines)]
        entities.append(_entity(ns, "towlines", lines=lines))
    discs = [_disc(n, e, harbour.moving_radii[q] if q < len(harbour.moving_radii) else 0.5, colour(OBSTACLE_COLOUR, 0.6))
             for q, (n, e) in enumerate(state.obstacle_positions)]
    entities.append(_entity(ns, "moving_obstacles", cylinders=discs))
    label = Pose(position=Vector3(x=float(obj[1]), y=float(obj[0]), z=1.5), orientation=Quaternion(w=1.0))
    entities.append(_entity(ns, "time", texts=[TextPrimitive(pose=label, billboard=True, font_size=14.0, scale_invariant=True,
                                                             color=Color(r=0, g=0, b=0, a=1), text=f"t = {state.time:.0f} s, step {step}")]))
    return SceneUpdate(entities=entities)


def plan_scene(plan: CoordinatorPlan, ns: int) -> SceneUpdate:
    """The object's predicted path over the horizon, as the coordinator last proposed it."""
    path = LinePrimitive(type=LinePrimitiveLineType.LineStrip, points=[point(s[0], s[1], 0.05) for s in plan.object_states],
                         thickness=LINE_M, color=colour("black", 0.7))
    return SceneUpdate(entities=[_entity(ns, "object_plan", lines=[path])])


def vessel_names(n_asv: int) -> list[str]:
    return ["object"] + [f"asv{i + 1}" for i in range(n_asv)]


def transforms(state: PlantState, ns: int) -> FrameTransforms:
    """Each vessel's frame in the map frame."""
    out = []
    for name, s in zip(vessel_names(len(state.asv_states)), (state.object_state, *state.asv_states)):
        out.append(FrameTransform(timestamp=timestamp(ns), parent_frame_id=FRAME, child_frame_id=name,
                                  translation=Vector3(x=float(s[1]), y=float(s[0]), z=0.0), rotation=heading(s[2])))
    return FrameTransforms(transforms=out)


def poses(state: PlantState, ns: int) -> dict[str, PoseInFrame]:
    """Each vessel's pose in the map frame, by topic."""
    return {pose_topic(name): PoseInFrame(timestamp=timestamp(ns), frame_id=FRAME, pose=vessel_pose(s))
            for name, s in zip(vessel_names(len(state.asv_states)), (state.object_state, *state.asv_states))}


def negotiation_plot(command: ObjectCommand, step: int, time_s: float) -> dict:
    last = lambda a: float(a[-1]) if len(a) else 0.0  # noqa: E731  (a step ended on its seed has no residual)
    return {
        "step": int(step), "time_s": float(time_s), "iterations": int(command.iterations), "step_ms": 1e3 * float(command.step_seconds),
        "primal_residual": last(command.primal_residuals), "dual_residual": last(command.dual_residuals),
        "primal_tolerance": last(command.primal_tolerances), "dual_tolerance": last(command.dual_tolerances),
        "reused_predictions": [float(v) for v in command.reused_predictions],
        "primal_residuals": [float(v) for v in command.primal_residuals], "dual_residuals": [float(v) for v in command.dual_residuals],
    }


def towlines_plot(command: ObjectCommand, names: Sequence[str], step: int, time_s: float) -> dict:
    def per_line(values, scale=1.0):
        return {name: scale * float(v) for name, v in zip(names, values)}

    return {"step": int(step), "time_s": float(time_s), "tension_n": per_line(command.towline_tension),
            "span_m": per_line(command.towline_span), "angle_deg": per_line(command.towline_angle, math.degrees(1.0))}


def agent_residuals_plot(prediction: AsvPrediction, step: int, iteration: int) -> dict:
    return {"asv": int(prediction.asv), "step": int(step), "iteration": int(iteration),
            "primal_residual": float(prediction.primal_residual), "dual_residual": float(prediction.dual_residual),
            "primal_tolerance": float(prediction.primal_tolerance), "dual_tolerance": float(prediction.dual_tolerance),
            "converged": bool(prediction.converged)}


def log_line(ns: int, level: LogLevel, name: str, text: str) -> Log:
    return Log(timestamp=timestamp(ns), level=level, name=name, message=text)


class SceneBuilder:
    """Turns each decoded message of a run into what goes on each Foxglove topic.

    It remembers the last plant state's time (an ObjectCommand carries none) and whether the
    plant has said the run is done, nothing else.
    """

    def __init__(self, harbour: Harbour) -> None:
        self.harbour = harbour
        self.line_names = tuple(harbour.geometry.line_names)
        self.schemas = plot_schemas(self.line_names)
        self._time_s = 0.0
        self.done = False  # the plant has said the run is over

    def harbour_update(self, ns: int) -> list[tuple[str, Any]]:
        """The harbour scene: sent once (a file) or to each viewer as it subscribes (live)."""
        return [(HARBOUR, harbour_scene(self.harbour, ns))]

    def message(self, message: Message, ns: int) -> list[tuple[str, Any]]:
        """(topic, Foxglove message or JSON dict) for one decoded message received at ``ns``."""
        payload, header = message.payload, message.header
        if isinstance(payload, PlantState):
            self._time_s = float(payload.time)
            self.done = self.done or bool(payload.done)
            out = [(SCENE, vessels_scene(self.harbour, payload, header.step, ns)), (TF, transforms(payload, ns))]
            return out + list(poses(payload, ns).items())
        if isinstance(payload, CoordinatorPlan):
            return [(SCENE, plan_scene(payload, ns))]
        if isinstance(payload, ObjectCommand):
            return [(NEGOTIATION, negotiation_plot(payload, header.step, self._time_s)),
                    (TOWLINES, towlines_plot(payload, self.line_names, header.step, self._time_s))]
        if isinstance(payload, AsvPrediction):
            return [(residuals_topic(payload.asv), agent_residuals_plot(payload, header.step, header.iteration))]
        if isinstance(payload, Heartbeat):
            return [(LOG, log_line(ns, LogLevel.Info, header.sender, payload.status))]
        return []  # StepControl, AsvCommand: their figures are in the others

    def liveliness(self, record: Mapping[str, Any], ns: int) -> list[tuple[str, Any]]:
        """A liveliness change (``{"key", "kind": "put"|"delete"}``) as a line of the log."""
        said = "joined" if record.get("kind") == "put" else "left"
        return [(LOG, log_line(ns, LogLevel.Info, "liveliness", f"{record.get('key', '?')} {said}"))]

    def refused(self, key: str, reason: str, ns: int) -> list[tuple[str, Any]]:
        """A sample refused by the decoder, as a warning of the log."""
        return [(LOG, log_line(ns, LogLevel.Warning, "refused", f"{key}: {reason}"))]

    def schema_of(self, topic: str) -> dict:
        """The JSON Schema of a plot topic."""
        return self.schemas["agent"] if topic.endswith("/residuals") else self.schemas[topic]
