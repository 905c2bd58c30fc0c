"""The scene Foxglove is given, without a process: the map frame's conventions, the harbour,
a plant state's hulls and lines, and a sample that does not decode (counted, never raised)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from cfot.foxglove_export import ExportCounts, feed
from cfot.foxglove_scene import SCENE, TF, Harbour, SceneBuilder, harbour_scene, heading
from cfot.plant.formation import TowGeometry, hull_polygon
from cfot.protocol.codec import encode
from cfot.protocol.messages import Message, PlantState

def decoded(message):
    """A Foxglove SDK message as Foxglove reads it: encoded, and parsed under its own schema (protobuf)."""
    schema = type(message).get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(message.encode())


HARBOUR = Harbour(TowGeometry(), np.array([[0.0, 0.0], [10.0, 5.0]]), np.array([[4.0, -3.0, 0.6]]),
                  (((26.0, 10.0), (40.0, -15.0)),), (0.6,), 2.51, (2.51, 0.58), (1.255, 0.29))


def _rotate(q, v):
    """v rotated by the unit quaternion q (x, y, z, w)."""
    x, y, z, w = q.x, q.y, q.z, q.w
    u = np.array([x, y, z])
    return 2 * np.dot(u, v) * u + (w * w - np.dot(u, u)) * np.asarray(v) + 2 * w * np.cross(u, v)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 2.0, -0.7])
def test_a_vessels_forward_axis_points_along_its_ned_heading_in_the_map_frame(yaw):
    """x forward of a vessel of NED yaw psi (north cos psi, east sin psi) is (east, north) = (sin psi, cos psi) in map."""
    q = decoded(heading(yaw))
    forward = _rotate(q, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(forward, [math.sin(yaw), math.cos(yaw), 0.0], atol=1e-12)
    up = _rotate(q, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-12)


def test_the_harbour_has_the_reference_path_and_each_obstacles_safety_ring():
    entities = {e.id: e for e in decoded(harbour_scene(HARBOUR, 0)).entities}
    assert [(p.y, p.x) for p in entities["reference_path"].lines[0].points] == [(0.0, 0.0), (10.0, 5.0)]
    static = entities["static_obstacle/1"]
    ring = np.array([(p.y, p.x) for p in static.lines[0].points])
    np.testing.assert_allclose(np.linalg.norm(ring - [4.0, -3.0], axis=1), 0.6 + 2.51, rtol=1e-12)
    assert static.cylinders[0].size.x == pytest.approx(1.2)
    route = entities["moving_obstacle_route/1"].lines[0].points
    assert [(p.y, p.x) for p in route] == [(26.0, 10.0), (40.0, -15.0)]


def _state(step: int = 7) -> Message:
    rng = np.random.default_rng(step)
    obj = np.array([3.0, 2.0, 0.4, 0.3, 0.0, 0.0])
    asvs = np.column_stack((rng.uniform(-5, 5, (3, 2)), rng.uniform(-3, 3, 3), np.zeros((3, 3))))
    payload = PlantState(time=float(step), object_state=obj, asv_states=asvs, obstacle_positions=np.array([[30.0, 4.0]]), done=False)
    return Message.create(payload, run="unit", sender="plant", step=step, seq=step + 1)


def test_a_plant_state_becomes_hulls_where_it_puts_the_vessels_and_lines_from_the_ties():
    message = _state()
    out = dict(SceneBuilder(HARBOUR).message(message, 123))
    entities = {e.id: e for e in decoded(out[SCENE]).entities}
    state = message.payload
    for name, pose, size in [("object", state.object_state, (2.51, 0.58))] + [
            (f"asv/{i + 1}", s, (1.255, 0.29)) for i, s in enumerate(state.asv_states)]:
        corners = [(p.y, p.x) for p in entities[name].lines[0].points]
        np.testing.assert_allclose(corners, hull_polygon(pose[:3], *size), atol=1e-12)
        assert entities[name].frame_id == "map" and entities[name].timestamp.nanos == 123
    ties = TowGeometry().ties_in_ned(state.object_state[:3])
    for j, line in enumerate(entities["towlines"].lines):
        np.testing.assert_allclose([(p.y, p.x) for p in line.points], [ties[j], state.asv_states[(0, 0, 1, 1, 2)[j], :2]], atol=1e-12)
    transforms = {t.child_frame_id: t for t in decoded(out[TF]).transforms}
    assert set(transforms) == {"object", "asv1", "asv2", "asv3"}
    assert (transforms["asv2"].translation.x, transforms["asv2"].translation.y) == pytest.approx(tuple(state.asv_states[1, [1, 0]]))
    assert "t = 7 s, step 7" in entities["time"].texts[0].text


@pytest.mark.parametrize("data, reason", [(b"\xc1", "not_msgpack"), (b"\x01", "not_a_map")])
def test_a_sample_that_does_not_decode_is_counted_by_its_reason_and_logged(data, reason):
    counts = ExportCounts()
    builder = SceneBuilder(HARBOUR)
    items = feed(builder, "cfot/unit/plant/state", "msgpack", data, 5, counts)
    assert counts.refused == {reason: 1} and counts.decoded == 0
    assert [topic for topic, _ in items] == ["/cfot/log"] and reason in decoded(items[0][1]).message
    good = _state()
    assert feed(builder, "cfot/unit/plant/state", "msgpack", encode(good, "cfot/unit/plant/state"), 6, counts)
    assert counts.decoded == 1 and counts.read == 2
