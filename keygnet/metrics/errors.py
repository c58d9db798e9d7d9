"""Pose errors as the BOP toolkit defines them (bop_toolkit_lib.pose_error), vectorised over P poses.

Every function takes R (P, 3, 3) and t (P, 3) or (P, 3, 1) in mm (a single (3, 3) / (3,) pose gives a 0-d result),
numpy arrays or torch tensors, and returns the same kind (a tensor on the input's device; computed in float64 numpy,
no autograd). Model points are (N, 3) mm in the model frame, or a `ModelPoints` prepared once for repeated calls.

Exact rewrites, not approximations:
- ADD: mean_i |(R_e - R_g) p_i + (t_e - t_g)|.
- ADI / ADD-S: the nearest-neighbour distance is rigid-invariant, so the GT-posed points are moved into the
  estimate's model frame and searched among the model points prepared once per model: exact greedy walks on their
  Delaunay graph (`nn_walk`, numba), else one KD-tree (for an orthonormal R_e, see _ORTHO_TOL; other estimates take
  BOP's per-pose tree).
- MSSD: |A p + b| is convex in p, so its maximum over the points is reached on their convex hull; the squared
  distance is a quadratic form in p, evaluated for all (pose, symmetry) pairs by one matrix product.
- MSSD / MSPD: the minimum over symmetries prunes, exactly, every symmetry whose maximum over a subset of the
  points (a lower bound of its maximum over all points) already exceeds the full maximum of the best candidate.
"""

from __future__ import annotations

import functools
import sys
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

try:  # a faster exact KD-tree (C, OpenMP-parallel queries); scipy's serves when it is missing
    from pykdtree.kdtree import KDTree as _PyKDTree
except ImportError:  # pragma: no cover - pykdtree is a dependency; kept optional for platforms without its wheels
    _PyKDTree = None

from ..bop.render import Renderer, projected_bbox
from . import nn_walk
from .symmetry import stack_symmetries

#: VSD misalignment tolerances (fractions of the diameter) and BOP 19 correctness thresholds.
VSD_TAUS = np.arange(0.05, 0.51, 0.05)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # fractions of the diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # px at an image width of 640

_CHUNK_ELEMS = 1 << 21  # float64 elements per temporary block (16 MiB)
_CACHE_ELEMS = 1 << 15  # float64 elements per cache-resident block (256 KiB)
# max |R_e^T R_e - I| under which ADI takes the rigid rewrite: the singular values of R_e then lie within
# 1 +- 1.5 * 1e-7, and so does the ratio of every nearest-neighbour distance (and the mean) to BOP's
_ORTHO_TOL = 1e-7
# ADI builds the Delaunay graph of a model (about 0.2 s for 8k points, once per ModelPoints) for at least this many
# poses at once; fewer poses take the KD-tree unless the graph is already built
_WALK_MIN_POSES = 16


# ---------------------------------------------------------------------------------------------- array plumbing

def _torch():
    return sys.modules.get("torch")


def _is_tensor(x: Any) -> bool:
    torch = _torch()
    return torch is not None and isinstance(x, torch.Tensor)


def to_numpy(x: Any) -> np.ndarray:
    """A float64 numpy array from a numpy array, a torch tensor or a nested list."""
    if _is_tensor(x):
        return x.detach().to("cpu").double().numpy()
    return np.asarray(x, dtype=np.float64)


def _like(values: np.ndarray, ref: Any) -> Any:
    """Return values as the kind of ref: a tensor (ref's floating dtype, device) or a numpy array."""
    if _is_tensor(ref):
        torch = _torch()
        dtype = ref.dtype if ref.dtype.is_floating_point else torch.float64
        return torch.from_numpy(np.ascontiguousarray(values)).to(device=ref.device, dtype=dtype)
    return values


def _poses(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Validate and broadcast poses to (P, 3, 3), (P, 3); single is True for one (3, 3) estimate and GT."""
    Re, Rg = to_numpy(R_est), to_numpy(R_gt)
    te, tg = to_numpy(t_est), to_numpy(t_gt)
    single = Re.ndim == 2 and Rg.ndim == 2
    for name, R in (("R_est", Re), ("R_gt", Rg)):
        if R.shape[-2:] != (3, 3) or R.ndim not in (2, 3):
            raise ValueError(f"{name} must be (P, 3, 3) or (3, 3), got {R.shape}")
    for name, t in (("t_est", te), ("t_gt", tg)):
        if t.size % 3 or t.shape[-1] not in (1, 3) or (t.shape[-1] == 1 and t.shape[-2:] != (3, 1)):
            raise ValueError(f"{name} must be (P, 3), (P, 3, 1), (3,) or (3, 1), got {t.shape}")
    Re, Rg = Re.reshape(-1, 3, 3), Rg.reshape(-1, 3, 3)
    te, tg = te.reshape(-1, 3), tg.reshape(-1, 3)
    P = max(len(Re), len(Rg), len(te), len(tg))
    out = []
    for name, a in (("R_est", Re), ("t_est", te), ("R_gt", Rg), ("t_gt", tg)):
        if len(a) not in (1, P):
            raise ValueError(f"{name} holds {len(a)} poses, others {P}")
        out.append(np.broadcast_to(a, (P,) + a.shape[1:]) if len(a) == 1 else a)
    return out[0], out[1], out[2], out[3], single


def _finish(values: np.ndarray, single: bool, ref: Any) -> Any:
    return _like(values[0] if single else values, ref)


def _intrinsics(K: Any, P: int) -> np.ndarray:
    K = to_numpy(K)
    if K.shape == (3, 3):
        return np.broadcast_to(K, (P, 3, 3))
    if K.shape == (P, 3, 3) or K.shape == (1, 3, 3):
        return np.broadcast_to(K, (P, 3, 3))
    raise ValueError(f"K must be (3, 3) or (P, 3, 3) with P = {P}, got {K.shape}")


# ---------------------------------------------------------------------------------------------- model points

def _fps(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """Indices of k farthest-point samples of points (n, 3), starting at index start (deterministic)."""
    n = len(points)
    if k >= n:
        return np.arange(n)
    idx = np.empty(k, np.int64)
    idx[0] = start
    d = np.sum((points - points[start]) ** 2, axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.sum((points - points[idx[i]]) ** 2, axis=1))
    return idx


class ModelPoints:
    """Model points (N, 3) mm with what the errors reuse: convex hull, KD-tree, point subsets (built lazily)."""

    def __init__(self, pts: Any):
        arr = np.ascontiguousarray(to_numpy(pts))
        if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
            raise ValueError(f"model points must be (N, 3) with N >= 1, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("model points contain NaN or infinite values")
        self.pts = arr

    def __len__(self) -> int:
        return len(self.pts)

    @functools.cached_property
    def hull_index(self) -> np.ndarray:
        """Indices of the points on the convex hull (all points when the hull is degenerate)."""
        if len(self.pts) < 5:
            return np.arange(len(self.pts))
        try:
            return np.sort(ConvexHull(self.pts).vertices)
        except (QhullError, ValueError):
            return np.arange(len(self.pts))

    @functools.cached_property
    def center(self) -> np.ndarray:
        """Mean of the hull points (3,) mm, the origin of the centred quadratic features."""
        return self.pts[self.hull_index].mean(axis=0)

    @functools.cached_property
    def hull_features(self) -> np.ndarray:
        """Quadratic features (H, 10) of the centred hull points: x², y², z², xy, xz, yz, x, y, z, 1."""
        q = self.pts[self.hull_index] - self.center
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        return np.stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones_like(x)], axis=1)

    def hull_subset(self, k: int) -> np.ndarray:
        """Positions (into hull_index) of k well-spread hull points (farthest-point sampling, deterministic)."""
        cache = self.__dict__.setdefault("_subsets", {})
        if k not in cache:
            hull = self.pts[self.hull_index]
            start = int(np.argmax(np.sum((hull - self.center) ** 2, axis=1)))
            cache[k] = _fps(hull, k, start)
        return cache[k]

    @functools.cached_property
    def tree(self) -> cKDTree:
        """KD-tree of all points in the model frame."""
        return cKDTree(self.pts)

    @functools.cached_property
    def nn_index(self):
        """The nearest-neighbour index of nearest_distances: pykdtree's KD-tree when installed, else `tree`."""
        return _PyKDTree(self.pts) if _PyKDTree is not None else self.tree

    @functools.cached_property
    def query_points(self) -> np.ndarray:
        """All points (N, 3) mm in the order nn_index answers fastest: scipy's tree order (neighbouring queries
        share tree paths); pykdtree gains nothing from an order, so there the points as given."""
        return self.pts if _PyKDTree is not None else self.pts[self.tree.indices]

    @functools.cached_property
    def delaunay(self) -> nn_walk.DelaunayGraph | None:
        """Delaunay graph of the distinct points for exact nearest-neighbour walks (None: degenerate points)."""
        return nn_walk.delaunay_graph(self.pts)

    @functools.cached_property
    def walk_queries(self) -> np.ndarray:
        """All points (N, 3) mm in a spatially coherent order (`tree`'s leaf order, nn_walk.coherent_order), so
        that each walk starts next to its end."""
        return np.ascontiguousarray(self.pts[self.tree.indices])

    def nearest_distances(self, queries: np.ndarray, workers: int = 1) -> np.ndarray:
        """Exact distance (mm) from each query (M, 3) mm, model frame, to its nearest model point: (M,).

        pykdtree's KD-tree when installed (its queries run on OMP_NUM_THREADS threads, all cores by default),
        else scipy's cKDTree with `workers` threads; both exact (float64).
        """
        q = np.ascontiguousarray(queries, dtype=np.float64)
        if isinstance(self.nn_index, cKDTree):
            return self.nn_index.query(q, k=1, workers=workers)[0]
        return self.nn_index.query(q, k=1)[0]


def as_model_points(pts: Any) -> ModelPoints:
    """pts as ModelPoints (returned unchanged when it already is one)."""
    return pts if isinstance(pts, ModelPoints) else ModelPoints(pts)


def _min_over_syms(P: int, S: int, evaluate: Callable[[np.ndarray, np.ndarray, np.ndarray | None], np.ndarray],
                   subset: np.ndarray | None) -> np.ndarray:
    """min over s of evaluate(p, s, all points) for each p, pruning with evaluate(p, s, subset) as lower bound."""
    if S == 1:
        return evaluate(np.arange(P), np.zeros(P, np.int64), None)
    pp = np.repeat(np.arange(P), S)
    ss = np.tile(np.arange(S), P)
    if subset is None:
        return evaluate(pp, ss, None).reshape(P, S).min(axis=1)
    lower = evaluate(pp, ss, subset).reshape(P, S)
    best = np.argmin(lower, axis=1)
    upper = evaluate(np.arange(P), best, None)
    cand = lower < upper[:, None]
    cand[np.arange(P), best] = False
    pc, sc = np.nonzero(cand)
    if len(pc):
        np.minimum.at(upper, pc, evaluate(pc, sc, None))
    return upper


# ---------------------------------------------------------------------------------------------- ADD / ADI

def add(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, pts: Any) -> Any:
    """ADD (Hinterstoisser): mean distance of corresponding model points, mm: poses (P, ...) -> (P,)."""
    Re, te, Rg, tg, single = _poses(R_est, t_est, R_gt, t_gt)
    X = as_model_points(pts).pts
    A = Re - Rg
    b = te - tg
    P, N = len(A), len(X)
    out = np.empty(P)
    step = max(1, _CHUNK_ELEMS // (3 * N))
    for i in range(P):  # one pose at a time: the (3, N) block stays in cache, faster than one big product
        D = A[i] @ X.T
        D += b[i][:, None]
        D *= D
        out[i] = np.sqrt(D[0] + D[1] + D[2]).mean()
    return _finish(out, single, R_est)


def adi(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, pts: Any, workers: int = 1) -> Any:
    """ADI / ADD-S: mean distance from each GT-posed point to the nearest estimate-posed point, mm -> (P,)."""
    Re, te, Rg, tg, single = _poses(R_est, t_est, R_gt, t_gt)
    mp = as_model_points(pts)
    X = mp.pts
    # y = R_e^T (R_g x + t_g - t_e): the GT-posed points in the estimate's model frame (distances unchanged)
    R_rel = np.matmul(Re.transpose(0, 2, 1), Rg)
    t_rel = np.einsum("pji,pj->pi", Re, tg - te)
    P, N = len(Re), len(X)
    out = np.empty(P)
    # rigid invariance needs an orthonormal R_e; others (e.g. a GT composed with a stored, slightly non-orthonormal
    # symmetry) take BOP's own path: a tree on the estimate-posed points
    dev = np.abs(np.matmul(Re.transpose(0, 2, 1), Re) - np.eye(3)).max(axis=(1, 2))
    rigid = np.nonzero(dev <= _ORTHO_TOL)[0]
    for i in np.nonzero(dev > _ORTHO_TOL)[0]:
        pe = X @ Re[i].T + te[i]
        pg = X @ Rg[i].T + tg[i]
        out[i] = cKDTree(pe).query(pg, k=1, workers=workers)[0].mean()
    if len(rigid) and _use_walk(mp, len(rigid)):
        out[rigid] = nn_walk.mean_nn_distance(mp.delaunay, mp.walk_queries, R_rel[rigid], t_rel[rigid])
        return _finish(out, single, R_est)
    step = max(1, _CHUNK_ELEMS // (3 * N))
    Xq = mp.query_points  # the order only changes the speed: the mean over the points is the same
    for s in range(0, len(rigid), step):
        idx = rigid[s:s + step]
        Y = np.matmul(Xq[None], R_rel[idx].transpose(0, 2, 1)) + t_rel[idx, None, :]
        out[idx] = mp.nearest_distances(Y.reshape(-1, 3), workers).reshape(-1, N).mean(axis=1)
    return _finish(out, single, R_est)


add_s = adi


def _use_walk(mp: ModelPoints, n_poses: int) -> bool:
    """Whether ADI takes the Delaunay walk (numba installed, graph built or worth building, points not degenerate)."""
    if not nn_walk.available():
        return False
    if "delaunay" not in mp.__dict__ and n_poses < _WALK_MIN_POSES:
        return False
    return mp.delaunay is not None


def add_or_adi(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, pts: Any, symmetric: bool) -> Any:
    """ADD(S): ADI for a symmetric object, ADD otherwise, mm -> (P,)."""
    f = adi if symmetric else add
    return f(R_est, t_est, R_gt, t_gt, pts)


# ---------------------------------------------------------------------------------------------- MSSD / MSPD

def mssd(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, pts: Any, syms: Any = None) -> Any:
    """MSSD: min over symmetries of the max distance of corresponding points, mm -> (P,); syms as BOP's list."""
    Re, te, Rg, tg, single = _poses(R_est, t_est, R_gt, t_gt)
    SR, St = stack_symmetries(syms)
    mp = as_model_points(pts)
    F_all = mp.hull_features
    c = mp.center

    def evaluate(p: np.ndarray, s: np.ndarray, subset: np.ndarray | None) -> np.ndarray:
        F = F_all if subset is None else F_all[subset]
        out = np.empty(len(p))
        step = max(1, _CHUNK_ELEMS // max(len(F), 1))
        for a in range(0, len(p), step):
            pi, si = p[a:a + step], s[a:a + step]
            A = Re[pi] - np.matmul(Rg[pi], SR[si])
            b = te[pi] - (np.einsum("qij,qj->qi", Rg[pi], St[si]) + tg[pi])
            b = b + np.einsum("qij,j->qi", A, c)
            M = np.matmul(A.transpose(0, 2, 1), A)
            v = np.einsum("qji,qj->qi", A, b)
            W = np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], 2 * M[:, 0, 1], 2 * M[:, 0, 2], 2 * M[:, 1, 2],
                          2 * v[:, 0], 2 * v[:, 1], 2 * v[:, 2], np.einsum("qi,qi->q", b, b)], axis=0)
            out[a:a + step] = (F @ W).max(axis=0)
        return out

    sq = _min_over_syms(len(Re), len(SR), evaluate, mp.hull_subset(32) if len(SR) > 1 else None)
    return _finish(np.sqrt(np.maximum(sq, 0.0)), single, R_est)


def _projections(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates u, v (q, n) and depth z (q, n) of points X (n, 3) under projection matrices P (q, 3, 4)."""
    h = np.matmul(P[:, :, :3], X.T) + P[:, :, 3:]
    return h[:, 0] / h[:, 2], h[:, 1] / h[:, 2], h[:, 2]


def mspd(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, K: Any, pts: Any, syms: Any = None) -> Any:
    """MSPD: min over symmetries of the max distance of corresponding projections, px -> (P,); K (3,3) or (P,3,3)."""
    Re, te, Rg, tg, single = _poses(R_est, t_est, R_gt, t_gt)
    SR, St = stack_symmetries(syms)
    mp = as_model_points(pts)
    X_all = mp.pts
    Ks = _intrinsics(K, len(Re))
    hull_pos = mp.hull_index

    def evaluate(p: np.ndarray, s: np.ndarray, subset: np.ndarray | None) -> np.ndarray:
        X = X_all if subset is None else X_all[hull_pos[subset]]
        out = np.empty(len(p))
        # small blocks: the (q, 3, n) projections stay in cache, which beats one large product
        step = max(1, _CACHE_ELEMS // (3 * len(X)))
        for a in range(0, len(p), step):
            pi, si = p[a:a + step], s[a:a + step]
            Kp = Ks[pi]
            P_est = np.matmul(Kp, np.concatenate([Re[pi], te[pi][:, :, None]], axis=2))  # (q, 3, 4)
            G = np.matmul(Rg[pi], SR[si])
            g = np.einsum("qij,qj->qi", Rg[pi], St[si]) + tg[pi]
            P_gt = np.matmul(Kp, np.concatenate([G, g[:, :, None]], axis=2))
            ue, ve, _ = _projections(P_est, X)
            ug, vg, _ = _projections(P_gt, X)
            ue -= ug
            ve -= vg
            ue *= ue
            ve *= ve
            ue += ve
            out[a:a + step] = ue.max(axis=1)
        return out

    sq = _min_over_syms(len(Re), len(SR), evaluate, mp.hull_subset(64) if len(SR) > 1 else None)
    return _finish(np.sqrt(sq), single, R_est)


# ---------------------------------------------------------------------------------------------- rotation / translation

def rotation_error(R_est: Any, R_gt: Any) -> Any:
    """Rotation error (BOP `re`): angle of R_est R_gt^T in degrees, (P, 3, 3) pairs -> (P,)."""
    Re, Rg = to_numpy(R_est), to_numpy(R_gt)
    single = Re.ndim == 2 and Rg.ndim == 2
    Re, Rg = np.broadcast_arrays(Re.reshape(-1, 3, 3), Rg.reshape(-1, 3, 3))
    cos = 0.5 * (np.einsum("pij,pij->p", Re, Rg) - 1.0)
    out = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return _finish(out, single, R_est)


def translation_error(t_est: Any, t_gt: Any) -> Any:
    """Translation error (BOP `te`): |t_gt - t_est| in mm, (P, 3) -> (P,)."""
    te, tg = to_numpy(t_est), to_numpy(t_gt)
    single = te.size == 3 and tg.size == 3
    te, tg = np.broadcast_arrays(te.reshape(-1, 3), tg.reshape(-1, 3))
    return _finish(np.linalg.norm(tg - te, axis=1), single, t_est)


re = rotation_error
te = translation_error


# ---------------------------------------------------------------------------------------------- VSD

def depth_to_distance_bop(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """Distance along the ray (mm) of a depth crop whose top-left pixel is (x0, y0), as BOP's depth_im_to_dist_im."""
    h, w = depth.shape
    xs = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((xs[None, :] * d) ** 2 + (ys[:, None] * d) ** 2 + d ** 2)


def estimate_visib_mask(d_test: np.ndarray, d_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP 19 visibility: model pixels not behind the scene by more than delta, or where the scene has no depth."""
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_model > 0)


def estimate_visib_mask_gt(d_test: np.ndarray, d_gt: np.ndarray, delta: float) -> np.ndarray:
    """Visible mask of the GT-posed model (BOP's estimate_visib_mask_gt, mode bop19)."""
    return estimate_visib_mask(d_test, d_gt, delta)


def estimate_visib_mask_est(d_test: np.ndarray, d_est: np.ndarray, visib_gt: np.ndarray, delta: float) -> np.ndarray:
    """Visible mask of the estimate (BOP's estimate_visib_mask_est): its own test, plus where the GT is visible."""
    visib_est = estimate_visib_mask(d_test, d_est, delta)
    return np.logical_or(visib_est, np.logical_and(visib_gt, d_est > 0))


def vsd_from_distances(dist_test: np.ndarray, dist_gt: np.ndarray, dist_est: np.ndarray, delta: float,
                       taus: Sequence[float], diameter: float | None = None, cost_type: str = "step") -> np.ndarray:
    """VSD (T,) from distance images (any common crop) of the scene, the GT render and the estimate render."""
    visib_gt = estimate_visib_mask_gt(dist_test, dist_gt, delta)
    visib_est = estimate_visib_mask_est(dist_test, dist_est, visib_gt, delta)
    inter = np.logical_and(visib_gt, visib_est)
    union_count = int(np.logical_or(visib_gt, visib_est).sum())
    taus = np.asarray(taus, dtype=np.float64)
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if diameter is not None:
        dists = dists / diameter
    if cost_type == "step":
        costs = (dists[None, :] >= taus[:, None]).sum(axis=1).astype(np.float64)
    elif cost_type == "tlinear":
        costs = np.minimum(dists[None, :] / taus[:, None], 1.0).sum(axis=1)
    else:
        raise ValueError(f"unknown VSD cost type {cost_type!r} (step or tlinear)")
    return (costs + comp_count) / float(union_count)


def _union_box(a: tuple | None, b: tuple | None) -> tuple[int, int, int, int] | None:
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def render_depth_crop(renderer: Renderer, obj_id: int, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                      height: int, box: tuple[int, int, int, int]) -> np.ndarray:
    """Depth (mm, 0 = miss) of one posed model inside box (x0, y0, x1, y1); the same rays as Renderer.render."""
    x0, y0, x1, y1 = box
    out = np.zeros((y1 - y0, x1 - x0))
    own = projected_bbox(renderer.model(obj_id).vertices, R, t, K, width, height)
    if own is None:
        return out
    ox0, oy0, ox1, oy1 = max(own[0], x0), max(own[1], y0), min(own[2], x1), min(own[3], y1)
    if ox1 <= ox0 or oy1 <= oy0:
        return out
    vs, us = np.mgrid[oy0:oy1, ox0:ox1]
    us, vs = us.ravel(), vs.ravel()
    d_cam = np.stack([us + 0.5, vs + 0.5, np.ones(len(us))], axis=1) @ np.linalg.inv(K).T
    d_cam /= d_cam[:, 2:3]
    hit = renderer.caster(obj_id).cast(np.broadcast_to(-R.T @ t, d_cam.shape), d_cam @ R)
    ok = hit["tri"] >= 0
    out[vs[ok] - y0, us[ok] - x0] = hit["t"][ok]
    return out


def vsd(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, depth_test: Any, K: Any, renderer: Renderer, obj_id: int,
        diameter: float, delta: float = 15.0, taus: Sequence[float] = VSD_TAUS, normalized_by_diameter: bool = True,
        cost_type: str = "step") -> Any:
    """VSD (BOP): (P, T) errors in [0, 1] per tau, from the measured depth (H, W) mm and ray-cast renders."""
    Re, te_, Rg, tg, single = _poses(R_est, t_est, R_gt, t_gt)
    depth = to_numpy(depth_test)
    Km = to_numpy(K).reshape(3, 3)
    height, width = depth.shape
    taus = np.asarray(taus, dtype=np.float64)
    verts = renderer.model(obj_id).vertices
    out = np.ones((len(Re), len(taus)))
    for i in range(len(Re)):
        box = _union_box(projected_bbox(verts, Re[i], te_[i], Km, width, height),
                         projected_bbox(verts, Rg[i], tg[i], Km, width, height))
        if box is None:
            continue
        x0, y0, x1, y1 = box
        d_est = render_depth_crop(renderer, obj_id, Re[i], te_[i], Km, width, height, box)
        d_gt = render_depth_crop(renderer, obj_id, Rg[i], tg[i], Km, width, height, box)
        dist_test = depth_to_distance_bop(depth[y0:y1, x0:x1], Km, x0, y0)
        dist_est = depth_to_distance_bop(d_est, Km, x0, y0)
        dist_gt = depth_to_distance_bop(d_gt, Km, x0, y0)
        out[i] = vsd_from_distances(dist_test, dist_gt, dist_est, delta, taus,
                                    diameter if normalized_by_diameter else None, cost_type)
    return _finish(out, single, R_est)


def overlapping_sphere_projections(radius: float, p1: np.ndarray, p2: np.ndarray) -> bool:
    """BOP's approximate test that the projections of two spheres of this radius centred at p1, p2 (mm) overlap."""
    p1 = np.asarray(p1, np.float64).reshape(3)
    p2 = np.asarray(p2, np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    proj_dist = float(np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2]))
    return proj_dist < radius * (1.0 / p1[2] + 1.0 / p2[2])


__all__ = [
    "VSD_TAUS", "VSD_THRESHOLDS", "MSSD_THRESHOLDS", "MSPD_THRESHOLDS", "ModelPoints", "as_model_points",
    "add", "adi", "add_s", "add_or_adi", "mssd", "mspd", "rotation_error", "translation_error", "re", "te", "vsd",
    "vsd_from_distances", "estimate_visib_mask_gt", "estimate_visib_mask_est", "depth_to_distance_bop",
    "render_depth_crop", "overlapping_sphere_projections", "to_numpy",
]
