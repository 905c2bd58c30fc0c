"""Where the towlines are tied and where the ASVs sit: the geometry behind Gamma (5) and (34).

Nothing of Gamma or of eq. (34) is transcribed: both follow from tie points fixed in the
object's body frame (x forward, y to starboard) and the ASV positions in that frame.
A line j from tie r_j to ASV a(j) with horizontal tension T_j pulls the object with
force T_j e_j, e_j the unit vector from the tie towards the ASV, and moment
r_j x (T_j e_j); so column j of Gamma is [e_j; r_j x e_j] and tau* = Gamma F.
The ASV holds the line against its pull (-T_j e_j on the ASV): the tow force it
delivers is F_i^tow = sum_{j on i} T_j e_j, so that with massless lines the tow forces
of the ASVs add up to the force on the object.

The triangle (paper, Figure 1), chosen where the paper is silent and written down in
README "Decisions":
- The object is 2.51 m x 0.58 m (model scale). ASV 1 to starboard and ASV 2 to port
  are each tied by a fore line and an aft line to ties on the hull side,
  (+-x_t, +-B/2) with x_t = 0.684 m: the ties at which a 0.755 m span (the middle of
  [0.74, 0.77] m) meets the centre line at 25 deg (the middle of [20, 30] deg) when the
  ASV sits abeam of the centre of mass. The angle of the tie seen from the centre of
  mass against the centre line, the paper's omega, is then atan(0.29/0.684) = 23 deg
  (the paper: 25 deg).
- ASV 3 tows ahead on the centre line by one line from the bow, so that its column of
  Gamma is [1, 0, 0] as in the paper, with a towline that can only pull. (The paper
  calls it the stern line; it runs to ASV 3's stern.) It sits 1.255 m ahead of the
  bow, which keeps its hull clear of the object's.
- Constant configuration: ASVs 1 and 2 abeam at 1.255/2 m from the centre line,
  ASV 3 at 1.255 m from the bow (paper, Section 4.1). The side spans are then 0.763 m
  and the side angles 26.3 deg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cfot.plant.catenary import Catenary


@dataclass(frozen=True)
class TowGeometry:
    """Tie points and the lines between the object and its ASVs (object body frame, m)."""

    object_length: float = 2.51
    object_width: float = 0.58
    tie_x: float = 0.684  # m, fore/aft tie distance from the centre of mass
    side_offset: float = 1.255 / 2  # m, constant-configuration ASV 1/2 distance from the centre line
    lead_distance: float = 1.255  # m, ASV 3 ahead of the bow
    n_asv: int = 3
    # Derived: tie positions [M, 2], the ASV of each line [M], line names.
    ties: np.ndarray = field(init=False, repr=False, compare=False)
    line_asv: np.ndarray = field(init=False, repr=False, compare=False)
    line_names: tuple[str, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("object_length", "object_width", "tie_x", "side_offset", "lead_distance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"TowGeometry.{name} must be positive, got {value!r}")
        if self.n_asv != 3:
            raise ValueError("TowGeometry describes the triangle of three ASVs (n_asv = 3)")
        yb = self.object_width / 2
        xb = self.object_length / 2
        ties = np.array([[self.tie_x, yb], [-self.tie_x, yb], [self.tie_x, -yb], [-self.tie_x, -yb], [xb, 0.0]])
        object.__setattr__(self, "ties", ties)
        object.__setattr__(self, "line_asv", np.array([0, 0, 1, 1, 2]))
        object.__setattr__(self, "line_names", ("asv1_fore", "asv1_aft", "asv2_fore", "asv2_aft", "asv3_stern"))

    @property
    def n_lines(self) -> int:
        return self.ties.shape[0]

    @property
    def side_lines(self) -> np.ndarray:
        """Indices of the lines of ASVs 1 and 2 (the catenary-sized ones)."""
        return np.array([0, 1, 2, 3])

    @property
    def bow(self) -> np.ndarray:
        return self.ties[4]

    def constant_offsets(self) -> np.ndarray:
        """The constant configuration's ASV positions in the object frame [3, 2]."""
        lead = self.object_length / 2 + self.lead_distance
        return np.array([[0.0, self.side_offset], [0.0, -self.side_offset], [lead, 0.0]])

    def lead_offset(self) -> np.ndarray:
        return np.array([self.object_length / 2 + self.lead_distance, 0.0])

    def lead_line(self, side: Catenary) -> Catenary:
        """ASV 3's line: the side lines' make, long enough to span its 1.255 m without sagging much (4 mm short of it)."""
        return Catenary(length=self.lead_distance - 0.004, weight_per_length=side.weight_per_length, axial_stiffness=side.axial_stiffness)

    def lines(self, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit vectors tie -> ASV [M, 2] and horizontal spans [M] for ASV offsets [3, 2]."""
        d = np.asarray(offsets, float)[self.line_asv] - self.ties
        span = np.hypot(d[:, 0], d[:, 1])
        return d / span[:, None], span

    def ties_in_ned(self, pose: np.ndarray) -> np.ndarray:
        """Where the ties [M, 2] are (north, east) with the object at ``pose`` [north, east, yaw]."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return self.ties @ np.array([[c, s], [-s, c]]) + np.asarray(pose[:2], float)

    def gamma(self, offsets: np.ndarray) -> np.ndarray:
        """Gamma [3, M]: tau* = Gamma F for line tensions F, with the ASVs at ``offsets``."""
        e, _ = self.lines(offsets)
        moment = self.ties[:, 0] * e[:, 1] - self.ties[:, 1] * e[:, 0]
        return np.vstack([e[:, 0], e[:, 1], moment])

    def angles(self, offsets: np.ndarray) -> np.ndarray:
        """The paper's theta per line: the acute angle between a side line and the centre line; 0 for the lead line."""
        e, _ = self.lines(offsets)
        theta = np.arctan2(np.abs(e[:, 1]), np.abs(e[:, 0]))
        theta[4] = 0.0
        return theta

    def tow_forces(self, offsets: np.ndarray, tensions: np.ndarray) -> np.ndarray:
        """F_i^tow in the object frame [3, 2]: what each ASV delivers to hold its lines."""
        e, _ = self.lines(offsets)
        out = np.zeros((self.n_asv, 2))
        np.add.at(out, self.line_asv, np.asarray(tensions, float)[:, None] * e)
        return out

    def side_offset_from_spans(self, fore_span: float, aft_span: float, side: int) -> np.ndarray:
        """The position of ASV 1 (side=+1) or 2 (side=-1) whose fore and aft lines have these spans (law of cosines, eq. 7)."""
        xt = self.tie_x
        x = (aft_span**2 - fore_span**2) / (4.0 * xt)
        h2 = fore_span**2 - (x - xt) ** 2
        if h2 < 0:
            raise ValueError(f"spans {fore_span:.4f} m and {aft_span:.4f} m do not meet across ties {2 * xt:.3f} m apart")
        return np.array([x, side * (self.object_width / 2 + math.sqrt(h2))])


def hull_polygon(pose: np.ndarray, length: float, width: float) -> np.ndarray:
    """The hull outline [5, 2] (NED) of a vessel at pose [north, east, yaw]: a rectangle with a pointed bow."""
    half_l, half_w = length / 2, width / 2
    body = np.array([[half_l, 0.0], [half_l * 0.6, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l * 0.6, -half_w]])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R = np.array([[c, -s], [s, c]])
    return body @ R.T + np.asarray(pose[:2], float)


def polygons_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex polygons [k, 2]."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        for n in normals:
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def polygon_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two convex polygons (0 when they overlap)."""
    if polygons_overlap(a, b):
        return 0.0
    best = math.inf
    for p_set, q_poly in ((a, b), (b, a)):
        q_next = np.roll(q_poly, -1, axis=0)
        for p in p_set:
            seg = q_next - q_poly
            t = np.clip(np.einsum("ij,ij->i", p - q_poly, seg) / np.einsum("ij,ij->i", seg, seg), 0.0, 1.0)
            closest = q_poly + t[:, None] * seg
            best = min(best, float(np.min(np.hypot(*(p - closest).T))))
    return best
