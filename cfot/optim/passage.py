"""The passage: the object's reference planned round the harbour before the run starts.

The MPCs see ten steps ahead (10 s, 2-6 m at the campaign's speeds); the transport,
directionally unstable and 2.51 m of safety distance wide on either side of its
centre line, cannot swerve round a disc it first sees that late without leaving its
velocity bounds or its formation. Every participant knows the harbour before the run
(the static obstacles, the published routes of the moving ones: the scenario file), so
the reference itself is planned to be safe, and the MPCs' half-planes
(``cfot.optim.avoidance``) stay as the second line, for what tracking adds.

Two parts, each the smallest change to the paper's reference that makes it safe:

1. **Where: a path that clears every disc.** The smoothed route (``smoothed_path``) is
   sampled at knots ``spacing`` apart and each knot j is moved by a deviation D_j; a
   QP keeps D small and smooth (its second and third differences: the curvature added
   and its rate) and bounds the curvature it adds, subject to half-planes that keep
   the transport's centre ``half_width + margin`` off each disc's edge, on the side
   ``plan_encounters`` chooses (away from the disc's offset; a disc on the route is
   left to port). The half-planes are lateral (along the knot's normal) where the disc
   is abeam and tangent to the disc elsewhere, re-linearised about the last solution
   until every knot clears (sequential convex programming, a few rounds). Where no
   deviation clears (two discs closer than the transport is wide, or a disc on the
   start), the passage ends at rest before the first knot that cannot be cleared: the
   run ends ``held`` there, saying which discs and how much room there was. A moving
   obstacle's waiting and resting places count as discs while it is there (on the timing
   the time law gives way with, which may pass them later than the paper's).
2. **When: a time law that gives way.** The transport's nominal timing along that path
   (``timed_reference``) is checked against every moving obstacle's published route,
   the object and each ASV at its formation place, with ``moving_margin`` in space and
   ``time_margin`` in time. Where they meet, the time law is rebuilt forwards: at each
   sub-step the largest of a few accelerations within the reference's bounds whose
   state can still brake to a stop and wait there untouched; so the transport slows
   or stops short of a crossing vessel's track and goes on behind it. Where waiting where
   it stands would be run over (a vessel's track through that place), it runs on to the
   nearest place along the path that the vessels pass clear of, and waits there
   (``_Grid.escape``). A vessel
   crossing from starboard is given way to (COLREG rule 15): its track is closed from
   ``give_way_lead`` seconds before it arrives, so the transport never crosses ahead
   of it. No vessel's track is crossed just ahead of its bow while it sails, from either
   side: the controllers' half-planes keep a vessel there on its side of the track
   (``bow_reach``, or as far as the vessel sails in ``bow_time`` if less), so a crossing
   planned there would stop the transport on the track.
   A meeting that waiting cannot avoid (a vessel head-on or overtaking along
   the route) is resolved in space instead: the path steps aside, to starboard for a
   vessel met head-on (rule 14, port to port), away from the vessel otherwise, by
   half-planes against where the vessel is while the transport is there, and where it
   will be just ahead of its bow; then the timing is checked again. Where that leaves a
   meeting (an overtaking vessel drifting across the route, or sailing on past a corner
   the route turns at), each side is tried for each such vessel, whole, and the passage
   with the fewest meetings kept. Where stepping aside of a vessel (or of where it waits)
   leaves no way past the static discs, a vessel met in a narrows, each side is tried,
   and the passage that gives way to it by its timing alone, waiting before the narrows
   from t = 0 until it is through (COLREG rule 9: a narrow channel is not entered to meet
   a vessel there), is kept if it passes with no more meetings than the hold.

Where the deviation cannot clear static discs (a cluster too tight to pass between, a
disc near a corner, the start or the goal), ``plan_route`` takes the route itself round
them: the shortest way through the free water on a grid, within ``reroute_reach`` of the
route, cut to straight legs, smoothed and planned again.

Traffic through the start area (a vessel whose track runs through where the transport
starts, met before it can have gone ``refuge_reach``): ``plan_route`` tries a refuge, a
waypoint a few metres on (or astern) and to one side of the first leg, so that the vessel
crosses the route ahead (the time law gives way to it there) instead of running down its
start; the refuge with the fewest meetings left is kept. An astern refuge has the
transport start facing it, off its first leg (the start heading is along the planned path).

What the passage cannot resolve is reported (``Passage.unresolved``) and left to the
MPCs' half-planes. The margins are the planner's, on top of the safety distances the
run is judged by, for what tracking adds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from cfot.optim.avoidance import starboard_of
from cfot.optim.qp import QP, SolverError, solve
from cfot.plant.reference import Path, Reference, ReferenceSettings, path_from_polyline, reference_along, smoothed_path, speed_limit, timed_reference


@dataclass(frozen=True)
class Footprint:
    """The transport as the passage sees it: the object and its ASVs at their formation places."""

    object_safety: float  # m, from an obstacle's edge to the object's centre
    asv_safety: float  # m, from an obstacle's edge to an ASV's centre
    offsets: np.ndarray  # [N, 2], the ASVs' places in the object's frame [forward, starboard]

    @property
    def half_width(self) -> float:
        """How far off its centre line the transport needs water (with its safety distances)."""
        return max(self.object_safety, float(np.max(np.abs(self.offsets[:, 1]), initial=0.0)) + self.asv_safety)

    @property
    def safeties(self) -> np.ndarray:
        """[1 + N]: the object's safety distance, then each ASV's."""
        return np.concatenate([[self.object_safety], np.full(len(self.offsets), self.asv_safety)])

    def points(self, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """[K, 1 + N, 2]: the object's centre and each ASV's at poses ([K, 2], [K])."""
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        ox, oy = self.offsets[:, 0][None], self.offsets[:, 1][None]
        asv = np.stack([position[:, :1] + c * ox - s * oy, position[:, 1:] + s * ox + c * oy], axis=-1)
        return np.concatenate([position[:, None, :], asv], axis=1)


@dataclass(frozen=True)
class PassageSettings:
    """How the passage is planned (model scale)."""

    spacing: float = 0.5  # m between the knots of the path's deviation
    margin: float = 0.2  # m kept beyond the transport's half-width off a static disc's edge
    ramp: float = 30.0  # m of route either side of a disc over which the path may deviate
    added_curvature: float = 0.08  # 1/m, the most curvature a deviation adds
    moving_margin: float = 0.5  # m kept beyond each vessel's safety distance off a moving disc
    time_margin: float = 5.0  # s either side of a meeting, for the transport running early or late
    give_way_lead: float = 30.0  # s before a vessel crossing from starboard reaches a point that the transport keeps off it
    head_on_angle: float = 30.0  # deg off the reciprocal course within which a vessel is met head-on
    bow_reach: float = 6.0  # m beyond its clearance ahead of a moving vessel's bow that the transport keeps off its track (the controllers' ``moving_reach``)
    bow_time: float = 12.0  # s: ... or only as far as the vessel sails in this time, if less (the controllers' ``bow_time``)
    substeps: int = 4  # of the time law per sample of the reference
    rounds: int = 6  # of re-linearisation of the path's half-planes
    reroutes: int = 3  # times the route may be taken round a cluster that blocks it (``plan_route``)
    reroute_spare: float = 1.0  # m of water beyond the clearance that a re-routed leg keeps, for its corners
    reroute_reach: float = 25.0  # m off the route that a re-routed leg may go (the scenario knows no land: the route's water is the harbour's)
    refuge_reach: float = 10.0  # m: a meeting left while the transport is within this of its start is traffic through the start area (``plan_route``'s refuge)
    refuge_ahead: tuple[float, ...] = (4.0, -4.0)  # m along the first leg at which a refuge is tried (negative: astern of the start)
    refuge_aside: tuple[float, ...] = (4.0, 6.0)  # m either side of the first leg
    iterations: int = 4  # of path and time law, for meetings resolved in space
    escape_speed: float = 0.4  # m/s the time law may run at, above the route's speed, to get out of a vessel's way
    narrows_spare: float = 1.0  # m of water across the path, beyond the transport's width and the margin on both sides, under which it is in narrow water
    narrows_speed: float = 0.4  # m/s the reference keeps to in narrow water (a safe speed, COLREG rule 6: tracking there has no room to spare)

    def __post_init__(self) -> None:
        for name in ("spacing", "ramp", "added_curvature", "reroute_reach", "narrows_speed", "bow_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PassageSettings.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("margin", "moving_margin", "time_margin", "give_way_lead", "reroute_spare", "bow_reach", "refuge_reach", "escape_speed", "narrows_spare"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PassageSettings.{name} must be >= 0, got {getattr(self, name)!r}")
        ahead = self.refuge_ahead
        if not (isinstance(ahead, tuple) and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in ahead)):
            raise ValueError(f"PassageSettings.refuge_ahead must be a tuple of numbers (m; negative: astern of the start), got {ahead!r}")
        aside = self.refuge_aside
        if not (isinstance(aside, tuple) and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in aside)):
            raise ValueError(f"PassageSettings.refuge_aside must be a tuple of positive numbers (m), got {aside!r}")


@dataclass(frozen=True)
class Disc:
    """An obstacle's disc, named as the scenario names it."""

    key: str
    centre: np.ndarray  # [2]
    radius: float
    vessel: int | None = None  # the moving obstacle whose waiting or resting place it is
    waiting: bool = False  # True: where it waits before departing; False: where it stays after arriving


@dataclass
class Passage:
    """The planned reference, and what planning it found."""

    reference: Reference
    held_reason: str = ""  # why the passage ends short of the goal ("" when it reaches it)
    detours: list[str] = field(default_factory=list)  # the discs the path deviates for
    give_way: list[str] = field(default_factory=list)  # the vessels the time law waits for, and when
    unresolved: list[str] = field(default_factory=list)  # meetings left to the MPCs
    blocked_at: float | None = None  # m along the base path of the first knot no deviation clears (held)
    blocked_by: list[str] = field(default_factory=list)  # the discs there
    rerouted: list[str] = field(default_factory=list)  # the clusters the route was taken round (``plan_route``)
    refuge: str = ""  # where the route first steps off its track for vessels through the start area (``plan_route``)
    meetings: int = 0  # reference samples at which some vessel is still too close (the lenient judge of ``unresolved``)
    first_meeting: float | None = None  # m the transport has come along its reference when the first unresolved meeting begins


# ---------------------------------------------------------------------------------
# Where: the path's deviation


@dataclass
class _Rows:
    """Half-planes n . (B_j + D_j) >= b on knots j."""

    knot: list[int] = field(default_factory=list)
    normal: list[np.ndarray] = field(default_factory=list)
    bound: list[float] = field(default_factory=list)
    owner: list[str] = field(default_factory=list)

    def add(self, knot: int, normal: np.ndarray, bound: float, owner: str) -> None:
        self.knot.append(int(knot))
        self.normal.append(np.asarray(normal, float))
        self.bound.append(float(bound))
        self.owner.append(owner)

    def __len__(self) -> int:
        return len(self.knot)


@dataclass
class _Knots:
    s: np.ndarray  # [M] arc length of the knots along the base path
    base: np.ndarray  # [M, 2]
    tangent: np.ndarray  # [M, 2]
    normal: np.ndarray  # [M, 2], to starboard

    @classmethod
    def of(cls, path: Path, spacing: float) -> _Knots:
        count = max(math.ceil(path.length / spacing), 4) + 1
        s = np.linspace(0.0, path.length, count)
        base = np.column_stack([np.interp(s, path.s, path.position[:, 0]), np.interp(s, path.s, path.position[:, 1])])
        heading = np.interp(s, path.s, path.heading)
        tangent = np.column_stack([np.cos(heading), np.sin(heading)])
        return cls(s, base, tangent, np.column_stack([-tangent[:, 1], tangent[:, 0]]))

    def __len__(self) -> int:
        return len(self.s)


def _side(knots: _Knots, disc: Disc) -> float:
    """+1 to pass with the disc to port (the transport to starboard of it), -1 the other way (``plan_encounters``)."""
    k = int(np.argmin(np.hypot(*(knots.base - disc.centre).T)))
    offset = float((disc.centre - knots.base[k]) @ knots.normal[k])
    return -1.0 if offset > 0 else 1.0


def _sides(knots: _Knots, discs: list[Disc], half_width: float, margin: float, flipped: set[str] = frozenset()) -> list[float]:
    """The side each disc is passed on: away from its offset from the route, except that
    discs the transport cannot pass between (their edges closer than its width and
    margins) are passed together, on the side that asks the smaller deviation."""
    sides = [_side(knots, d) for d in discs]
    width = 2.0 * (half_width + margin)
    n = len(discs)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            gap = float(np.hypot(*(discs[i].centre - discs[j].centre))) - discs[i].radius - discs[j].radius
            if gap < width:
                parent[root(i)] = root(j)
    clusters: dict[int, list[int]] = {}
    for i in range(n):
        clusters.setdefault(root(i), []).append(i)
    for members in clusters.values():
        if len(members) < 2 or len({sides[i] for i in members}) == 1:
            continue
        # Lateral offsets (to starboard) at the knot nearest the cluster's first disc.
        k = min(int(np.argmin(np.hypot(*(knots.base - discs[i].centre).T))) for i in members)
        lateral = [float((discs[i].centre - knots.base[k]) @ knots.normal[k]) for i in members]
        to_starboard = max(e + discs[i].radius for e, i in zip(lateral, members)) + half_width + margin  # the transport to starboard of all
        to_port = min(e - discs[i].radius for e, i in zip(lateral, members)) - half_width - margin
        side = 1.0 if abs(to_starboard) <= abs(to_port) else -1.0
        for i in members:
            sides[i] = side
    return [-side if d.key in flipped else side for d, side in zip(discs, sides)]


def _static_rows(knots: _Knots, discs: list[Disc], half_width: float, margin: float, deviation: np.ndarray, rows: _Rows, flipped: set[str] = frozenset()) -> None:
    """Half-planes keeping every knot ``half_width + margin`` off each disc's edge."""
    position = knots.base + deviation
    for disc, side in zip(discs, _sides(knots, discs, half_width, margin, flipped)):
        clearance = disc.radius + half_width + margin
        rel = position - disc.centre
        dist = np.hypot(rel[:, 0], rel[:, 1])
        along = np.einsum("ij,ij->i", knots.base - disc.centre, knots.tangent)
        for j in np.nonzero(dist < clearance + 2.0)[0]:
            if abs(along[j]) <= clearance and (side * (rel[j] @ knots.normal[j]) < clearance or dist[j] < clearance):
                n = side * knots.normal[j]  # abeam: step aside, on the chosen side
            else:
                n = rel[j] / max(dist[j], 1e-9)  # ahead or astern: the tangent to the disc
            rows.add(j, n, n @ disc.centre + clearance, disc.key)


def _difference(count: int, order: int):
    """[count + order, count] sparse: the order-th differences of a sequence padded with zeros both ends."""
    D = sparse.identity(count, format="csr")
    for _ in range(order):
        rows = D.shape[0]
        D = (sparse.eye(rows + 1, rows, k=0) - sparse.eye(rows + 1, rows, k=-1)) @ D
    return D.tocsc()


def _solve_deviation(knots: _Knots, rows: _Rows, settings: PassageSettings, fixed: int) -> tuple[np.ndarray, np.ndarray]:
    """The deviation [M, 2] that meets ``rows`` with the least (smoothness-weighted) change, and each row's shortfall.

    The deviation is lateral, d_j along the knot's normal: D_j = d_j N_j. Knots are free
    within ``ramp`` of a row and not among the ``fixed`` first and last ones; each run of
    free knots is one sparse QP, the deviation zero between runs.
    """
    M = len(knots)
    deviation = np.zeros((M, 2))
    shortfall = np.zeros(len(rows))
    if not len(rows):
        return deviation, shortfall
    # Rows of one knot with one normal: only the one that asks most binds (one slack each, not thousands).
    strongest: dict[tuple, int] = {}
    for r, (j, n) in enumerate(zip(rows.knot, rows.normal)):
        key = (j, round(float(n[0]), 6), round(float(n[1]), 6))
        if key not in strongest or rows.bound[r] > rows.bound[strongest[key]]:
            strongest[key] = r
    if len(strongest) < len(rows):
        keep = sorted(strongest.values())
        compact = _Rows([rows.knot[r] for r in keep], [rows.normal[r] for r in keep], [rows.bound[r] for r in keep], [rows.owner[r] for r in keep])
        deviation, _ = _solve_deviation(knots, compact, settings, fixed)
        for r, (j, n) in enumerate(zip(rows.knot, rows.normal)):
            shortfall[r] = max(rows.bound[r] - n @ (knots.base[j] + deviation[j]), 0.0)
        return deviation, shortfall
    reach = math.ceil(settings.ramp / settings.spacing)
    touched = np.zeros(M, bool)
    for j in rows.knot:
        touched[max(j - reach, 0) : j + reach + 1] = True
    free = touched.copy()
    free[:fixed] = False
    free[M - fixed :] = False
    edges = np.flatnonzero(np.diff(np.concatenate([[0], free.astype(int), [0]])))
    knot_rows = np.asarray(rows.knot)
    lateral = np.zeros(M)
    for a, b in zip(edges[::2], edges[1::2]):
        mine = np.nonzero((knot_rows >= a) & (knot_rows < b))[0]
        if mine.size:
            lateral[a:b], shortfall[mine] = _solve_window(knots, rows, mine, a, b, settings)
    deviation = lateral[:, None] * knots.normal
    # Rows on fixed knots cannot move: their shortfall is what they ask.
    for r, j in enumerate(rows.knot):
        if not free[j]:
            shortfall[r] = max(rows.bound[r] - rows.normal[r] @ (knots.base[j] + deviation[j]), 0.0)
    return deviation, shortfall


def _solve_window(knots: _Knots, rows: _Rows, mine: np.ndarray, a: int, b: int, settings: PassageSettings):
    """Lateral deviations d [b - a] of knots a..b-1 and the slack of the rows ``mine``."""
    n, m, h = b - a, mine.size, settings.spacing
    D2 = _difference(n, 2) / h**2  # the curvature a deviation adds
    D3 = _difference(n, 3) / h**3
    # J = sum of h (w0 d^2 + w2 (d'')^2 + w3 (d''')^2), plus the rows' slack, heavily priced.
    w0, w2, w3, price = 1e-4, 1.0, 4.0, 1e4
    H = h * (w0 * sparse.identity(n) + w2 * (D2.T @ D2) + w3 * (D3.T @ D3))
    P = sparse.block_diag([H, price * sparse.identity(m)], format="csc")
    q = np.concatenate([np.zeros(n), np.full(m, 10.0 * price)])
    # Rows: (n . N_j) d_j + slack >= b - n . B_j.
    j = np.asarray(rows.knot)[mine]
    normal = np.asarray(rows.normal)[mine]
    gain = np.einsum("ij,ij->i", normal, knots.normal[j])
    lower = np.asarray(rows.bound)[mine] - np.einsum("ij,ij->i", normal, knots.base[j])
    A_rows = sparse.hstack([sparse.csc_matrix((gain, (np.arange(m), j - a)), shape=(m, n)), sparse.identity(m)])
    # The curvature added, bounded; and never past the centre of the base path's own curve.
    A_kappa = sparse.hstack([D2, sparse.csc_matrix((D2.shape[0], m))])
    curvature = _knot_curvature(knots)[a:b]
    inside = np.abs(curvature) > 1e-6
    A_inside = sparse.hstack([sparse.diags(curvature, format="csr")[inside], sparse.csc_matrix((int(inside.sum()), m))])
    G = sparse.vstack([-A_rows, A_kappa, -A_kappa, A_inside], format="csc")
    limit = np.full(D2.shape[0], settings.added_curvature)
    h_vec = np.concatenate([-lower, limit, limit, np.full(int(inside.sum()), 0.5)])
    lb = np.concatenate([np.full(n, -np.inf), np.zeros(m)])
    qp = QP(P.toarray(), q, G.toarray(), np.full(G.shape[0], -np.inf), h_vec, lb, np.full(n + m, np.inf))
    try:
        x = solve(qp).x
    except SolverError:
        return np.zeros(n), np.full(m, np.inf)
    return x[:n], np.maximum(x[n:], 0.0)


def _knot_curvature(knots: _Knots) -> np.ndarray:
    """The base path's signed curvature at the knots (positive turning to starboard)."""
    heading = np.unwrap(np.arctan2(knots.tangent[:, 1], knots.tangent[:, 0]))
    return np.gradient(heading, knots.s)


def _in_narrows(path: Path, statics: np.ndarray, half: float, settings: PassageSettings) -> Path:
    """``path`` with its speed capped at ``narrows_speed`` in narrow water: where the water
    between the nearest static discs' edges to port and to starboard of its centre leaves
    less than ``narrows_spare`` beyond the transport's width and the margin on both sides
    (a gate, a channel; one disc passed close on open water is not narrow)."""
    statics = np.asarray(statics, float).reshape(-1, 3)
    if len(statics) < 2:
        return path
    rel = statics[None, :, :2] - path.position[:, None, :]  # [P, S, 2]
    edge = np.hypot(rel[..., 0], rel[..., 1]) - statics[None, :, 2]
    tangent = np.column_stack([np.cos(path.heading), np.sin(path.heading)])
    starboard = (tangent[:, None, 0] * rel[..., 1] - tangent[:, None, 1] * rel[..., 0]) > 0.0
    port_edge = np.where(starboard, np.inf, edge).min(axis=1)
    starboard_edge = np.where(starboard, edge, np.inf).min(axis=1)
    narrow = port_edge + starboard_edge - 2.0 * (half + settings.margin) < settings.narrows_spare
    if not narrow.any():
        return path
    return replace(path, speed_cap=np.where(narrow, settings.narrows_speed, np.inf))


def _deformed_path(knots: _Knots, deviation: np.ndarray, base: Path, resolution: float) -> Path:
    """The path through the moved knots to the goal (``base`` itself when nothing moved)."""
    if not np.any(deviation):
        return base
    return _through(knots.base + deviation, base.heading[0], base.heading[-1], resolution, end=base.position[-1])


def _through(points: np.ndarray, first_heading: float, last_heading: float | None, resolution: float, end=None) -> Path:
    """The path through ``points`` [K, 2]: heading by differences (the given ones at the ends;
    ``last_heading`` None: the last segment's), curvature by the heading's differences."""
    step = np.diff(points, axis=0)
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    knot_heading = np.concatenate([[first_heading], 0.5 * (heading[1:] + heading[:-1]), [heading[-1] if last_heading is None else last_heading]])
    curvature = np.diff(knot_heading) / np.maximum(np.hypot(step[:, 0], step[:, 1]), 1e-9)
    return path_from_polyline(points, knot_heading, curvature, resolution, end=end)


# ---------------------------------------------------------------------------------
# When: the time law against the moving obstacles


@dataclass
class _Meeting:
    """Where (path arc lengths) and when the transport would be too close to a moving vessel."""

    obstacle: int
    s: np.ndarray
    t: np.ndarray


class _Traffic:
    """The moving obstacles, and whether the transport at arc length s and time t is clear of them."""

    def __init__(self, movings, path: Path, footprint: Footprint, settings: PassageSettings) -> None:
        self.movings = list(movings)
        self.path = path
        self.footprint = footprint
        self.settings = settings
        self.safety = footprint.safeties + settings.moving_margin

    def points(self, s: np.ndarray) -> np.ndarray:
        position = np.column_stack([np.interp(s, self.path.s, self.path.position[:, 0]), np.interp(s, self.path.s, self.path.position[:, 1])])
        return self.footprint.points(position, np.interp(s, self.path.s, self.path.heading))

    def starboard_crosser(self, i: int, s: float) -> bool:
        """Whether vessel ``i`` crosses the path at ``s`` from starboard (the transport gives way, rule 15)."""
        o = self.movings[i]
        heading = float(np.interp(s, self.path.s, self.path.heading))
        tangent = np.array([math.cos(heading), math.sin(heading)])
        direction = (np.asarray(o.end, float) - np.asarray(o.start, float)) / o.length
        angle = math.degrees(math.acos(np.clip(direction @ tangent, -1.0, 1.0)))
        if angle < 30.0 or angle > 180.0 - self.settings.head_on_angle:
            return False
        return float(direction @ starboard_of(tangent)) < 0.0  # heading to port: it comes from starboard

    def along_track(self, i: int) -> bool:
        """Whether vessel ``i`` sails along the route where it meets it (head-on or overtaking): waiting does not avoid it."""
        s = self.crossing_s(i)
        return s is not None and (self.head_on(i, s) or self.overtaking(i, s))

    def overtaking(self, i: int, s: float) -> bool:
        o = self.movings[i]
        heading = float(np.interp(s, self.path.s, self.path.heading))
        direction = (np.asarray(o.end, float) - np.asarray(o.start, float)) / o.length
        return float(direction @ np.array([math.cos(heading), math.sin(heading)])) > math.cos(math.radians(self.settings.head_on_angle))

    def head_on(self, i: int, s: float) -> bool:
        o = self.movings[i]
        heading = float(np.interp(s, self.path.s, self.path.heading))
        direction = (np.asarray(o.end, float) - np.asarray(o.start, float)) / o.length
        return float(direction @ np.array([math.cos(heading), math.sin(heading)])) < -math.cos(math.radians(self.settings.head_on_angle))

    def blocking_one(self, i: int, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """[K]: whether the transport at arc lengths ``s`` [K] at times ``t`` [K] is too close to vessel ``i`` (with the margins)."""
        o = self.movings[i]
        pts = self.points(s)  # [K, 1 + N, 2]
        tm = self.settings.time_margin
        near = np.zeros(s.shape, bool)
        for shift in (-tm, -0.5 * tm, 0.0, 0.5 * tm, tm):
            c = o.position(t + shift)  # [K, 2]
            d = np.hypot(*(pts - c[:, None, :]).transpose(2, 0, 1)) - o.radius  # [K, 1 + N]
            near |= np.any(d < self.safety[None, :], axis=1)
        # Rule 15: off a starboard crosser's track from give_way_lead before it arrives there.
        if self.settings.give_way_lead > 0:
            near |= self._ahead_of_bow(i, pts, t)
        near |= self._in_bow_box(i, pts, t)
        return near

    def _in_bow_box(self, i: int, pts: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Whether the transport is on vessel i's track just ahead of its bow while it sails, any vessel, any side.

        The controllers' half-planes against a moving vessel never point ahead of it
        (``cfot.optim.avoidance.moving_halfplanes``): within ``moving_reach`` of its
        clearance (or the distance it sails in ``bow_time``, if less), a vessel ahead of
        its bow must stay on its side of the track, so a
        transport planned to cross there is stopped on the track by its own MPC and run
        down. The passage keeps the whole formation out of that box: each point off the
        track by the vessel's radius and the point's safety distance (with the margin),
        or farther ahead than that plus ``_bow_reach``, with ``time_margin`` either way.
        """
        o = self.movings[i]
        tm = self.settings.time_margin
        start, direction = np.asarray(o.start, float), (np.asarray(o.end, float) - np.asarray(o.start, float)) / o.length
        rel = pts - start  # [K, 1 + N, 2]
        along = rel @ direction
        across = np.abs(rel @ np.array([-direction[1], direction[0]]))
        width = o.radius + self.safety[None, :]
        sailing = ((t + tm >= o.depart) & (t - tm < o.arrival))[:, None]
        early = np.clip((t + tm - o.depart) * o.speed, 0.0, o.length)[:, None]  # as far along as it can be
        late = np.clip((t - tm - o.depart) * o.speed, 0.0, o.length)[:, None]  # as far back
        box = (across < width) & (along > late) & (along < early + width + _bow_reach(o, self.settings)) & (along < o.length + width)
        return np.any(box & sailing, axis=1)

    def _ahead_of_bow(self, i: int, pts: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Whether the transport is on vessel i's track where it will be within give_way_lead seconds (crossing from starboard only)."""
        o = self.movings[i]
        start, direction = np.asarray(o.start, float), (np.asarray(o.end, float) - np.asarray(o.start, float)) / o.length
        rel = pts - start  # [K, 1 + N, 2]
        along = rel @ direction  # distance along its track
        across = np.abs(rel @ np.array([-direction[1], direction[0]]))
        width = o.radius + self.safety[None, :]
        on_track = (across < width) & (along > -width) & (along < o.length + width)
        travelled = np.clip((t - o.depart) * o.speed, 0.0, o.length)[:, None]
        ahead = (along > travelled) & (along - travelled < self.settings.give_way_lead * o.speed)
        hit = np.any(on_track & ahead, axis=1)
        if not hit.any():
            return hit
        return hit & self._starboard_mask(i, pts)

    def _starboard_mask(self, i: int, pts: np.ndarray) -> np.ndarray:
        # The rule is decided where the vessel's track crosses the path.
        crossing = self.crossing_s(i)
        return np.full(pts.shape[0], crossing is not None and self.starboard_crosser(i, crossing))

    def crossing_s(self, i: int) -> float | None:
        """The arc length where vessel i's track comes nearest the path (None if it never comes within its clearance)."""
        if not hasattr(self, "_crossing"):
            self._crossing = {}
        if i not in self._crossing:
            o = self.movings[i]
            track = o.position(np.linspace(o.depart, o.arrival, 200))
            d = np.hypot(*(self.path.position[::10, None, :] - track[None]).transpose(2, 0, 1))
            k = np.unravel_index(np.argmin(d), d.shape)
            self._crossing[i] = float(self.path.s[::10][k[0]]) if d[k] < o.radius + self.footprint.half_width + 10.0 else None
        return self._crossing[i]


def _bow_reach(o, settings: PassageSettings) -> float:
    """How far beyond its clearance ahead of vessel ``o``'s bow its track is kept off: ``bow_reach``,
    or as far as it sails in ``bow_time`` if less (the controllers' rule, ``moving_halfplanes``)."""
    return min(settings.bow_reach, o.speed * settings.bow_time)


def _time_law(path: Path, speed: float, dt: float, settings: ReferenceSettings, traffic: _Grid, ps: PassageSettings):
    """Arc length and speed at t = k dt, giving way (what it could not keep clear of is judged after, by ``_meetings``).

    At each sub-step, the largest of a few accelerations whose state can still brake to
    rest and wait there clear of every vessel. Where none can, the transport runs on at
    full acceleration for the shortest time after which it can brake and wait clear with
    the margins, if some run does that. Where none does and braking would be run over on
    the vessels' clearances themselves (``_Grid.close``: a vessel whose track runs through
    where it would wait), the shortest such run judged on those clearances, else also
    above the route's speed, up to ``ps.escape_speed``, slowing back to the route's speed
    at the reference's deceleration. Where even that finds no way, it runs on if that comes
    less near the vessels (``_Grid.worst_going``) than braking and waiting does: trapped on a
    vessel's track, standing still is the worst choice. Otherwise it brakes, as hard as the
    reference may: the margins are eaten into, the clearances kept."""
    v_limit = speed_limit(path, speed, settings)
    v_escape = speed_limit(path, max(ps.escape_speed, speed), settings)
    a_up, a_down = settings.max_acceleration, settings.max_deceleration
    h = dt / ps.substeps
    candidates = (a_up, 0.5 * a_up, 0.0, -0.5 * a_down, -a_down)
    s, v, t = 0.0, 0.0, 0.0
    samples_s, samples_u = [0.0], [0.0]
    total = path.length
    escape_until = -math.inf  # running on at full acceleration, out of a vessel's way, until then
    fast_until = -math.inf  # ... and above the route's speed
    next_search = 0.0
    least_until = -math.inf  # running on, trapped, because that comes less near than waiting

    def cap(at: float) -> float:
        limit = float(np.interp(at, path.s, v_limit))
        if t < fast_until:
            limit = float(np.interp(at, path.s, v_escape))
        elif v > limit + 1e-3 * a_up:  # after a run above the route's speed: back to it at the reference's deceleration
            limit = min(float(np.interp(at, path.s, v_escape)), max(limit, v - a_down * h))
        return limit + 1e-3 * a_up

    for k in range(1, int(traffic.limit / h) + 1):
        chosen = None
        for a in candidates:
            v1 = max(v + a * h, 0.0)
            s1 = s + 0.5 * (v + v1) * h
            v1 = min(v1, cap(s1))
            s1 = min(s + 0.5 * (v + v1) * h, total)
            if traffic.safe(s1, v1, t + h, a_down):
                chosen = (s1, v1)
                break
        if chosen is None and t >= escape_until and t >= next_search:
            next_search = t + dt  # (a way out looked for at most once a sample)
            run = traffic.escape(s, v, t, path, v_limit, a_up, a_down)
            run_over = run is None and not traffic.close().safe(s, v, t, a_down)
            if run_over:
                # Braking here is run over on the clearances themselves, not only within the margins.
                run = traffic.close().escape(s, v, t, path, v_limit, a_up, a_down)
                if run is None and ps.escape_speed > speed:
                    run = traffic.close().escape(s, v, t, path, v_escape, a_up, a_down)
                    if run is not None:
                        fast_until = t + run
            if run is not None:
                escape_until = t + run
            elif run_over and traffic.worst_going(s, v, t, path, v_limit, a_up) > traffic.worst_waiting(s, v, t, a_down):
                # Trapped: every way is run over on the clearances. Go on if that comes less near
                # than braking and waiting (a vessel from astern along the track the transport stands on).
                least_until = t + dt
        if chosen is None and (t < escape_until or t < least_until or traffic.clear_going(s, v, t, path, v_limit, a_up)):
            # Waiting here would be run over, going on at full speed is not: go (out of the vessel's way).
            v1 = min(v + a_up * h, cap(s + v * h))
            chosen = (min(s + 0.5 * (v + v1) * h, total), v1)
        if chosen is None:  # nothing keeps clear: brake as hard as the reference may
            v1 = min(max(v - a_down * h, 0.0), cap(s))
            chosen = (min(s + 0.5 * (v + v1) * h, total), v1)
        s, v = chosen
        t += h
        if total - s < 0.005:  # at the end: at rest there (the limit is 0 on the last point)
            s, v = total, 0.0
        if k % ps.substeps == 0:
            samples_s.append(s)
            samples_u.append(v)
            if s >= total:
                break
    s_t, u = np.array(samples_s), np.array(samples_u)
    s_t[-1], u[-1] = total, 0.0
    return s_t, u


class _Grid:
    """Whether the transport at arc length s at time t is clear of the traffic, looked up on a grid.

    Cells of ``ds`` by ``dt`` over each vessel's reach of the path and time of moving
    (with the margins); a cell is blocked if the vessel is too close at its centre or
    either neighbour's, so that a lookup between centres errs on the side of caution.
    """

    ds = 0.1  # m
    dt = 0.5  # s

    def __init__(self, traffic: _Traffic, vessels, limit: float, waiting: frozenset[int] = frozenset()) -> None:
        self.traffic = traffic
        self.limit = limit
        self.vessels = list(vessels)
        self.waiting = waiting  # vessels judged from t = 0, where they wait too (not only while they sail)
        self.blocks = []  # (vessel, s0, t0, blocked [S, T])
        self._last: list[np.ndarray] | None = None  # per block, the latest blocked time at each s (``last_blocked``)
        self._close: _Grid | None = None  # the same vessels judged on their clearances alone (``close``)
        self._limits: dict = {}  # the speed limit last escaped with, as a list (``escape``)
        ps = traffic.settings
        path = traffic.path
        for i in vessels:
            o = traffic.movings[i]
            reach = o.radius + float(np.max(traffic.safety)) + traffic.footprint.half_width + float(np.max(np.abs(traffic.footprint.offsets), initial=0.0)) + 1.0
            track = o.position(np.linspace(o.depart, o.arrival, max(int(o.length / 0.5), 2)))
            coarse = path.position[::20]
            near = np.min(np.hypot(*(coarse[:, None, :] - track[None]).transpose(2, 0, 1)), axis=1) < reach + 0.5
            if not near.any():
                continue
            s_near = path.s[::20][near]
            s0, s1 = max(float(s_near.min()) - 1.0, 0.0), min(float(s_near.max()) + 1.0, path.length)
            t0 = 0.0 if i in waiting else max(o.depart - ps.time_margin - ps.give_way_lead - 1.0, 0.0)
            t1 = o.arrival + ps.time_margin + 1.0
            S = np.arange(s0, s1 + self.ds, self.ds)
            T = np.arange(t0, t1 + self.dt, self.dt)
            ss, tt = np.meshgrid(S, T, indexing="ij")
            hit = traffic.blocking_one(i, ss.ravel(), tt.ravel()).reshape(ss.shape)
            grown = hit.copy()
            grown[1:] |= hit[:-1]
            grown[:-1] |= hit[1:]
            grown[:, 1:] |= grown[:, :-1].copy()
            grown[:, :-1] |= grown[:, 1:].copy()
            self.blocks.append((i, s0, t0, grown))

    def blocking(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """[K]: the vessel too close at each (s, t), or -1."""
        s, t = np.asarray(s, float), np.asarray(t, float)
        out = np.full(s.shape, -1)
        for i, s0, t0, grid in self.blocks:
            a = np.rint((s - s0) / self.ds).astype(int)
            b = np.rint((t - t0) / self.dt).astype(int)
            inside = (a >= 0) & (a < grid.shape[0]) & (b >= 0) & (b < grid.shape[1])
            hit = np.zeros(s.shape, bool)
            hit[inside] = grid[a[inside], b[inside]]
            out = np.where((out < 0) & hit, i, out)
        return out

    def blocked(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.blocking(s, t) >= 0

    def _end(self) -> float:
        """When the last vessel's block of the grid ends (there are blocks)."""
        return max(t0 + grid.shape[1] * self.dt for _, _, t0, grid in self.blocks)

    def last_blocked(self, s: np.ndarray) -> np.ndarray:
        """[K]: the latest time at which some vessel is too close to the transport at arc length ``s`` [K] (-inf if never)."""
        s = np.asarray(s, float)
        out = np.full(s.shape, -np.inf)
        if self._last is None:
            self._last = [np.where(grid.any(axis=1), t0 + (grid.shape[1] - 1 - np.argmax(grid[:, ::-1], axis=1)) * self.dt, -np.inf) for _, _, t0, grid in self.blocks]
        for (_, s0, _, grid), last in zip(self.blocks, self._last):
            a = np.rint((s - s0) / self.ds).astype(int)
            inside = (a >= 0) & (a < grid.shape[0])
            out[inside] = np.maximum(out[inside], last[a[inside]])
        return out

    def _going(self, s: float, v: float, t: float, path: Path, v_limit: np.ndarray, a_up: float) -> tuple[np.ndarray, np.ndarray]:
        """The arc lengths and times (every ``dt`` until every vessel has gone) of the transport at
        (s, v) at t speeding up as fast as the reference may, then keeping to the speed limit."""
        times = np.arange(t, self._end() + self.dt, self.dt)
        ss, vv = np.empty(times.shape), v
        position = s
        for k in range(len(times)):
            ss[k] = position
            vv = min(vv + a_up * self.dt, float(np.interp(position, path.s, v_limit)) + 1e-3)
            position = min(position + vv * self.dt, path.length)
        return ss, times

    def clear_going(self, s: float, v: float, t: float, path: Path, v_limit: np.ndarray, a_up: float) -> bool:
        """Whether from (s, v) at t the transport, speeding up as fast as the reference may, stays clear of every vessel until all have gone."""
        if not self.blocks:
            return True
        return not bool(np.any(self.blocked(*self._going(s, v, t, path, v_limit, a_up))))

    def _worst(self, s: np.ndarray, t: np.ndarray) -> float:
        """The least clearance (m, beyond each point's safety distance, no margins; negative inside)
        of the transport at arc lengths ``s`` [K] at times ``t`` [K] from the grid's vessels."""
        vessels = [self.traffic.movings[i] for i in self.vessels]
        return _least_clearance(self.traffic.points(s), t, vessels, self.traffic.footprint)

    def worst_going(self, s: float, v: float, t: float, path: Path, v_limit: np.ndarray, a_up: float) -> float:
        """``_worst`` of running on from (s, v) at t as ``clear_going`` does."""
        return self._worst(*self._going(s, v, t, path, v_limit, a_up)) if self.blocks else math.inf

    def worst_waiting(self, s: float, v: float, t: float, a_down: float) -> float:
        """``_worst`` of braking from (s, v) at t as hard as the reference may and waiting there until every vessel has gone."""
        if not self.blocks:
            return math.inf
        end = max(self._end(), t + v / a_down)
        times = np.arange(t, end + self.dt, self.dt)
        tb = np.minimum(times - t, v / a_down)
        return self._worst(np.minimum(s + v * tb - 0.5 * a_down * tb**2, self.traffic.path.length), times)

    def close(self) -> _Grid:
        """The same vessels judged on their clearances with half the moving margin, no time margin, no
        bow reach and no give-way lead: the least the transport must keep, for a way out where the
        margins leave none."""
        if self._close is None:
            ps = replace(self.traffic.settings, moving_margin=0.5 * self.traffic.settings.moving_margin, time_margin=0.0, give_way_lead=0.0, bow_reach=0.0)
            self._close = _Grid(_Traffic(self.traffic.movings, self.traffic.path, self.traffic.footprint, ps), self.vessels, self.limit, self.waiting)
        return self._close

    def escape(self, s: float, v: float, t: float, path: Path, v_limit: np.ndarray, a_up: float, a_down: float, longest: float = 120.0) -> float | None:
        """The shortest time (s, at most ``longest``) for which the transport at (s, v) at t, speeding
        up as fast as the reference may, then braking to rest and waiting there, stays clear of every
        vessel until all have gone; None if none does. Where waiting here would be run over (a vessel
        whose track runs through the place the transport stands in), this is the way out: on to the
        nearest place along the path that the vessels pass clear of."""
        if not self.blocks:
            return 0.0
        end = self._end()
        step = 0.5 * min(self.dt, self.ds / max(float(np.max(v_limit)), 1e-9))  # no cell skipped in s or t
        times = np.arange(0.0, min(longest, end - t) + step, step)
        go_s, go_v = np.empty(times.shape), np.empty(times.shape)
        position, speed = s, v
        key = id(v_limit)
        if key not in self._limits:
            self._limits = {key: (v_limit, v_limit.tolist())}  # (the array kept, so that its id is not reused)
        limit, spacing, length = self._limits[key][1], float(path.s[1] - path.s[0]), float(path.length)  # the dense path's even spacing
        for k in range(len(times)):
            go_s[k], go_v[k] = position, speed
            speed = min(speed + a_up * step, limit[min(int(position / spacing + 0.5), len(limit) - 1)] + 1e-3)
            position = min(position + speed * step, length)
        blocked_going = self.blocked(go_s, t + times)
        # Where each run would come to rest and when: a run that rests where a vessel passes later is out.
        rest_s = np.minimum(go_s + go_v**2 / (2.0 * a_down), path.length)
        rest_t = t + times + go_v / a_down
        hopeless = self.last_blocked(rest_s) >= rest_t + self.dt
        for k in range(1, len(times)):
            if blocked_going[k]:
                return None  # running on meets a vessel before any stop does not
            if hopeless[k]:
                continue
            if self._rests_clear(go_s[k], go_v[k], t + times[k], a_down, step, end, length):
                return float(times[k])
        return None

    def safe(self, s: float, v: float, t: float, a_down: float) -> bool:
        """Whether from (s, v) at t the transport can brake to rest and wait there, clear of every vessel."""
        if not self.blocks:
            return True
        step = min(self.dt, self.ds / max(v, 1e-9))  # no cell skipped in s or t
        end = self._end()
        return self._rests_clear(s, v, t, a_down, step, end, float(self.traffic.path.length))

    def _rests_clear(self, s: float, v: float, t: float, a_down: float, step: float, end: float, length: float) -> bool:
        """Whether braking from (s, v) at t (sampled every ``step`` s) and then waiting at rest until
        ``end``, on a path ``length`` m long, meets no blocked cell."""
        stop_time = v / a_down
        tb = np.arange(0.0, stop_time + step, step)
        tb[-1] = min(tb[-1], stop_time)
        sb = np.minimum(s + v * tb - 0.5 * a_down * tb**2, length)
        times = t + tb
        if end > times[-1]:
            wait = np.arange(times[-1] + self.dt, end + self.dt, self.dt)
            sb = np.concatenate([sb, np.full(wait.shape, sb[-1])])
            times = np.concatenate([times, wait])
        return not bool(np.any(self.blocked(sb, times)))


def _nominal_meetings(reference: Reference, path: Path, traffic: _Grid) -> bool:
    """Whether the transport on ``reference`` comes too close to a vessel on the grid."""
    if not traffic.blocks:
        return False
    s_t, t = _samples(reference, path, traffic.traffic.movings)
    return bool(np.any(traffic.blocked(s_t, t)))


def _samples(reference: Reference, path: Path, movings) -> tuple[np.ndarray, np.ndarray]:
    """The arc length and time of each reference sample, and then of the transport at rest at the
    goal until every vessel has arrived (and a minute more): a vessel that sails through the goal
    after the transport has arrived meets it there."""
    s_t, t = _arc_of(reference, path), reference.t
    end = max((o.arrival for o in movings), default=0.0) + 60.0
    if end > t[-1]:
        step = float(t[1] - t[0]) if len(t) > 1 else 1.0
        after = np.arange(t[-1] + step, end + step, step)
        s_t, t = np.concatenate([s_t, np.full(after.shape, s_t[-1])]), np.concatenate([t, after])
    return s_t, t


def _arc_of(reference: Reference, path: Path) -> np.ndarray:
    """The arc length of each reference sample on ``path``: the samples lie on it in order, at most
    a metre apart, so the chords add up to the arc (to well under a millimetre at the paths' curvatures)."""
    step = np.hypot(*np.diff(reference.position, axis=0).T)
    return np.minimum(np.concatenate([[0.0], np.cumsum(step)]), path.length)


# ---------------------------------------------------------------------------------
# The passage


def _discs(statics: np.ndarray, movings) -> list[Disc]:
    """The static obstacles, and where moving ones wait and rest, as discs."""
    out = [Disc(f"static_obstacles[{i}]", np.asarray(row[:2], float), float(row[2])) for i, row in enumerate(np.asarray(statics, float).reshape(-1, 3))]
    for i, o in enumerate(movings):
        out.append(Disc(f"moving_obstacles[{i}] (where it stays)", np.asarray(o.end, float), float(o.radius), vessel=i))
        if o.depart > 0.0:
            out.append(Disc(f"moving_obstacles[{i}] (where it waits)", np.asarray(o.start, float), float(o.radius), vessel=i, waiting=True))
    return out


def _waiting_relevant(disc: Disc, movings, reference: Reference, half_width: float) -> bool:
    """A vessel's waiting place matters only if the transport may pass it before the vessel
    leaves, its resting place only if after it arrives (on the nominal timing, with a minute's slack)."""
    if disc.vessel is None:
        return True
    o = movings[disc.vessel]
    d = np.hypot(*(reference.position - disc.centre).T)
    near = d < disc.radius + half_width + 3.0
    if disc.waiting:
        return bool(np.any(near & (reference.t <= o.depart + 60.0)))
    return bool(np.any(near & (reference.t >= o.arrival - 60.0))) or bool(near[-1])


def plan_passage(
    base: Path,
    speed: float,
    dt: float,
    statics: np.ndarray,
    movings,
    footprint: Footprint,
    reference_settings: ReferenceSettings = ReferenceSettings(),
    settings: PassageSettings = PassageSettings(),
) -> Passage:
    """The reference along ``base`` made safe against the static discs ``statics`` [S, 3]
    (north, east, radius) and the moving obstacles ``movings`` (see the module docstring).

    A vessel met along the route is stepped aside of away from it, knot by knot, or to
    starboard of it head-on; where that leaves a meeting (a vessel that drifts across the
    route as it overtakes, one that passes a corner the route turns at), each side is tried
    for each such vessel and the passage with the fewest meetings kept.
    """
    movings = list(movings)
    passage, meetings = _plan_passage(base, speed, dt, statics, movings, footprint, reference_settings, settings, {})
    if passage.held_reason:
        passage = _held_by_traffic(passage, base, speed, dt, statics, movings, footprint, reference_settings, settings)
        meetings = passage.meetings
    along = [i for i in range(len(movings)) if _Traffic(movings, base, footprint, settings).along_track(i)]
    if (meetings == 0 and not passage.held_reason) or not along:
        return passage
    best = (meetings, bool(passage.held_reason))
    for i in along:
        for side in (1.0, -1.0):
            sides = {i: side}
            trial, count = _plan_passage(base, speed, dt, statics, movings, footprint, reference_settings, settings, sides)
            if (count, bool(trial.held_reason)) < best:
                passage, best = trial, (count, bool(trial.held_reason))
            if best == (0, False):
                return passage
    return passage


def _vessel_of(key: str) -> int:
    """The moving obstacle's index in a disc's or a row's name: ``moving_obstacles[i]...``."""
    return int(key.split("[", 1)[1].split("]", 1)[0])


def _held_by_traffic(held: Passage, base, speed, dt, statics, movings, footprint, reference_settings, settings) -> Passage:
    """Where stepping aside of the vessels (and of where they wait) leaves no way past the static
    discs, the passage that gives way to them by its timing alone: waiting before the narrows
    until they have passed (a narrow channel is not entered to meet a vessel there, COLREG rule 9),
    if it then passes, meeting no more of them than the held one; otherwise ``held``."""
    vessels = frozenset(_vessel_of(k) for k in held.detours + held.blocked_by if k.startswith("moving_obstacles["))
    if not vessels:
        return held
    trial, _ = _plan_passage(base, speed, dt, statics, movings, footprint, reference_settings, settings, {}, timed=vessels)
    if trial.held_reason or trial.meetings > held.meetings:
        return held
    trial.give_way = trial.give_way + [f"passes {', '.join(f'moving_obstacles[{i}]' for i in sorted(vessels))} by its timing alone: "
                                       f"stepping aside of it left no way past ({held.held_reason})"]
    return trial


def _plan_passage(base, speed, dt, statics, movings, footprint, reference_settings, settings, sides: dict[int, float], timed: frozenset[int] = frozenset()) -> tuple[Passage, int]:
    """``plan_passage`` with the sides given in ``sides`` (vessel: +1 to starboard of it, -1 to port) for vessels met
    along the route, and the vessels in ``timed`` given way to by the timing alone (no step aside of them, nor of
    where they wait: the time law waits for them from t = 0); with the number of reference samples at which some
    vessel is still met (judged leniently)."""
    knots = _Knots.of(base, settings.spacing)
    fixed = 2
    nominal = timed_reference(base, speed, dt, reference_settings)
    every_disc = [d for d in _discs(statics, movings) if not (d.waiting and d.vessel in timed)]
    discs = [d for d in every_disc if _waiting_relevant(d, movings, nominal, footprint.half_width)]
    half = footprint.half_width
    base_traffic = _Traffic(movings, base, footprint, settings)
    along = [i for i in range(len(movings)) if i not in timed and base_traffic.along_track(i)]
    crossing = [i for i in range(len(movings)) if i not in along]
    extra = _Rows()  # half-planes against vessels met along the route, from where they are when the transport is there
    passage = Passage(reference=nominal)
    reference, held = nominal, ""
    flipped: set[str] = set()
    for _ in range(settings.iterations):
        deviation, rows, bad = _deviate(knots, discs, half, extra, flipped, settings, fixed)
        # Blocked: the discs there passed on their other side, while that takes the block further on.
        tried = set()
        while bad is not None:
            owners = frozenset(d.key for d in discs if _disc_blocks(knots, deviation, d, half, settings.margin - 0.02, bad))
            if not owners or owners in tried:
                break
            tried.add(owners)
            attempt = flipped ^ set(owners)
            d2, r2, b2 = _deviate(knots, discs, half, extra, attempt, settings, fixed)
            if b2 is not None and b2 <= bad:
                break
            flipped, deviation, rows, bad = attempt, d2, r2, b2
        held = ""
        if bad is not None:
            stop = _stop_knot(knots, deviation, discs, footprint, bad, settings)
            owners = sorted({d.key for d in discs if _disc_blocks(knots, deviation, d, half, settings.margin - 0.02, bad)})
            room = _room(knots.base[bad], knots.normal[bad], discs)
            held = (
                f"no passage near ({knots.base[bad][0]:.1f}, {knots.base[bad][1]:.1f}) by {', '.join(owners) or 'the obstacles'}: "
                f"{room} the transport needs {2 * half:.2f} m plus {2 * settings.margin:.2f} m of margin; held {knots.s[bad] - knots.s[stop]:.1f} m before it"
            )
            path = _through(knots.base[: stop + 1] + deviation[: stop + 1], base.heading[0], None, reference_settings.resolution)
            passage.blocked_at, passage.blocked_by = float(knots.s[bad]), owners
        else:
            path = _deformed_path(knots, deviation, base, reference_settings.resolution)
            passage.blocked_at, passage.blocked_by = None, []
        passage.detours = sorted({rows.owner[r] for r in range(len(rows)) if abs(deviation[rows.knot[r]]).max() > 1e-3})
        path = _in_narrows(path, statics, half, settings)
        traffic = _Traffic(movings, path, footprint, settings)
        grid = _Grid(traffic, crossing, limit=4 * 3600.0, waiting=timed)
        reference = timed_reference(path, speed, dt, reference_settings)
        passage.give_way = []
        if _nominal_meetings(reference, path, grid):
            s_t, u = _time_law(path, speed, dt, reference_settings, grid, settings)
            nominal_here = reference
            reference = reference_along(path, s_t, u, dt)
            passage.give_way = _give_way_notes(reference, nominal_here.duration)
        # The vessels met along the route: where they are while the transport is there.
        # A vessel's waiting or resting place that the timing given way with now passes while it is there.
        kept = {d.key for d in discs}
        later = [d for d in every_disc if d.key not in kept and _waiting_relevant(d, movings, reference, half)]
        if later and not held:
            discs += later
            continue
        met = _meetings(reference, path, traffic, along)
        if not met or held or not _add_along_rows(knots, deviation, reference, path, traffic, met, half, settings, extra, sides):
            break
    # What is left, judged with half the margins and no time margin: for the MPCs' half-planes to keep.
    lenient = _Traffic(movings, path, footprint, replace(settings, moving_margin=0.5 * settings.moving_margin, time_margin=0.0, give_way_lead=0.0))
    if not held and along:
        # A vessel met along the route that the path could not step aside of (its track through the
        # goal, or the water too narrow): the time law waits for it too, where that leaves less unresolved.
        left = sorted(_meetings(reference, path, traffic, along))
        if left:
            grid = _Grid(traffic, crossing + left, limit=4 * 3600.0, waiting=timed)
            s_t, u = _time_law(path, speed, dt, reference_settings, grid, settings)
            timed = reference_along(path, s_t, u, dt)
            if _meeting_count(timed, path, lenient) < _meeting_count(reference, path, lenient):
                passage.give_way = _give_way_notes(timed, timed_reference(path, speed, dt, reference_settings).duration)
                reference = timed
    traffic = lenient
    times = _met_times(reference, path, traffic, range(len(movings)))
    met = _spans(times)
    passage.unresolved = [
        f"moving_obstacles[{i}] comes within its clearance of the planned transport at {t0:.0f}-{t1:.0f} s; left to the MPCs"
        for i, (t0, t1) in met.items()
    ]
    passage.reference = reference
    passage.held_reason = held
    passage.meetings = sum(len(x) for x in times.values())
    if met:
        first = min(t0 for t0, _ in met.values())
        passage.first_meeting = float(np.interp(first, reference.t, _arc_of(reference, path)))
    return passage, passage.meetings


def _met_times(reference: Reference, path: Path, traffic: _Traffic, vessels) -> dict[int, np.ndarray]:
    """The vessels (of ``vessels``) too close to the transport on ``reference``, each with the times (of
    the samples checked) at which it is."""
    s_t, t = _samples(reference, path, traffic.movings)
    return {i: t[hit] for i in vessels if (hit := traffic.blocking_one(i, s_t, t)).any()}


def _meetings(reference: Reference, path: Path, traffic: _Traffic, vessels) -> dict[int, tuple[float, float]]:
    """The vessels too close to the transport on ``reference``, each with the first and last time it is."""
    return _spans(_met_times(reference, path, traffic, vessels))


def _spans(times: dict[int, np.ndarray]) -> dict[int, tuple[float, float]]:
    """Each vessel's first and last time of ``times`` (``_met_times``)."""
    return {i: (float(x.min()), float(x.max())) for i, x in times.items()}


def _meeting_count(reference: Reference, path: Path, traffic: _Traffic) -> int:
    """The reference samples at which the transport is too close to some vessel."""
    return sum(len(x) for x in _met_times(reference, path, traffic, range(len(traffic.movings))).values())


def _add_along_rows(knots, deviation, reference: Reference, path: Path, traffic: _Traffic, met, half, settings: PassageSettings, extra: _Rows, sides: dict[int, float] = {}) -> bool:
    """Half-planes stepping the path aside of each vessel met along the route, where it is while the transport is near it:
    to starboard of a vessel met head-on (port to port, rule 14), away from one overtaking."""
    points = knots.base + deviation
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])  # the knots' arc length on the path
    s_t = _arc_of(reference, path)
    knot_time = np.interp(arc, s_t, reference.t)  # when the transport is at each knot (first time)
    added = False
    for i in met:
        o = traffic.movings[i]
        clearance = o.radius + half + settings.moving_margin
        head_on = traffic.head_on(i, float(np.interp(met[i][0], reference.t, s_t)))
        for shift in np.linspace(-settings.time_margin, settings.time_margin, 5):
            c = o.position(knot_time + shift)  # [M, 2]
            rel = c - knots.base
            lon = np.einsum("ij,ij->i", rel, knots.tangent)
            lat = np.einsum("ij,ij->i", rel, knots.normal)
            ahead = np.einsum("ij,ij->i", knots.base - c, o.velocity(knot_time + shift)) / o.speed  # how far ahead of its bow, while it sails
            bow = (ahead > 0.0) & (ahead <= clearance + _bow_reach(o, settings) + 2.0)
            near = np.nonzero(((np.abs(lon) <= clearance + 2.0) | bow) & (np.abs(lat) < clearance + 2.0))[0]
            for j in near:
                side = sides.get(i, 1.0 if head_on else (-1.0 if lat[j] > 0 else 1.0))
                n = side * knots.normal[j]
                extra.add(j, n, n @ c[j] + clearance, f"moving_obstacles[{i}]")
                added = True
    return added


def _give_way_notes(reference: Reference, nominal_duration: float) -> list[str]:
    late = reference.duration - nominal_duration
    if late <= 0.5:
        return []
    slow = reference.velocity[:, 0] < 0.02
    waits = int(np.count_nonzero(slow[1:-1]))
    return [f"gives way to crossing traffic: {late:.0f} s later than the nominal timing, {waits} s at under 0.02 m/s"]


def _deviate(knots: _Knots, discs: list[Disc], half: float, extra: _Rows, flipped: set[str], settings: PassageSettings, fixed: int):
    """The deviation clearing the discs (those in ``flipped`` passed on their other side) and
    the half-planes in ``extra``, re-linearised a few rounds; its rows; the first knot it leaves blocked (or None)."""
    deviation = np.zeros((len(knots), 2))
    for _round in range(settings.rounds):
        rows = _Rows()
        _static_rows(knots, discs, half, settings.margin, deviation, rows, flipped)
        for j, n, b, o in zip(extra.knot, extra.normal, extra.bound, extra.owner):
            rows.add(j, n, b, o)
        deviation, shortfall = _solve_deviation(knots, rows, settings, fixed)
        if _clears(knots, deviation, discs, half, settings.margin - 0.01) and not np.any(shortfall > 0.01):
            break
    return deviation, rows, _first_blocked_knot(knots, deviation, discs, half, settings.margin - 0.02)


def _clears(knots: _Knots, deviation: np.ndarray, discs: list[Disc], half: float, margin: float) -> bool:
    return _first_blocked_knot(knots, deviation, discs, half, margin) is None


def _first_blocked_knot(knots: _Knots, deviation: np.ndarray, discs: list[Disc], half: float, margin: float) -> int | None:
    position = knots.base + deviation
    worst = None
    for d in discs:
        bad = np.nonzero(np.hypot(*(position - d.centre).T) < d.radius + half + margin)[0]
        if bad.size and (worst is None or bad[0] < worst):
            worst = int(bad[0])
    return worst


def _disc_blocks(knots, deviation, disc: Disc, half: float, margin: float, knot: int) -> bool:
    position = knots.base + deviation
    window = slice(max(knot - 40, 0), knot + 41)
    return bool(np.any(np.hypot(*(position[window] - disc.centre).T) < disc.radius + half + margin))


def _room(point: np.ndarray, normal: np.ndarray, discs: list[Disc]) -> str:
    """The water between the nearest discs either side of ``point`` across the route."""
    gaps = {}
    for d in discs:
        rel = d.centre - point
        if np.hypot(*rel) > d.radius + 15.0:
            continue
        side = 1 if rel @ normal > 0 else -1
        edge = abs(rel @ normal) - d.radius
        gaps[side] = min(gaps.get(side, np.inf), edge)
    if 1 in gaps and -1 in gaps:
        return f"{gaps[1] + gaps[-1]:.2f} m of water between their edges, where"
    return "no side on which to pass, where"


def _stop_knot(knots: _Knots, deviation: np.ndarray, discs: list[Disc], footprint: Footprint, bad: int, settings: PassageSettings) -> int:
    """The last knot before ``bad`` at which the whole transport, and the water it brakes into, is clear."""
    position = knots.base + deviation
    heading = np.arctan2(knots.tangent[:, 1], knots.tangent[:, 0])
    safety = footprint.safeties + settings.margin
    for j in range(bad, 0, -1):
        pts = footprint.points(position[j : j + 1], heading[j : j + 1])[0]
        ok = all(np.all(np.hypot(*(pts - d.centre).T) - d.radius >= safety) for d in discs)
        if ok:
            back = math.ceil(1.0 / settings.spacing)
            return max(j - back, 2)
    return 1  # none ahead is clear: held where it starts (a knot on, within the goal tolerance of it)




# ---------------------------------------------------------------------------------
# Round a cluster: the route itself re-planned through the free water


def plan_route(
    waypoints: np.ndarray,
    speed: float,
    dt: float,
    statics: np.ndarray,
    movings,
    footprint: Footprint,
    reference_settings: ReferenceSettings = ReferenceSettings(),
    settings: PassageSettings = PassageSettings(),
) -> Passage:
    """The passage along the route through ``waypoints`` [W, 2]; where static discs block it
    (discs too close to pass between, a disc the sideways deviation cannot clear near a corner,
    the start or the goal), the route round them through the free water instead.

    The stretch of route about the blocking cluster is replaced by the shortest way round it on
    a grid of the water, every cell of which keeps the transport's centre its half-width, the
    margin and ``reroute_spare`` off every disc's edge, shortened to the fewest straight legs
    that keep it; the new route is smoothed and planned again (the deviation, the time law).
    Kept if it is no longer blocked, or blocked by other discs (which the next round takes
    the route round); at most ``reroutes`` times.

    Where a vessel is still met within ``refuge_reach`` of the start, the route is planned
    again through each refuge (``refuge_ahead`` m along the first leg, ``refuge_aside`` m to
    either side) and the passage with the fewest meetings (then not held, then the
    shortest) is kept, naming its refuge in ``Passage.refuge``. The refuges astern of the
    start (negative ``refuge_ahead``) are tried only where the passage kept so far still
    brings the transport within a vessel's safety distance (judged without margins):
    campaign harbour 808000067, a vessel crossing 0.4 m ahead of the forward ASV's place
    at the start, is clear of it only astern.
    """
    movings = list(movings)
    waypoints = np.asarray(waypoints, float)
    statics = np.asarray(statics, float).reshape(-1, 3)
    passage = _plan_route(waypoints, speed, dt, statics, movings, footprint, reference_settings, settings)
    if passage.first_meeting is None or passage.first_meeting > settings.refuge_reach or not settings.refuge_ahead:
        return passage
    # Traffic through the start area: a vessel whose track runs through where the transport
    # starts, met before it can have gone far. The route first steps off its track to a refuge
    # beside the first leg, from which the vessel crosses the route ahead (given way to by the
    # time law) rather than running down it.
    first = waypoints[1] - waypoints[0]
    leg = float(np.hypot(*first))
    tangent = first / leg
    normal = np.array([-tangent[1], tangent[0]])  # to starboard
    best = (passage.meetings, bool(passage.held_reason), passage.reference.duration)
    # Astern of the start only where none ahead keeps the transport out of every vessel's
    # safety distance: the transport then starts facing away from its first leg.
    for aheads in ([a for a in settings.refuge_ahead if a >= 0], [a for a in settings.refuge_ahead if a < 0]):
        if not aheads or (aheads[0] < 0 and _least_moving_clearance(passage, movings, footprint) >= 0.0):
            continue
        for side in (1.0, -1.0):
            for ahead in aheads:
                for aside in settings.refuge_aside:
                    if ahead > leg - 1.0:
                        continue
                    refuge = waypoints[0] + ahead * tangent + side * aside * normal
                    trial = _plan_route(np.vstack([waypoints[:1], refuge, waypoints[1:]]), speed, dt, statics, movings, footprint, reference_settings, settings)
                    score = (trial.meetings, bool(trial.held_reason), trial.reference.duration)
                    if score < best:
                        along = f"{ahead:g} m on" if ahead >= 0 else f"{-ahead:g} m astern"
                        trial.refuge = f"({refuge[0]:.1f}, {refuge[1]:.1f}), {along} and {aside:g} m to {'starboard' if side > 0 else 'port'} of the first leg"
                        passage, best = trial, score
    return passage


def _least_moving_clearance(passage: Passage, movings: list, footprint: Footprint) -> float:
    """``_least_clearance`` of the planned transport over the passage's reference."""
    ref = passage.reference
    return _least_clearance(footprint.points(ref.position, ref.yaw), ref.t, movings, footprint)


def _least_clearance(points: np.ndarray, t: np.ndarray, vessels: list, footprint: Footprint) -> float:
    """The least distance, less each point's safety distance and no margin (negative inside),
    between the transport's points [K, 1 + N, 2] at times ``t`` [K] and ``vessels`` (inf without)."""
    least = math.inf
    for o in vessels:
        d = np.hypot(*(points - o.position(t)[:, None, :]).transpose(2, 0, 1)) - o.radius - footprint.safeties[None, :]
        least = min(least, float(d.min()))
    return least


def _plan_route(waypoints: np.ndarray, speed: float, dt: float, statics: np.ndarray, movings: list, footprint: Footprint, reference_settings: ReferenceSettings, settings: PassageSettings) -> Passage:
    """``plan_route`` without the refuge."""
    base = smoothed_path(waypoints, speed, reference_settings)
    passage = plan_passage(base, speed, dt, statics, movings, footprint, reference_settings, settings)
    rerouted: list[str] = []
    for _ in range(settings.reroutes):
        if not passage.held_reason or passage.blocked_at is None or not passage.blocked_by:
            break
        if any(k.endswith("(where it waits)") for k in passage.blocked_by):
            break  # a vessel's waiting place: it will not stay there
        # A vessel's resting place is there for good once it has arrived: gone round as a static disc.
        resting = [movings[_vessel_of(k)] for k in passage.blocked_by if k.endswith("(where it stays)")]
        around = np.vstack([statics] + [[[*o.end, o.radius]] for o in resting]) if resting else statics
        clearance = footprint.half_width + settings.margin
        new = _round_the_block(waypoints, base, passage.blocked_at, around, clearance, settings.reroute_spare, settings.reroute_reach)
        if new is None:
            break
        base2 = smoothed_path(new, speed, reference_settings)
        again = plan_passage(base2, speed, dt, statics, movings, footprint, reference_settings, settings)
        if again.held_reason and set(again.blocked_by) == set(passage.blocked_by):
            break  # still blocked by the same discs: no better
        rerouted.append(", ".join(passage.blocked_by))
        waypoints, base, passage = new, base2, again
    passage.rerouted = rerouted
    return passage


def _clearance_field(points: np.ndarray, statics: np.ndarray) -> np.ndarray:
    """[K]: the distance from each point to the nearest disc's edge (inf without discs)."""
    if len(statics) == 0:
        return np.full(len(points), np.inf)
    d = np.hypot(points[:, None, 0] - statics[None, :, 0], points[:, None, 1] - statics[None, :, 1]) - statics[None, :, 2]
    return d.min(axis=1)


def _cluster(statics: np.ndarray, point: np.ndarray, clearance: float) -> np.ndarray:
    """The indices of the discs about ``point``: the nearest one, and every disc too close to it
    (or to one of them) for the transport to pass between, 2 ``clearance`` of water."""
    edge = np.hypot(*(statics[:, :2] - point).T) - statics[:, 2]
    members = {int(np.argmin(edge))} | {int(i) for i in np.nonzero(edge < clearance)[0]}
    grew = True
    while grew:
        grew = False
        for i in range(len(statics)):
            if i in members:
                continue
            gap = np.hypot(*(statics[list(members), :2] - statics[i, :2]).T) - statics[list(members), 2] - statics[i, 2]
            if np.any(gap < 2.0 * clearance):
                members.add(i)
                grew = True
    return np.array(sorted(members))


def _round_the_block(waypoints: np.ndarray, base: Path, blocked_at: float, statics: np.ndarray, clearance: float, spare: float, reach: float) -> np.ndarray | None:
    """New waypoints: the route with its stretch about the cluster blocking it at ``blocked_at``
    replaced by the shortest way round through water ``clearance + spare`` off every disc and
    within ``reach`` of the route (None if there is none)."""
    point = np.array([np.interp(blocked_at, base.s, base.position[:, 0]), np.interp(blocked_at, base.s, base.position[:, 1])])
    cluster = statics[_cluster(statics, point, clearance)]
    need = clearance + spare
    # The stretch of route that comes near the cluster, and a few metres either side.
    dense = base.position[::10]
    dense_s = base.s[::10]
    near = _clearance_field(dense, cluster) < need + 2.0
    if not near.any():
        return None
    lead = 6.0
    s_in, s_out = max(float(dense_s[near].min()) - lead, 0.0), min(float(dense_s[near].max()) + lead, base.length)
    free_route = _clearance_field(dense, statics) >= need
    # Enter and leave the new stretch where the route is in free water (or at the start, the goal).
    before = np.nonzero(free_route & (dense_s <= s_in))[0]
    after = np.nonzero(free_route & (dense_s >= s_out))[0]
    s_in = float(dense_s[before[-1]]) if before.size else 0.0
    s_out = float(dense_s[after[0]]) if after.size else base.length
    entry = np.array([np.interp(s_in, base.s, base.position[:, 0]), np.interp(s_in, base.s, base.position[:, 1])])
    exit_ = np.array([np.interp(s_out, base.s, base.position[:, 0]), np.interp(s_out, base.s, base.position[:, 1])])
    corridor = _free_way(entry, exit_, statics, cluster, need, base.position[::100], reach)
    if corridor is None:
        return None
    # The route's waypoints before and after the stretch (by where they come nearest the path).
    at = np.array([float(base.s[np.argmin(np.hypot(*(base.position - w).T))]) for w in waypoints])
    head = [w for w, a in zip(waypoints, at) if a < s_in - 0.5]
    tail = [w for w, a in zip(waypoints, at) if a > s_out + 0.5]
    route = head + [entry] + list(corridor[1:-1]) + [exit_] + tail  # at s 0 and the length, entry and exit are the route's ends
    out = [np.asarray(route[0], float)]
    for w in route[1:]:
        if np.hypot(*(np.asarray(w, float) - out[-1])) > 0.5:
            out.append(np.asarray(w, float))
    return np.array(out) if len(out) >= 2 else None


def _free_way(entry: np.ndarray, exit_: np.ndarray, statics: np.ndarray, cluster: np.ndarray, need: float, route: np.ndarray, reach: float, cell: float = 0.4, shorten: bool = True) -> np.ndarray | None:
    """The shortest way [K, 2] from ``entry`` to ``exit_`` through cells ``need`` off every disc's edge
    and within ``reach`` of the ``route``'s points [R, 2], in a box about the cluster and the two ends,
    shortened to the fewest straight legs that stay ``need`` off."""
    room = min(float(np.max(cluster[:, 2])) + 2.0 * need + 10.0, reach)
    lo = np.minimum(np.minimum(entry, exit_), cluster[:, :2].min(axis=0)) - room
    hi = np.maximum(np.maximum(entry, exit_), cluster[:, :2].max(axis=0)) + room
    cell = max(cell, math.sqrt(float(np.prod(hi - lo)) / 400_000))  # a large box on a coarser grid
    nx, ny = int(math.ceil((hi[0] - lo[0]) / cell)) + 1, int(math.ceil((hi[1] - lo[1]) / cell)) + 1
    gx, gy = np.meshgrid(lo[0] + cell * np.arange(nx), lo[1] + cell * np.arange(ny), indexing="ij")
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    clear = _clearance_field(centres, statics)
    free = clear >= need
    for end in (entry, exit_):
        # An end with less than ``need`` of water (a disc by the start or the goal): the cells
        # about it that have at least its water, so that the way can climb out of it.
        own = float(_clearance_field(end[None], statics)[0])
        if own < need:
            free |= (clear >= own) & (np.hypot(*(centres - end).T) <= need - own + 2.0 * cell)
    free &= cKDTree(route).query(centres, distance_upper_bound=reach)[0] <= reach

    def cell_of(p: np.ndarray) -> int:
        i, j = int(round((p[0] - lo[0]) / cell)), int(round((p[1] - lo[1]) / cell))
        return i * ny + j

    a, b = cell_of(entry), cell_of(exit_)
    free[a] = free[b] = True  # the ends are on the route, in the water it had
    index = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, cost = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        i0, i1 = max(0, -di), nx - max(0, di)
        j0, j1 = max(0, -dj), ny - max(0, dj)
        u = index[i0:i1, j0:j1].ravel()
        v = index[i0 + di : i1 + di, j0 + dj : j1 + dj].ravel()
        ok = free[u] & free[v]
        rows.append(u[ok])
        cols.append(v[ok])
        cost.append(np.full(int(ok.sum()), cell * math.hypot(di, dj)))
    graph = sparse.csr_matrix((np.concatenate(cost), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * ny, nx * ny))
    dist, pred = csgraph.dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    if not np.isfinite(dist[b]):
        return None
    chain = [b]
    while chain[-1] != a:
        chain.append(int(pred[chain[-1]]))
    cells = centres[chain[::-1]]
    cells[0], cells[-1] = entry, exit_
    if not shorten:
        return cells
    # Fewest straight legs: from each corner, the farthest cell in sight.
    out, k = [cells[0]], 0
    while k < len(cells) - 1:
        far = k + 1
        for m in range(len(cells) - 1, k + 1, -1):
            if _leg_clear(cells[k], cells[m], statics, need - 0.5 * cell):
                far = m
                break
        out.append(cells[far])
        k = far
    return np.array(out)


def water_connects(a: np.ndarray, b: np.ndarray, statics: np.ndarray, need: float, cell: float = 1.0) -> bool:
    """Whether some way leads from ``a`` to ``b`` [2] keeping ``need`` m off every static disc's edge
    (``statics`` [S, 3]), anywhere on open water; on a grid, erring towards yes (its cells are judged
    at their centres with 0.75 of a cell less, more than a cell's half-diagonal), so that a no means
    no way at all."""
    statics = np.asarray(statics, float).reshape(-1, 3)
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(statics) == 0:
        return True
    if _leg_clear(a, b, statics, need):
        return True
    room = float(np.max(statics[:, 2])) + 2.0 * need + 10.0
    lo = np.minimum(np.minimum(a, b), statics[:, :2].min(axis=0)) - room
    hi = np.maximum(np.maximum(a, b), statics[:, :2].max(axis=0)) + room
    cell = max(cell, math.sqrt(float(np.prod(hi - lo)) / 400_000))
    route = np.array([a, b])
    return _free_way(a, b, statics, statics, need - 0.75 * cell, route, reach=float(np.hypot(*(hi - lo))) + 1.0, cell=cell, shorten=False) is not None


def _leg_clear(a: np.ndarray, b: np.ndarray, statics: np.ndarray, need: float) -> bool:
    count = max(int(np.hypot(*(b - a)) / 0.2), 1) + 1
    pts = a + np.linspace(0.0, 1.0, count)[:, None] * (b - a)
    inner = pts[1:-1] if count > 2 else pts[:0]
    return bool(np.all(_clearance_field(inner, statics) >= need)) if len(inner) else True
