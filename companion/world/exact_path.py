"""The exact shortest path of a mission: the reference `companion bench` divides every path length by.

Euclidean shortest path from the start through each waypoint in order, among the true obstacles grown
by the planner's inflation (vehicle radius + safety margin, `Mission.inflation_m`: what the obstacle
memory keeps the vehicle's centre out of, before its extra half cell of grid conservatism), inside
the world bounds.

A grown obstacle is its Minkowski sum with a disc: straight edges joined by circular arcs (a circle
grows into a bigger circle). The arcs are replaced by regular polygons with `sides` sides per full
turn, made of convex pieces:
- a circle: one polygon round its grown disc;
- a convex polygon: the convex hull of one such polygon at each vertex;
- any other polygon (a U, an L): one capsule (the hull of the polygons at both ends) per edge; their
  union covers the grown boundary, and a point inside the original polygon counts as inside too.

The shortest path among convex polygons runs along a visibility graph whose edges are tangent at both
ends (Lozano-Perez & Wesley; only bitangent edges can be on a shortest path), searched by Dijkstra.

With `circumscribed=True` (the default) each polygon lies round its disc, so the path is feasible for
the true grown obstacles and at least as long as the true shortest one; with `circumscribed=False` it
lies inside its disc and the path is at most as long. `reference()` computes both: the true length
lies between them, so their gap bounds the error (under 0.1 % with the default sides).

Pure: numpy and the mission model, no I/O.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.world import geometry
from companion.world.mission import Mission

Vec = tuple[float, float]
DEFAULT_SIDES = 72  # 1/cos(pi/72) - 1 = 0.095 %: a circumscribed 72-gon is at most that far out of its circle
_EPS = 1e-9


@dataclass(frozen=True)
class ExactPath:
    length_m: float  # inf when a waypoint cannot be reached
    points: tuple[Vec, ...]  # start, the bend points, each waypoint, in order
    sides: int
    circumscribed: bool

    @property
    def found(self) -> bool:
        return math.isfinite(self.length_m)


@dataclass(frozen=True)
class ShortestPathBounds:
    """The feasible (circumscribed) path and the inscribed lower bound: true length in [lower_m, length_m]."""

    path: ExactPath
    lower_m: float

    @property
    def length_m(self) -> float:
        return self.path.length_m

    @property
    def rel_gap(self) -> float:
        """(upper - lower) / lower: a bound on the relative error of length_m."""
        if not self.path.found or self.lower_m <= 0:
            return 0.0 if self.path.length_m == self.lower_m else math.inf
        return (self.path.length_m - self.lower_m) / self.lower_m


def reference(mission: Mission, tolerance: float = 1e-3, sides: int = 32, max_sides: int = 256) -> ShortestPathBounds:
    """The exact-path reference of a mission (all obstacles standing at its altitude, known or not): sides
    doubled from `sides` until the gap between the circumscribed and inscribed lengths is within `tolerance`."""
    shapes = mission.shapes()
    points = [tuple(map(float, mission.start)), *(tuple(map(float, w)) for w in mission.waypoints)]
    while True:
        upper = shortest_path(shapes, mission.inflation_m, points, mission.world.bounds, sides, True)
        lower = shortest_path(shapes, mission.inflation_m, points, mission.world.bounds, sides, False)
        ref = ShortestPathBounds(upper, lower.length_m)
        if ref.rel_gap <= tolerance or sides >= max_sides:
            return ref
        sides *= 2


# ---------------------------------------------------------------------------------------------
# grown obstacles as convex pieces


def _disc_polygon(center: Sequence[float], radius: float, sides: int, circumscribed: bool) -> np.ndarray:
    """A regular polygon round (or inside) a disc, counter-clockwise in (x, y). Its edges touch the circle
    at angles 2 pi k / sides, so with sides a multiple of 4 a box's grown sides are exact straight edges."""
    k = np.arange(sides)
    angles = 2.0 * math.pi * (k + 0.5) / sides
    r = radius / math.cos(math.pi / sides) if circumscribed else radius
    return np.column_stack([center[0] + r * np.cos(angles), center[1] + r * np.sin(angles)])


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull, counter-clockwise, collinear points dropped (Andrew's monotone chain)."""
    pts = sorted({(round(float(x), 12), round(float(y), 12)) for x, y in points})
    if len(pts) <= 2:
        return np.asarray(pts, dtype=float)

    def cross(o: Vec, a: Vec, b: Vec) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[Vec] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 1e-12:
            lower.pop()
        lower.append(p)
    upper: list[Vec] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 1e-12:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1], dtype=float)


def _is_convex(points: Sequence[Sequence[float]]) -> bool:
    n = len(points)
    signs = set()
    for k in range(n):
        (x0, y0), (x1, y1), (x2, y2) = points[k], points[(k + 1) % n], points[(k + 2) % n]
        c = (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        if abs(c) > 1e-12:
            signs.add(c > 0)
    return len(signs) <= 1


def grown_pieces(shape: geometry.Shape, grow_m: float, sides: int = DEFAULT_SIDES,
                 circumscribed: bool = True) -> list[np.ndarray]:
    """The convex pieces (counter-clockwise vertex arrays) whose union approximates shape grown by grow_m."""
    if isinstance(shape, geometry.Circle):
        return [_disc_polygon(shape.center, shape.radius + grow_m, sides, circumscribed)]
    disc = _disc_polygon((0.0, 0.0), grow_m, sides, circumscribed)
    pts = np.asarray(shape.points, dtype=float)
    if _is_convex(shape.points):
        return [_hull(np.concatenate([disc + p for p in pts]))]
    return [_hull(np.concatenate([disc + a, disc + b])) for a, b in zip(pts, np.roll(pts, -1, axis=0), strict=True)]


@dataclass
class _Piece:
    vertices: np.ndarray  # (k, 2) counter-clockwise
    normals: np.ndarray  # (k, 2) outward unit normals of edge k (vertex k to k+1)
    offsets: np.ndarray  # (k,) normal . x <= offset inside
    center: np.ndarray
    radius: float  # every vertex within this of center

    @classmethod
    def of(cls, vertices: np.ndarray) -> _Piece:
        edges = np.roll(vertices, -1, axis=0) - vertices
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])
        normals /= np.linalg.norm(normals, axis=1)[:, None]
        center = vertices.mean(axis=0)
        return cls(vertices, normals, np.einsum("ij,ij->i", normals, vertices), center,
                   float(np.max(np.linalg.norm(vertices - center, axis=1))))

    def contains(self, pts: np.ndarray) -> np.ndarray:
        """Strictly inside, for points (n, 2)."""
        out = np.zeros(len(pts), dtype=bool)
        near = np.flatnonzero(np.abs(pts - self.center).max(axis=1) < self.radius)
        out[near] = np.all(pts[near] @ self.normals.T - self.offsets < -_EPS, axis=1)
        return out

    def crossed_by(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Does each segment a[i]-b[i] pass through the interior (not just along the boundary)?"""
        out = np.zeros(len(a), dtype=bool)
        # cheap first: segments whose distance to the centre exceeds the radius miss the piece
        d = b - a
        L2 = np.einsum("ij,ij->i", d, d)
        t = np.clip(np.einsum("ij,ij->i", self.center - a, d) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        near = np.linalg.norm(a + t[:, None] * d - self.center, axis=1) < self.radius
        if not near.any():
            return out
        an, bn = a[near], b[near]
        f0 = an @ self.normals.T - self.offsets  # (m, k) signed distances of the ends to each edge's line
        f1 = bn @ self.normals.T - self.offsets
        df = f1 - f0
        with np.errstate(divide="ignore", invalid="ignore"):
            tb = (-_EPS - f0) / df  # where f(t) = -eps
        lo = np.where(df < -1e-15, tb, -np.inf).max(axis=1)
        hi = np.where(df > 1e-15, tb, np.inf).min(axis=1)
        flat_out = (np.abs(df) <= 1e-15) & (f0 >= -_EPS)  # parallel to an edge and not inside it
        lo, hi = np.maximum(lo, 0.0), np.minimum(hi, 1.0)
        seg_len = np.sqrt(L2[near])
        out[near] = ~flat_out.any(axis=1) & ((hi - lo) * seg_len > 1e-7)
        return out


# ---------------------------------------------------------------------------------------------
# the visibility graph


def shortest_path(shapes: Sequence[geometry.Shape], grow_m: float, points: Sequence[Sequence[float]],
                  bounds: tuple[Sequence[float], Sequence[float]] | None = None, sides: int = DEFAULT_SIDES,
                  circumscribed: bool = True) -> ExactPath:
    """Shortest path through `points` in order, round `shapes` grown by grow_m (see the module docstring)."""
    pieces: list[_Piece] = []
    solid: list[geometry.Polygon] = []  # non-convex originals: their inside is inside too
    for s in shapes:
        grown = grown_pieces(s, grow_m, sides, circumscribed)
        pieces.extend(_Piece.of(v) for v in grown)
        if isinstance(s, geometry.Polygon) and not _is_convex(s.points):
            solid.append(s)

    # nodes: every piece vertex outside all other pieces, the original polygons and the bounds
    verts, owner, prev_pt, next_pt = [], [], [], []
    for k, p in enumerate(pieces):
        verts.append(p.vertices)
        owner.append(np.full(len(p.vertices), k))
        prev_pt.append(np.roll(p.vertices, 1, axis=0))
        next_pt.append(np.roll(p.vertices, -1, axis=0))
    if verts:
        V, own = np.concatenate(verts), np.concatenate(owner)
        VP, VN = np.concatenate(prev_pt), np.concatenate(next_pt)
    else:
        V, own, VP, VN = np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2))
    alive = np.ones(len(V), dtype=bool)
    for k, p in enumerate(pieces):
        alive &= ~(p.contains(V) & (own != k))
    for s in solid:
        alive &= ~s._inside(V[:, 0], V[:, 1])
    if bounds is not None:
        (x0, y0), (x1, y1) = bounds
        alive &= (V[:, 0] >= x0) & (V[:, 0] <= x1) & (V[:, 1] >= y0) & (V[:, 1] <= y1)
    idx = np.flatnonzero(alive)
    V, own, VP, VN = V[idx], own[idx], VP[idx], VN[idx]
    n = len(V)

    # candidate edges between vertices: neighbours on one piece, bitangents between pieces
    cand_a, cand_b = [], []
    if n:
        for k in np.unique(own):
            m = np.flatnonzero(own == k)
            if len(m) >= 2:  # consecutive surviving vertices of a piece: its boundary between them
                cand_a.append(m)
                cand_b.append(np.roll(m, -1))
        tan_i, tan_j = _bitangents(V, VP, VN, own)
        cand_a.append(tan_i)
        cand_b.append(tan_j)
    ea = np.concatenate(cand_a) if cand_a else np.zeros(0, int)
    eb = np.concatenate(cand_b) if cand_b else np.zeros(0, int)
    keep = ea != eb
    ea, eb = ea[keep], eb[keep]
    keep = _clear(V[ea], V[eb], pieces, solid, skip=None)
    adjacency: dict[int, list[tuple[int, float]]] = {i: [] for i in range(n)}
    for a, b in zip(ea[keep].tolist(), eb[keep].tolist(), strict=True):
        w = math.dist(V[a], V[b])
        adjacency[a].append((b, w))
        adjacency[b].append((a, w))

    # the mission's points: edges to every vertex they see tangentially, and to each other
    free = [tuple(map(float, p)) for p in points]
    ids = []
    for p in free:
        pid = len(adjacency)
        ids.append(pid)
        adjacency[pid] = []
        pa = np.asarray(p)[None, :]
        inside = [k for k, pc in enumerate(pieces) if pc.contains(pa)[0]]  # a point on a rounded corner
        if n:
            d = V - pa
            c1 = d[:, 0] * (VP[:, 1] - V[:, 1]) - d[:, 1] * (VP[:, 0] - V[:, 0])
            c2 = d[:, 0] * (VN[:, 1] - V[:, 1]) - d[:, 1] * (VN[:, 0] - V[:, 0])
            tangent = np.flatnonzero(~((c1 > _EPS) & (c2 < -_EPS) | (c1 < -_EPS) & (c2 > _EPS)))
            ok = _clear(np.repeat(pa, len(tangent), axis=0), V[tangent], pieces, solid, skip=inside)
            for v in tangent[ok].tolist():
                w = math.dist(p, V[v])
                adjacency[pid].append((v, w))
                adjacency[v].append((pid, w))
    for i, (p, q) in enumerate(zip(free, free[1:], strict=False)):
        skip = [k for k, pc in enumerate(pieces) if pc.contains(np.asarray([p, q])).any()]
        if _clear(np.asarray([p]), np.asarray([q]), pieces, solid, skip=skip)[0]:
            w = math.dist(p, q)
            adjacency[ids[i]].append((ids[i + 1], w))
            adjacency[ids[i + 1]].append((ids[i], w))

    coords = [tuple(map(float, v)) for v in V] + free
    total, route = 0.0, [free[0]]
    for s, g in zip(ids, ids[1:], strict=False):
        length, nodes = _dijkstra(adjacency, s, g)
        if nodes is None:
            return ExactPath(math.inf, tuple(route), sides, circumscribed)
        total += length
        route.extend(coords[v] for v in nodes[1:])
    return ExactPath(total, tuple(route), sides, circumscribed)


def _bitangents(V: np.ndarray, VP: np.ndarray, VN: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i < j) of vertices on different pieces whose line is tangent to its piece at both ends:
    each end's two neighbours lie on one side of the line (or on it)."""
    out_i, out_j = [], []
    n = len(V)
    chunk = max(1, 400_000 // max(n, 1))  # bounds the (chunk, n, 2) temporaries
    for start in range(0, n, chunk):
        i = np.arange(start, min(start + chunk, n))
        d = V[None, :, :] - V[i][:, None, :]  # (ci, n, 2) from i to j

        ci1 = _cross(d, VP[i][:, None, :] - V[i][:, None, :])
        ci2 = _cross(d, VN[i][:, None, :] - V[i][:, None, :])
        cj1 = _cross(d, (VP - V)[None, :, :])
        cj2 = _cross(d, (VN - V)[None, :, :])
        tol = _EPS * (1.0 + np.abs(d).sum(axis=2))
        t_i = ~(((ci1 > tol) & (ci2 < -tol)) | ((ci1 < -tol) & (ci2 > tol)))
        t_j = ~(((cj1 > tol) & (cj2 < -tol)) | ((cj1 < -tol) & (cj2 > tol)))
        ok = t_i & t_j & (own[i][:, None] != own[None, :]) & (i[:, None] < np.arange(n)[None, :])
        a, b = np.nonzero(ok)
        out_i.append(i[a])
        out_j.append(b)
    if not out_i:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(out_i), np.concatenate(out_j)


def _cross(d: np.ndarray, e: np.ndarray) -> np.ndarray:
    return d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]


def _clear(a: np.ndarray, b: np.ndarray, pieces: list[_Piece], solid: list[geometry.Polygon],
           skip: Sequence[int] | None) -> np.ndarray:
    """Segments a[i]-b[i] that pass through no piece (except those in `skip`) and no solid polygon."""
    ok = np.ones(len(a), dtype=bool)
    if len(a) == 0:
        return ok
    for k, p in enumerate(pieces):
        if skip and k in skip:
            continue
        ok &= ~p.crossed_by(a, b)
    if solid:
        mid = (a + b) / 2.0  # a segment between points outside a polygon's grown boundary crosses that boundary
        for s in solid:  # to get inside; only one lying wholly inside (in a hole of the capsules) is left
            ok &= ~s._inside(mid[:, 0], mid[:, 1])
    return ok


def _dijkstra(adjacency: dict[int, list[tuple[int, float]]], s: int, g: int) -> tuple[float, list[int] | None]:
    dist = {s: 0.0}
    parent: dict[int, int] = {}
    heap = [(0.0, s)]
    done = set()
    while heap:
        d, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        if u == g:
            path = [g]
            while path[-1] != s:
                path.append(parent[path[-1]])
            return d, path[::-1]
        for v, w in adjacency[u]:
            nd = d + w
            if nd < dist.get(v, math.inf):
                dist[v] = nd
                parent[v] = u
                heapq.heappush(heap, (nd, v))
    return math.inf, None
