"""Exact nearest-neighbour distances of rigidly moved model points, by greedy walks on the Delaunay graph (numba).

The Voronoi cell of a point is the intersection of the half-spaces closer to it than to each of its Delaunay
neighbours, so a walk that moves to a strictly closer Delaunay neighbour until none is closer ends at a nearest
point: exact, with no search radius to rule out. The model points moved by one rigid motion are queried in a
spatially coherent order, each walk starting from the previous query's nearest point, so a walk is a step or two.
Used by `keygnet.metrics.adi` (ADD-S); see docs/metrics.md, "Speed".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from .. import jit

#: most points left out of the triangulation (Qhull's "coplanar" points) that every query checks one by one
MAX_LEFT_OUT = 64


@dataclass(frozen=True)
class DelaunayGraph:
    """Delaunay neighbours of the distinct model points, as CSR, plus the points the triangulation left out."""

    points: np.ndarray  # (U, 3) float64 mm, the distinct model points
    indptr: np.ndarray  # (U + 1,) int64: the neighbours of point i are indices[indptr[i]:indptr[i + 1]]
    indices: np.ndarray  # (E,) int64
    left_out: np.ndarray  # (L,) int64, points of `points` not in the triangulation, checked by every query


def available() -> bool:
    """Whether numba is installed (without it `adi` uses a KD-tree)."""
    return jit.available()


def delaunay_graph(pts: np.ndarray) -> DelaunayGraph | None:
    """The Delaunay graph of the distinct points of pts (N, 3) mm, or None when Qhull cannot triangulate them
    (fewer than 5 distinct points, all coplanar) or leaves more than MAX_LEFT_OUT of them out."""
    uniq = np.unique(np.asarray(pts, dtype=np.float64), axis=0)
    if len(uniq) < 5:
        return None
    try:
        tri = Delaunay(uniq)
    except (QhullError, ValueError):
        return None
    indptr, indices = tri.vertex_neighbor_vertices
    left_out = np.unique(tri.coplanar[:, 0]) if len(tri.coplanar) else np.zeros(0, np.int64)
    if len(left_out) > MAX_LEFT_OUT:
        return None
    return DelaunayGraph(np.ascontiguousarray(uniq), indptr.astype(np.int64), indices.astype(np.int64),
                         left_out.astype(np.int64))


def coherent_order(pts: np.ndarray) -> np.ndarray:
    """pts (N, 3) reordered so that consecutive points are close (a KD-tree's leaf order): (N, 3)."""
    return np.ascontiguousarray(pts[cKDTree(pts).indices])


def mean_nn_distance(graph: DelaunayGraph, queries: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """For each rigid motion p: mean over the queries q (N, 3) mm of the distance from R_p q + t_p to the nearest
    graph point, mm: R (P, 3, 3), t (P, 3) -> (P,). Exact (float64); queries in coherent_order walk fastest."""
    q, R, t = (np.ascontiguousarray(a, dtype=np.float64) for a in (queries, R, t))
    return jit.compile_kernel(_walk_mean)(q, R, t, graph.points, graph.indptr, graph.indices, graph.left_out)


_prange = range  # numba.prange once compiled (keygnet.jit.compile_kernel)


def _walk_mean(Q, R, t, X, indptr, indices, left_out):  # pragma: no cover - compiled by numba (jit.compile_kernel)
    P, N = R.shape[0], Q.shape[0]
    out = np.empty(P)
    for p in _prange(P):
        r00, r01, r02 = R[p, 0, 0], R[p, 0, 1], R[p, 0, 2]
        r10, r11, r12 = R[p, 1, 0], R[p, 1, 1], R[p, 1, 2]
        r20, r21, r22 = R[p, 2, 0], R[p, 2, 1], R[p, 2, 2]
        t0, t1, t2 = t[p, 0], t[p, 1], t[p, 2]
        v = 0
        acc = 0.0
        for i in range(N):
            q0, q1, q2 = Q[i, 0], Q[i, 1], Q[i, 2]
            y0 = r00 * q0 + r01 * q1 + r02 * q2 + t0
            y1 = r10 * q0 + r11 * q1 + r12 * q2 + t1
            y2 = r20 * q0 + r21 * q1 + r22 * q2 + t2
            d0, d1, d2 = X[v, 0] - y0, X[v, 1] - y1, X[v, 2] - y2
            best = d0 * d0 + d1 * d1 + d2 * d2
            while True:  # to the closest strictly closer neighbour, until none is closer
                nxt = -1
                for k in range(indptr[v], indptr[v + 1]):
                    u = indices[k]
                    e0, e1, e2 = X[u, 0] - y0, X[u, 1] - y1, X[u, 2] - y2
                    dd = e0 * e0 + e1 * e1 + e2 * e2
                    if dd < best:
                        best = dd
                        nxt = u
                if nxt < 0:
                    break
                v = nxt
            for k in range(left_out.shape[0]):
                u = left_out[k]
                e0, e1, e2 = X[u, 0] - y0, X[u, 1] - y1, X[u, 2] - y2
                dd = e0 * e0 + e1 * e1 + e2 * e2
                if dd < best:
                    best = dd
            acc += np.sqrt(best)
        out[p] = acc / N
    return out


