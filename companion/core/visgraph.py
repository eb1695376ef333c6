"""3D visibility graph over inflated box obstacles and Dijkstra (thesis ch. 3.2 and 5.1.1).

All coordinates are NED metres. The boxes given here are already inflated by the formation radius
``r_f`` (the caller does that, see ``companion.core.leader``). Nodes are:

- the start and the goal,
- the 8 vertices of every box, pushed out by ``push_m`` along each face normal at that corner, so that
  an edge running along a face lies just outside the box and is not rejected as "inside",
- points on the box edges: on the vertical edges at the start's, the goal's, the floor's and the
  ceiling's altitude, and on every edge the point closest to the start-goal line (in 3D, shortest
  paths bend on box *edges*, not only at vertices; these points make the common "round the side at
  constant altitude" and "over the top of a long wall" cases exact), plus optional subdivision points so
  that no edge piece is longer than ``edge_spacing_m``. With several boxes the path is still only
  approximately shortest (a vertex/edge-point graph is not an exact 3D shortest-path method).

Nodes inside another box (strictly) or outside the altitude band are dropped. Two nodes are joined when
the segment between them does not enter the open interior of any box (exact slab test). Weights are
Euclidean lengths. The altitude band is convex, so a segment between two nodes inside the band stays in
it. The start is exempt from the band (the vehicle is where it is).
"""
from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from companion.core.obstacles import Box

log = logging.getLogger(__name__)

#: Slab-test tolerance (m): a segment must penetrate a box by more than this to count as intersecting.
INTERIOR_TOL_M = 1e-9


class PathStatus(enum.Enum):
    """Outcome of a graph search."""

    FOUND = "found"
    NO_PATH = "no_path"


@dataclass(frozen=True)
class GraphPath:
    """Result of :func:`shortest_path`.

    Attributes
    ----------
    status : PathStatus
    path_ned_m : ndarray, shape (k, 3)
        Waypoints from the start to the goal (empty, shape (0, 3), when no path).
    length_m : float
        Sum of the segment lengths (inf when no path).
    message : str
        Why there is no path, or a short summary.
    n_nodes, n_edges : int
        Size of the graph (for logs and benchmarks).
    """

    status: PathStatus
    path_ned_m: np.ndarray = field(repr=False)
    length_m: float
    message: str
    n_nodes: int = 0
    n_edges: int = 0

    @property
    def found(self) -> bool:
        return self.status is PathStatus.FOUND


def segments_intersect_box(p0, p1, lo, hi, tol_m: float = INTERIOR_TOL_M) -> np.ndarray:
    """Whether segments ``p0[i] -> p1[i]`` enter the open interior of the box ``[lo, hi]``.

    Exact slab test: the segment ``p0 + s (p1 - p0)``, ``s in [0, 1]``, is inside the box for
    ``s`` in the intersection of the three per-axis intervals; it intersects the interior when that
    intersection has positive length and the box shrunk by ``tol_m`` is entered. Touching a face, an
    edge or a corner does not count.

    Parameters
    ----------
    p0, p1 : array_like, shape (n, 3) or (3,)
        Segment end points, m.
    lo, hi : array_like, shape (3,)
        Box corners, m.
    tol_m : float
        The box is shrunk by this much on every side before the test, m.

    Returns
    -------
    ndarray of bool, shape (n,) (or a 0-d array for single segments)
    """
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    lo = np.asarray(lo, float) + tol_m
    hi = np.asarray(hi, float) - tol_m
    d = p1 - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t_a = (lo - p0) * inv
        t_b = (hi - p0) * inv
    t_enter = np.minimum(t_a, t_b)
    t_exit = np.maximum(t_a, t_b)
    # Axis parallel to the slab: inside for all s when strictly between the planes, never otherwise.
    par = np.abs(d) < 1e-15
    inside_par = (p0 > lo) & (p0 < hi)
    t_enter = np.where(par, np.where(inside_par, -np.inf, np.inf), t_enter)
    t_exit = np.where(par, np.where(inside_par, np.inf, -np.inf), t_exit)
    s0 = np.maximum(np.max(t_enter, axis=-1), 0.0)
    s1 = np.minimum(np.min(t_exit, axis=-1), 1.0)
    return s1 > s0


def _surface_push(points: np.ndarray, box: Box, push_m: float) -> np.ndarray:
    """Push points lying on the surface of ``box`` outwards by ``push_m`` along each face normal."""
    lo, hi = np.asarray(box.lo_ned_m), np.asarray(box.hi_ned_m)
    scale = max(1.0, float(np.max(np.abs(hi - lo))))
    on_lo = np.abs(points - lo) <= 1e-12 * scale
    on_hi = np.abs(points - hi) <= 1e-12 * scale
    return points - push_m * on_lo + push_m * on_hi


def _box_edges(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """The 12 edges of a box as (start points, end points), each shape (12, 3)."""
    lo, hi = np.asarray(box.lo_ned_m, float), np.asarray(box.hi_ned_m, float)
    a, b = [], []
    for axis in range(3):
        o = [k for k in range(3) if k != axis]
        for u in (lo[o[0]], hi[o[0]]):
            for w in (lo[o[1]], hi[o[1]]):
                p = np.empty(3)
                p[o[0]], p[o[1]] = u, w
                p0, p1 = p.copy(), p.copy()
                p0[axis], p1[axis] = lo[axis], hi[axis]
                a.append(p0)
                b.append(p1)
    return np.array(a), np.array(b)


def _closest_on_edges(e0: np.ndarray, e1: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """Points on the edges ``e0 -> e1`` closest to the line through ``s0, s1`` (clipped to the edges)."""
    u = s1 - s0
    v = e1 - e0
    w = s0 - e0
    uu, uv, vv = u @ u, v @ u, np.einsum("ij,ij->i", v, v)
    uw, vw = w @ u, np.einsum("ij,ij->i", v, w)
    den = uu * vv - uv * uv
    good = den > 1e-12 * np.maximum(uu * vv, 1e-30)
    t = np.where(good, (uu * vw - uv * uw) / np.where(good, den, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return (e0 + t[:, None] * v)[good & (t > 0) & (t < 1)]


def box_nodes(box: Box, z_levels_ned_m: Sequence[float] = (), edge_spacing_m: float | None = None,
              push_m: float = 0.01, toward: tuple | None = None) -> np.ndarray:
    """Candidate graph nodes of one (inflated) box, pushed out by ``push_m``.

    Parameters
    ----------
    box : Box
        The inflated box, NED m.
    z_levels_ned_m : sequence of float
        NED z values at which points are added on the 4 vertical edges (when inside the edge).
    edge_spacing_m : float or None
        If given, every edge is subdivided so that no piece is longer than this, m.
    push_m : float
        Outward push along the face normals, m.
    toward : (p, q) or None
        If given, the point of every edge closest to the line through ``p`` and ``q`` (NED m) is added:
        the path over a long wall's top edge then crosses it where the straight line would.

    Returns
    -------
    ndarray, shape (n, 3)
    """
    lo, hi = np.asarray(box.lo_ned_m, float), np.asarray(box.hi_ned_m, float)
    pts = [box.vertices()]
    corners = [(x, y) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]
    zs = [z for z in z_levels_ned_m if lo[2] < z < hi[2]]
    if zs:
        pts.append(np.array([[x, y, z] for (x, y) in corners for z in zs]))
    if toward is not None and np.linalg.norm(np.subtract(toward[1], toward[0])) > 0:
        e0, e1 = _box_edges(box)
        q = _closest_on_edges(e0, e1, np.asarray(toward[0], float), np.asarray(toward[1], float))
        if len(q):
            pts.append(q)
    if edge_spacing_m is not None and edge_spacing_m > 0:
        for axis in range(3):
            n = int(np.ceil((hi[axis] - lo[axis]) / edge_spacing_m))
            if n <= 1:
                continue
            s = lo[axis] + (hi[axis] - lo[axis]) * np.arange(1, n) / n
            others = [a for a in range(3) if a != axis]
            for u in (lo[others[0]], hi[others[0]]):
                for w in (lo[others[1]], hi[others[1]]):
                    q = np.empty((len(s), 3))
                    q[:, axis] = s
                    q[:, others[0]] = u
                    q[:, others[1]] = w
                    pts.append(q)
    return _surface_push(np.vstack(pts), box, push_m)


def shortest_path(start_ned_m, goal_ned_m, boxes: Sequence[Box], alt_min_m: float | None = None,
                  alt_max_m: float | None = None, push_m: float = 0.01,
                  edge_spacing_m: float | None = None) -> GraphPath:
    """Shortest collision-free polyline from start to goal around (already inflated) boxes.

    Parameters
    ----------
    start_ned_m, goal_ned_m : array_like, shape (3,)
        NED m.
    boxes : sequence of Box
        Obstacles, already inflated by the formation radius.
    alt_min_m, alt_max_m : float or None
        Altitude band (metres above the NED origin, up): nodes must satisfy
        ``-alt_max_m <= z <= -alt_min_m``. The start is exempt; a goal outside the band is NO_PATH.
    push_m : float
        Outward push of box nodes, m (see module docstring).
    edge_spacing_m : float or None
        Optional subdivision of box edges, m.

    Returns
    -------
    GraphPath
    """
    start = np.asarray(start_ned_m, float).reshape(3)
    goal = np.asarray(goal_ned_m, float).reshape(3)
    z_lo = -np.inf if alt_max_m is None else -float(alt_max_m)   # NED z of the ceiling
    z_hi = np.inf if alt_min_m is None else -float(alt_min_m)    # NED z of the floor

    def empty(msg: str) -> GraphPath:
        return GraphPath(PathStatus.NO_PATH, np.zeros((0, 3)), float("inf"), msg)

    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
        return empty("start or goal is not finite")
    if not (z_lo <= goal[2] <= z_hi):
        return empty(f"goal altitude {-goal[2]:.2f} m is outside the allowed band "
                     f"[{alt_min_m}, {alt_max_m}] m")
    for b in boxes:
        if b.distance(goal) < 0:
            return empty(f"goal lies inside inflated obstacle {b.name!r}")
        if b.distance(start) < 0:
            return empty(f"start lies inside inflated obstacle {b.name!r}")

    levels = [start[2], goal[2]] + [z for z in (z_lo, z_hi) if np.isfinite(z)]
    cand = [box_nodes(b, levels, edge_spacing_m, push_m, toward=(start, goal)) for b in boxes]
    nodes = np.vstack([start[None], goal[None]] + cand) if cand else np.vstack([start, goal])
    keep = np.ones(len(nodes), bool)
    keep[2:] &= (nodes[2:, 2] >= z_lo) & (nodes[2:, 2] <= z_hi)
    for b in boxes:
        keep[2:] &= b.distance(nodes[2:]) > 0
    nodes = nodes[keep]
    # Duplicates (touching boxes) would give zero-weight edges, which sparse graphs cannot hold.
    _, first = np.unique(np.round(nodes, 9), axis=0, return_index=True)
    first = np.sort(first)
    if 0 not in first or 1 not in first:  # start == goal or a node equals them
        first = np.unique(np.concatenate([[0, 1], first]))
    nodes = nodes[first]
    n = len(nodes)

    iu, ju = np.triu_indices(n, k=1)
    p0, p1 = nodes[iu], nodes[ju]
    ok = np.ones(len(iu), bool)
    for b in boxes:
        ok &= ~segments_intersect_box(p0, p1, b.lo_ned_m, b.hi_ned_m)
    iu, ju = iu[ok], ju[ok]
    w = np.maximum(np.linalg.norm(nodes[ju] - nodes[iu], axis=1), 1e-12)
    graph = csr_matrix((np.concatenate([w, w]), (np.concatenate([iu, ju]), np.concatenate([ju, iu]))),
                       shape=(n, n))
    dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
    n_edges = int(len(iu))
    if not np.isfinite(dist[1]):
        return GraphPath(PathStatus.NO_PATH, np.zeros((0, 3)), float("inf"),
                         f"goal not reachable in the visibility graph ({n} nodes, {n_edges} edges): "
                         "enclosed by obstacles or the altitude band", n, n_edges)
    order = [1]
    while order[-1] != 0:
        order.append(int(pred[order[-1]]))
    path = nodes[order[::-1]]
    log.debug("visibility graph: %d nodes, %d edges, path %d points, %.2f m", n, n_edges, len(path),
              dist[1])
    return GraphPath(PathStatus.FOUND, path, float(dist[1]), "ok", n, n_edges)
