"""The towing geometry: Gamma (5) derived from the tie points, its structure, the tow
forces, the law of cosines (7), and the hull polygons' separation test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cfot.plant.formation import TowGeometry, hull_polygon, polygon_distance, polygons_overlap

GEOMETRY = TowGeometry()
# The documented geometry, written out by hand (module docstring of plant.formation):
# object 2.51 m x 0.58 m, side ties at (+-0.684, +-0.29), the bow tie at (1.255, 0).
TIES = {
    "asv1_fore": (0.684, 0.29),
    "asv1_aft": (-0.684, 0.29),
    "asv2_fore": (0.684, -0.29),
    "asv2_aft": (-0.684, -0.29),
    "asv3_stern": (1.255, 0.0),
}
LINE_ASV = {"asv1_fore": 0, "asv1_aft": 0, "asv2_fore": 1, "asv2_aft": 1, "asv3_stern": 2}
CONSTANT = [(0.0, 1.255 / 2), (0.0, -1.255 / 2), (1.255 + 1.255, 0.0)]
ASYMMETRIC = [(0.05, 0.66), (-0.03, -0.6), (2.5, 0.1)]


def column_by_hand(tie: tuple[float, float], asv: tuple[float, float]) -> list[float]:
    """Force and moment of a unit-tension line from ``tie`` to ``asv``: e and r x e, scalar arithmetic."""
    dx, dy = asv[0] - tie[0], asv[1] - tie[1]
    length = math.sqrt(dx * dx + dy * dy)
    ex, ey = dx / length, dy / length
    return [ex, ey, tie[0] * ey - tie[1] * ex]


def test_ties_and_constant_offsets_are_the_documented_ones():
    """The tie points and the constant configuration are the ones the module documents."""
    assert GEOMETRY.line_names == tuple(TIES)
    np.testing.assert_allclose(GEOMETRY.ties, np.array(list(TIES.values())), atol=1e-15)
    np.testing.assert_allclose(GEOMETRY.constant_offsets(), np.array(CONSTANT), atol=1e-15)


@pytest.mark.parametrize("offsets", [CONSTANT, ASYMMETRIC], ids=["constant", "asymmetric"])
def test_gamma_sums_forces_and_moments(offsets):
    """Gamma F is the sum over lines of T_j e_j and r_j x (T_j e_j), computed by hand per line."""
    gamma = GEOMETRY.gamma(np.array(offsets))
    by_hand = np.array([column_by_hand(tie, offsets[LINE_ASV[name]]) for name, tie in TIES.items()]).T
    np.testing.assert_allclose(gamma, by_hand, rtol=1e-14, atol=1e-15)
    tensions = np.array([1.5, 2.0, 0.5, 3.0, 4.0])
    total = np.zeros(3)
    for (name, tie), tension in zip(TIES.items(), tensions):
        ex, ey, _ = column_by_hand(tie, offsets[LINE_ASV[name]])
        fx, fy = tension * ex, tension * ey
        total += [fx, fy, tie[0] * fy - tie[1] * fx]
    np.testing.assert_allclose(gamma @ tensions, total, rtol=1e-14, atol=1e-14)


def test_gamma_has_the_papers_structure():
    """At the constant offsets: the lead line's column is [1, 0, 0]; ASV 1's and ASV 2's columns are mirror
    images (same surge, opposite sway and moment); fore lines pull aft (surge < 0), aft lines forward."""
    gamma = GEOMETRY.gamma(GEOMETRY.constant_offsets())
    np.testing.assert_allclose(gamma[:, 4], [1.0, 0.0, 0.0], atol=1e-15)
    mirror = np.array([1.0, -1.0, -1.0])
    np.testing.assert_allclose(gamma[:, 2], mirror * gamma[:, 0], atol=1e-15)
    np.testing.assert_allclose(gamma[:, 3], mirror * gamma[:, 1], atol=1e-15)
    assert gamma[0, 0] < 0 and gamma[0, 2] < 0
    assert gamma[0, 1] > 0 and gamma[0, 3] > 0
    # ASV 1 sits to starboard (+y), so its lines pull the object to starboard.
    assert gamma[1, 0] > 0 and gamma[1, 1] > 0
    # Equal tensions on the four side lines cancel: the preferred configuration is in equilibrium.
    np.testing.assert_allclose(gamma @ np.array([1.0, 1.0, 1.0, 1.0, 0.0]), 0.0, atol=1e-14)


@pytest.mark.parametrize("offsets", [CONSTANT, ASYMMETRIC], ids=["constant", "asymmetric"])
def test_tow_forces_add_up_to_the_force_on_the_object(offsets):
    """With massless lines, the tow forces the ASVs deliver sum to the force part of Gamma F."""
    offsets = np.array(offsets)
    rng = np.random.default_rng(20)
    gamma = GEOMETRY.gamma(offsets)
    for _ in range(5):
        tensions = rng.uniform(0.0, 20.0, 5)
        tow = GEOMETRY.tow_forces(offsets, tensions)
        assert tow.shape == (3, 2)
        np.testing.assert_allclose(tow.sum(axis=0), (gamma @ tensions)[:2], rtol=1e-13, atol=1e-13)
        # ASV 3 holds only the lead line: its tow force is that line's tension along the line.
        np.testing.assert_allclose(tow[2], tensions[4] * gamma[:2, 4], rtol=1e-14)


def test_constant_configuration_angles_and_spans():
    """At the constant offsets the side lines meet the centre line at atan(0.3375 / 0.684) = 26.26 deg over
    0.763 m; the lead line's angle is 0 and its span is 1.255 m."""
    offsets = GEOMETRY.constant_offsets()
    angles = np.degrees(GEOMETRY.angles(offsets))
    expected = math.degrees(math.atan2(1.255 / 2 - 0.29, 0.684))
    assert expected == pytest.approx(26.26, abs=0.01)
    np.testing.assert_allclose(angles[:4], expected, rtol=1e-13)
    assert angles[4] == 0.0
    _, span = GEOMETRY.lines(offsets)
    np.testing.assert_allclose(span[:4], math.hypot(0.684, 1.255 / 2 - 0.29), rtol=1e-14)
    assert span[4] == pytest.approx(1.255, rel=1e-14)


def test_lines_are_unit_vectors_from_tie_to_asv():
    """lines(): each e_j has unit length and tie + span e_j is the ASV's position."""
    offsets = np.array(ASYMMETRIC)
    e, span = GEOMETRY.lines(offsets)
    np.testing.assert_allclose(np.hypot(e[:, 0], e[:, 1]), 1.0, rtol=1e-15)
    np.testing.assert_allclose(GEOMETRY.ties + span[:, None] * e, offsets[GEOMETRY.line_asv], atol=1e-15)


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, -2.9])
def test_ties_in_ned_keep_the_spans_and_the_sides(yaw):
    """ties_in_ned(): wherever the object lies and whichever way it heads, each line's span
    between its tie and its ASV (both in NED) is the body frame's, and the starboard ties lie
    to the right of the heading (north up, east right: starboard of a vessel heading east is south)."""
    pose = np.array([12.0, -7.0, yaw])
    offsets = np.array(ASYMMETRIC)
    c, s = math.cos(yaw), math.sin(yaw)
    asv_ned = pose[:2] + np.column_stack((offsets[:, 0] * c - offsets[:, 1] * s, offsets[:, 0] * s + offsets[:, 1] * c))
    ties = GEOMETRY.ties_in_ned(pose)
    _, span = GEOMETRY.lines(offsets)
    np.testing.assert_allclose(np.linalg.norm(asv_ned[GEOMETRY.line_asv] - ties, axis=1), span, rtol=1e-12)
    heading, to_tie = np.array([c, s]), ties - pose[:2]
    right_of_heading = heading[0] * to_tie[:, 1] - heading[1] * to_tie[:, 0]  # > 0: to starboard (NED is left-handed in the plane)
    assert np.all(right_of_heading[:2] > 0) and np.all(right_of_heading[2:4] < 0)
    assert ties[4] == pytest.approx(pose[:2] + 1.255 * heading)


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("spans", [(0.755, 0.755), (0.74, 0.77), (0.77, 0.74), (0.762, 0.748)])
def test_side_offset_from_spans_inverts_lines(side, spans):
    """The law of cosines (7): the position returned for spans (fore, aft) has exactly those spans, on its side."""
    position = GEOMETRY.side_offset_from_spans(spans[0], spans[1], side)
    offsets = GEOMETRY.constant_offsets()
    asv = 0 if side == 1 else 1
    offsets[asv] = position
    _, span = GEOMETRY.lines(offsets)
    lines = [0, 1] if side == 1 else [2, 3]
    np.testing.assert_allclose(span[lines], spans, rtol=1e-13)
    assert side * position[1] > GEOMETRY.object_width / 2


def test_side_offset_from_spans_refuses_spans_that_do_not_meet():
    """Two lines too short to meet across the ties' 1.368 m are refused."""
    with pytest.raises(ValueError, match="do not meet"):
        GEOMETRY.side_offset_from_spans(0.3, 0.3, 1)


@pytest.mark.parametrize("name", ["object_length", "object_width", "tie_x", "side_offset", "lead_distance"])
def test_geometry_validation_names_the_field(name):
    """A non-positive dimension is refused, naming the field."""
    with pytest.raises(ValueError, match=name):
        TowGeometry(**{name: -1.0})


def square(centre: tuple[float, float], half: float = 0.5) -> np.ndarray:
    cx, cy = centre
    return np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])


def test_squares_overlap_and_distance():
    """Unit squares: overlapping ones are at distance 0; side by side 3 m apart (centres) 2 m; diagonal
    (3, 3) apart 2 sqrt(2) m corner to corner; a diamond whose tip is 1 m from a square's side is 1 m away."""
    a = square((0.0, 0.0))
    assert polygons_overlap(a, square((0.5, 0.5)))
    assert polygon_distance(a, square((0.5, 0.5))) == 0.0
    assert polygons_overlap(a, square((0.0, 0.0), 0.1))  # one inside the other
    assert not polygons_overlap(a, square((3.0, 0.0)))
    assert polygon_distance(a, square((3.0, 0.0))) == pytest.approx(2.0, rel=1e-14)
    assert polygon_distance(square((3.0, 0.0)), a) == pytest.approx(2.0, rel=1e-14)
    assert polygon_distance(a, square((3.0, 3.0))) == pytest.approx(2.0 * math.sqrt(2.0), rel=1e-14)
    diamond = np.array([[1.5, 0.2], [2.5, -0.8], [3.5, 0.2], [2.5, 1.2]])
    assert not polygons_overlap(a, diamond)
    assert polygon_distance(a, diamond) == pytest.approx(1.0, rel=1e-14)
    # Separated only along a diagonal axis (the diamond's edge normal), not along x or y.
    # The diamond's edge x + y = 1.2 faces the corner (0.5, 0.5), 0.2 / sqrt(2) m away.
    near_diamond = np.array([[0.3, 0.9], [0.9, 0.3], [1.5, 0.9], [0.9, 1.5]])
    assert not polygons_overlap(a, near_diamond)
    assert polygon_distance(a, near_diamond) == pytest.approx(0.2 / math.sqrt(2.0), rel=1e-12)


def test_hull_polygon_is_placed_and_rotated():
    """hull_polygon: the bow point lies half a length ahead along the heading, and the outline is that long."""
    pose = np.array([10.0, -4.0, math.radians(30.0)])
    poly = hull_polygon(pose, 1.255, 0.29)
    bow = pose[:2] + 0.6275 * np.array([math.cos(pose[2]), math.sin(pose[2])])
    np.testing.assert_allclose(poly[0], bow, atol=1e-14)
    heading = np.array([math.cos(pose[2]), math.sin(pose[2])])
    along = (poly - pose[:2]) @ heading
    assert np.ptp(along) == pytest.approx(1.255, rel=1e-14)


# The formation map h_i (coordinator.object_mpc) and the coupled plant's line forces.


def test_formation_poses_place_the_asvs_at_their_body_offsets():
    """h_i(eta): ASV i sits at the object's position plus R(yaw) times its body offset, with the object's heading."""
    from cfot.coordinator.object_mpc import formation_poses

    rng = np.random.default_rng(21)
    poses = np.column_stack([rng.normal(size=(4, 2)) * 10.0, rng.uniform(-math.pi, math.pi, 4)])
    offsets = np.broadcast_to(GEOMETRY.constant_offsets(), (4, 3, 2)).copy()
    offsets[2, 0] = [0.1, 0.7]
    out = formation_poses(poses, offsets)
    assert out.shape == (3, 4, 3)
    for h, (n, e, yaw) in enumerate(poses):
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        for i in range(3):
            np.testing.assert_allclose(out[i, h, :2], [n, e] + R @ offsets[h, i], atol=1e-12)
            assert out[i, h, 2] == yaw


def test_formation_linearisation_is_the_first_order_expansion_in_yaw():
    """G eta + c equals h_i(eta) at the linearisation yaw, its yaw column is dh/dyaw (central differences), and
    away from it the error is second order: it shrinks about 4 times when the yaw deviation halves."""
    from cfot.coordinator.object_mpc import formation_linearisation, formation_poses

    yaw = np.array([-2.0, 0.3, 1.2])
    offset = np.array([[0.0, 0.6275], [0.1, -0.7], [2.51, 0.0]])
    G, c = formation_linearisation(yaw, offset)
    poses = np.column_stack([[1.0, -4.0, 7.0], [2.0, 3.0, -5.0], yaw])

    def h(p):
        return formation_poses(p, offset[:, None, :])[0]

    np.testing.assert_allclose(np.einsum("hij,hj->hi", G, poses) + c, h(poses), atol=1e-12)
    step = 1e-6
    plus, minus = poses.copy(), poses.copy()
    plus[:, 2] += step
    minus[:, 2] -= step
    np.testing.assert_allclose(G[:, :, 2], (h(plus) - h(minus)) / (2 * step), atol=1e-8)
    np.testing.assert_allclose(G[:, :, :2], np.broadcast_to(np.eye(3)[:, :2], (3, 3, 2)), atol=0)
    errors = []
    for dyaw in (0.02, 0.01, 0.005):
        moved = poses.copy()
        moved[:, 2] += dyaw
        moved[:, :2] += 0.3  # translations are exact
        errors.append(np.max(np.abs(np.einsum("hij,hj->hi", G, moved) + c - h(moved))))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.8) & (ratios < 4.2)), ratios


def test_coupled_plant_line_forces_are_gamma_times_tension():
    """The coupled plant's lines act through the same geometry: with the ASVs at body offsets from the object,
    the force on the object is Gamma(offsets) T(span), and the ASVs feel the opposite forces (massless lines)."""
    from cfot.plant.catenary import MODEL_SCALE, Catenary
    from cfot.plant.discrete import DiscreteModel
    from cfot.plant.simulator import CoupledPlant
    from cfot.plant.vessel import CYBERSHIP_II, Hull, froude_scaled

    lead = Catenary(length=1.251, weight_per_length=MODEL_SCALE.weight_per_length, axial_stiffness=MODEL_SCALE.axial_stiffness)
    plant = CoupledPlant(
        DiscreteModel(Hull(froude_scaled(CYBERSHIP_II, 2.0, "object")), 1.0),
        DiscreteModel(Hull(CYBERSHIP_II), 1.0),
        GEOMETRY,
        MODEL_SCALE,
        lead,
    )
    offsets = np.array([[0.02, 0.635], [-0.01, -0.632], [2.512, 0.01]])
    yaw = 0.6
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    obj = np.array([5.0, -3.0, yaw, 0.0, 0.0, 0.0])
    asvs = np.zeros((3, 6))
    asvs[:, :2] = obj[:2] + offsets @ R.T
    tension, span, object_force, on_asv = plant.line_forces(obj, asvs)
    _, expected_span = GEOMETRY.lines(offsets)
    np.testing.assert_allclose(span, expected_span, rtol=1e-12)
    # The plant solves D(T) = span by its own scalar Newton, to the same 1e-13 in span as
    # Catenary.tension: on the elastic part, T ~ EA (D - L) / L, that is ~1e-11 in tension.
    np.testing.assert_allclose(tension[:4], MODEL_SCALE.tension(expected_span[:4]), rtol=1e-10)
    np.testing.assert_allclose(tension[4], lead.tension(expected_span[4]), rtol=1e-10)
    np.testing.assert_allclose(object_force, GEOMETRY.gamma(offsets) @ tension, rtol=1e-10, atol=1e-12)
    # Newton's third law, in NED: what the ASVs feel adds up to minus the force on the object.
    np.testing.assert_allclose(on_asv.sum(axis=0), -(R @ object_force[:2]), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(on_asv, -(GEOMETRY.tow_forces(offsets, tension) @ R.T), rtol=1e-10, atol=1e-12)
