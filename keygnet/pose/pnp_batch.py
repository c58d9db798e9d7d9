"""PnP for many segments at once: OpenCV's EPnP per segment for the start, then a Levenberg-Marquardt refinement of
all of them in one compiled call.

`solve_pnp_batch` computes what `keygnet.pose.fitting.solve_pnp` does with its default config (EPnP, then LM on
the sum of squared reprojection errors of all points) for S problems in one call. The EPnP starts are OpenCV's (the
same call, so the same start); the refinement `refine_pnp_lm` is a damped Gauss-Newton on SE(3) (a left axis-angle
increment of the rotation, an additive one of the translation, Marquardt's diagonal scaling, a step kept only if it
lowers the cost), compiled with numba as a loop over problems, with the same steps as numpy array operations over
all problems beside it (`impl="numpy"`, the reference). From the same start it ends at the same minimum as OpenCV's
solvePnPRefineLM, or a slightly lower point of it, since it iterates to a tighter tolerance
(tests/test_pose_pnp_batch.py: never a higher cost, at most 1e-5 lower, poses within 0.05 deg and 0.5 mm at 3 px of
noise; the ADD(S) of the selection's fits equal to 1e-3 wherever the pose is near). A badly posed problem (large
noise, few points) may end elsewhere from the same start: 3 of the 1080 problems of benchmarks/bench_pnp.py, all
with 5 points (2 at a lower cost, 1 at a higher), which measures the speed against one OpenCV call per problem
(docs/performance.md).

The keypoint selection (keygnet.pose.selection) fits one pose per validation segment for every subset it scores;
for vector voting the per-segment OpenCV calls were most of the search's time.

Units: points in mm, pixels as keygnet.geometry.project gives them, poses model to camera (x_cam = R x + t).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np


class PoseFits(NamedTuple):
    """Poses fitted to S correspondence sets, model to camera.

    R: (S, 3, 3) rotation (the identity where ok is False)
    t: (S, 3) mm (zeros where ok is False)
    ok: (S,) whether a pose was found (at least 4 valid points, EPnP succeeded, finite, object in front)
    """

    R: np.ndarray
    t: np.ndarray
    ok: np.ndarray


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of axis-angle vectors w (..., 3) (radians; Rodrigues' formula, a series near 0)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    W = _skew(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]_x (..., 3, 3) of v (..., 3): [v]_x u = v x u."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _project(X: np.ndarray, u: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, w: np.ndarray):
    """Rotated points P = R X (S, N, 3), depths z (S, N), normalised image coordinates ab (S, N, 2) and the
    weighted reprojection residuals (S, N, 2) px (K upper triangular with last row (0, 0, 1))."""
    P = X @ R.transpose(0, 2, 1)
    c = P + t[:, None, :]
    z = c[..., 2]
    z = np.where(np.abs(z) > 1e-12, z, 1e-12)
    ab = c[..., :2] / z[..., None]
    px = np.empty_like(ab)
    px[..., 0] = K[:, None, 0, 0] * ab[..., 0] + K[:, None, 0, 1] * ab[..., 1] + K[:, None, 0, 2]
    px[..., 1] = K[:, None, 1, 1] * ab[..., 1] + K[:, None, 1, 2]
    return P, z, ab, (px - u) * w[..., None]


def _jacobian(P: np.ndarray, z: np.ndarray, ab: np.ndarray, K: np.ndarray, w: np.ndarray) -> np.ndarray:
    """d(residual)/d(rotation increment, translation increment) (S, N, 2, 6) at the current pose (left increment:
    R <- exp(w) R, so d(RX)/dw = -[RX]_x)."""
    a, b = ab[..., 0], ab[..., 1]
    P1, P2, P3 = P[..., 0], P[..., 1], P[..., 2]
    iz = 1.0 / z
    Jn = np.empty((*z.shape, 2, 6))  # d(a, b)/d(w, t)
    Jn[..., 0, 0] = -a * P2 * iz
    Jn[..., 0, 1] = (P3 + a * P1) * iz
    Jn[..., 0, 2] = -P2 * iz
    Jn[..., 0, 3] = iz
    Jn[..., 0, 4] = 0.0
    Jn[..., 0, 5] = -a * iz
    Jn[..., 1, 0] = -(P3 + b * P2) * iz
    Jn[..., 1, 1] = b * P1 * iz
    Jn[..., 1, 2] = P1 * iz
    Jn[..., 1, 3] = 0.0
    Jn[..., 1, 4] = iz
    Jn[..., 1, 5] = -b * iz
    J = np.empty_like(Jn)
    J[..., 0, :] = K[:, None, 0, 0, None] * Jn[..., 0, :] + K[:, None, 0, 1, None] * Jn[..., 1, :]
    J[..., 1, :] = K[:, None, 1, 1, None] * Jn[..., 1, :]
    return J * w[..., None, None]


IMPLS: tuple[str, ...] = ("auto", "numba", "numpy")
TOL = 1e-10  # refine_pnp_lm's default relative cost change at which a problem stops


def refine_pnp_lm(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                  valid: np.ndarray | None = None, iterations: int = 20, tol: float = TOL,
                  impl: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt refinement of S poses on their squared reprojection errors, batched.

    object_points (S, N, 3) mm or (N, 3) shared; image_points (S, N, 2) px; K (S, 3, 3) or (3, 3), upper triangular
    with last row (0, 0, 1) (a pinhole camera, skew allowed); R (S, 3, 3), t (S, 3) mm the starts; valid (S, N)
    bool (points left out of a problem: False; non-finite points are left out too). Returns (R, t) refined; a
    problem whose cost does not fall keeps its start. Iterates at most `iterations` times, stopping per problem when
    a step lowers its cost by less than `tol` relative, when the step is below 1e-12 rad and 1e-9 mm, or when its
    damping grows past 1e10. impl: "numba" (a compiled loop over problems), "numpy" (the same steps as array
    operations over all problems at once: the reference), "auto" (numba where installed).
    """
    if impl not in IMPLS:
        raise ValueError(f"refine_pnp_lm: impl {impl!r}; expected one of {', '.join(IMPLS)}")
    u = np.asarray(image_points, np.float64)
    S, N = u.shape[:2]
    X, Kb = _broadcast(object_points, K, S, N)
    w = np.ones((S, N), bool) if valid is None else np.asarray(valid, bool)
    R = np.array(R, np.float64, copy=True).reshape(S, 3, 3)
    t = np.array(t, np.float64, copy=True).reshape(S, 3)
    return _refine(X, u, Kb, w, R, t, iterations, tol, impl)


def _broadcast(object_points, K, S: int, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Object points (S, N, 3) and intrinsics (S, 3, 3), float64; K checked to be a pinhole camera's."""
    X = np.broadcast_to(np.asarray(object_points, np.float64), (S, N, 3))
    Kb = np.broadcast_to(np.asarray(K, np.float64), (S, 3, 3))
    if not (np.allclose(Kb[:, 2], [0.0, 0.0, 1.0]) and np.all(Kb[:, 1, 0] == 0.0)):
        raise ValueError("refine_pnp_lm: K must be upper triangular with last row (0, 0, 1)")
    return X, Kb


def _refine(X, u, Kb, valid, R, t, iterations, tol, impl):
    """refine_pnp_lm on checked arrays (R, t: float64 copies, refined in place): non-finite points are left out,
    then the compiled loop or the numpy reference."""
    from .. import jit

    finite = np.all(np.isfinite(u), -1) & np.all(np.isfinite(X), -1)
    w = (valid & finite).astype(np.float64)
    u = np.where(finite[..., None], u, 0.0)
    X = np.where(finite[..., None], X, 0.0)
    if impl == "numba" or (impl == "auto" and jit.available()):
        _compiled()(np.ascontiguousarray(X), np.ascontiguousarray(u), np.ascontiguousarray(Kb),
                    np.ascontiguousarray(w), R, t, int(iterations), float(tol))
        return R, t
    return _refine_numpy(X, u, Kb, w, R, t, int(iterations), float(tol))


def _refine_numpy(X, u, Kb, w, R, t, iterations, tol):
    """refine_pnp_lm's steps as array operations over all S problems (the reference of the compiled loop)."""
    S, N = u.shape[:2]
    P, z, ab, r = _project(X, u, Kb, R, t, w)
    cost = (r ** 2).sum((1, 2))
    lam = np.full(S, 1e-3)
    active = np.isfinite(cost)
    eye6 = np.eye(6)
    for _ in range(iterations):
        if not active.any():
            break
        J = _jacobian(P, z, ab, Kb, w).reshape(S, 2 * N, 6)
        H = np.einsum("ski,skj->sij", J, J)
        g = np.einsum("ski,sk->si", J, r.reshape(S, 2 * N))
        diag = np.einsum("sii->si", H)
        A = H + (lam[:, None] * np.maximum(diag, 1e-12))[..., None] * eye6
        A = np.where(active[:, None, None], A, eye6)
        try:
            step = -np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular system in some problem: solve one by one, stop that one
            step = np.zeros((S, 6))
            for s in np.flatnonzero(active):
                try:
                    step[s] = -np.linalg.solve(A[s], g[s])
                except np.linalg.LinAlgError:
                    active[s] = False
        step = np.where(active[:, None] & np.all(np.isfinite(step), -1, keepdims=True), step, 0.0)
        R_new = so3_exp(step[:, :3]) @ R
        t_new = t + step[:, 3:]
        P_n, z_n, ab_n, r_n = _project(X, u, Kb, R_new, t_new, w)
        cost_n = (r_n ** 2).sum((1, 2))
        accept = active & np.isfinite(cost_n) & (cost_n < cost)
        change = np.where(accept, (cost - cost_n) / np.maximum(cost, 1e-300), 0.0)
        a3 = accept[:, None, None]
        R, t = np.where(a3, R_new, R), np.where(accept[:, None], t_new, t)
        P, ab, r = np.where(a3, P_n, P), np.where(a3, ab_n, ab), np.where(a3, r_n, r)
        z = np.where(accept[:, None], z_n, z)
        cost = np.where(accept, cost_n, cost)
        lam = np.where(accept, lam * 0.1, lam * 10.0)
        tiny = (np.abs(step[:, :3]).max(1) < 1e-12) & (np.abs(step[:, 3:]).max(1) < 1e-9)  # rad, mm: converged
        active = active & ~(accept & (change < tol)) & ~tiny & (lam < 1e10) & (cost > 0)
    return R, t


def solve_pnp_batch(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray,
                    valid: np.ndarray | None = None, iterations: int = 20) -> PoseFits:
    """S PnP problems: OpenCV's EPnP start per problem, then `refine_pnp_lm` on all points of each, batched.

    object_points (S, N, 3) mm or (N, 3) shared by all; image_points (S, N, 2) px; K (S, 3, 3) or (3, 3);
    valid (S, N) bool, the points each problem uses (default: the finite ones). A problem with fewer than 4 valid
    points, a failed EPnP, a non-finite pose or the object's median depth <= 0 gets ok False (identity, zeros), as
    `keygnet.pose.fitting.solve_pnp` does.
    """
    import cv2

    u = np.asarray(image_points, np.float64)
    if u.ndim != 3 or u.shape[-1] != 2:
        raise ValueError(f"image_points must be (S, N, 2), got {u.shape}")
    S, N = u.shape[:2]
    X, Kb = _broadcast(object_points, K, S, N)
    good = np.all(np.isfinite(u), -1) & np.all(np.isfinite(X), -1)
    if valid is not None:
        good &= np.asarray(valid, bool)
    R = np.repeat(np.eye(3)[None], S, 0)
    t = np.zeros((S, 3))
    ok = np.zeros(S, bool)
    dist = np.zeros(5)
    Xc, uc = np.ascontiguousarray(X), np.ascontiguousarray(u)
    Kc = np.ascontiguousarray(Kb)
    full = good.all(1)
    for s in np.flatnonzero(good.sum(1) >= 4):
        if full[s]:
            xs, us = Xc[s], uc[s]
        else:
            xs, us = np.ascontiguousarray(Xc[s][good[s]]), np.ascontiguousarray(uc[s][good[s]])
        try:
            found, rvec, tvec = cv2.solvePnP(xs, us, Kc[s], dist, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:
            continue
        if found:
            R[s] = cv2.Rodrigues(rvec)[0]
            t[s] = tvec.ravel()
            ok[s] = True
    ok &= np.all(np.isfinite(R), (1, 2)) & np.all(np.isfinite(t), 1)
    if ok.any():
        idx = np.flatnonzero(ok)
        R[idx], t[idx] = _refine(X[idx], u[idx], Kb[idx], good[idx], R[idx], t[idx], iterations, TOL, "auto")
    ok &= np.all(np.isfinite(R), (1, 2)) & np.all(np.isfinite(t), 1)
    z = X @ R[:, 2, :, None] + t[:, 2:3, None]  # (S, N, 1) depths
    zmed = np.full(S, -1.0)
    zmed[ok] = np.nanmedian(np.where(good[ok], z[ok, :, 0], np.nan), axis=1)  # ok rows have >= 4 valid points
    ok &= zmed > 0
    R[~ok] = np.eye(3)
    t[~ok] = 0.0
    return PoseFits(R, t, ok)


@functools.cache
def _compiled():
    """_lm_kernel compiled, serial (a problem takes microseconds, less than handing work to threads), its helper
    _lm_cost compiled first (the kernel calls it as a global)."""
    import numba

    from .. import jit

    globals()["_lm_cost"] = numba.njit(cache=True, nogil=True)(_lm_cost)
    return jit.compile_kernel(_lm_kernel, parallel=False)


def _lm_cost(X, u, w, R, t, fx, sk, cx, fy, cy):  # pragma: no cover - compiled by numba
    c = 0.0
    for n in range(X.shape[0]):
        if w[n] == 0.0:
            continue
        x = R[0, 0] * X[n, 0] + R[0, 1] * X[n, 1] + R[0, 2] * X[n, 2] + t[0]
        y = R[1, 0] * X[n, 0] + R[1, 1] * X[n, 1] + R[1, 2] * X[n, 2] + t[1]
        z = R[2, 0] * X[n, 0] + R[2, 1] * X[n, 1] + R[2, 2] * X[n, 2] + t[2]
        if abs(z) <= 1e-12:
            z = 1e-12
        a, b = x / z, y / z
        ru = (fx * a + sk * b + cx - u[n, 0]) * w[n]
        rv = (fy * b + cy - u[n, 1]) * w[n]
        c += ru * ru + rv * rv
    return c


def _lm_kernel(X, u, K, w, R, t, iterations, tol):  # pragma: no cover - compiled by numba (jit.compile_kernel)
    """refine_pnp_lm per problem, in place on R (S, 3, 3) and t (S, 3): Gauss-Newton normal equations over the
    problem's points, Marquardt damping, a Cholesky solve of the 6x6 system, the same acceptance and stops."""
    S, N = u.shape[0], u.shape[1]
    for s in range(S):
        Rs = R[s].copy()
        ts = t[s].copy()
        fx, sk, cx, fy, cy = K[s, 0, 0], K[s, 0, 1], K[s, 0, 2], K[s, 1, 1], K[s, 1, 2]
        cost = _lm_cost(X[s], u[s], w[s], Rs, ts, fx, sk, cx, fy, cy)
        if not np.isfinite(cost):
            continue
        lam = 1e-3
        H = np.zeros((6, 6))
        g = np.zeros(6)
        J0 = np.zeros(6)
        J1 = np.zeros(6)
        L = np.zeros((6, 6))
        y = np.zeros(6)
        d = np.zeros(6)
        Rn = np.zeros((3, 3))
        for _ in range(iterations):
            H[:, :] = 0.0
            g[:] = 0.0
            for n in range(N):
                wn = w[s, n]
                if wn == 0.0:
                    continue
                P1 = Rs[0, 0] * X[s, n, 0] + Rs[0, 1] * X[s, n, 1] + Rs[0, 2] * X[s, n, 2]
                P2 = Rs[1, 0] * X[s, n, 0] + Rs[1, 1] * X[s, n, 1] + Rs[1, 2] * X[s, n, 2]
                P3 = Rs[2, 0] * X[s, n, 0] + Rs[2, 1] * X[s, n, 1] + Rs[2, 2] * X[s, n, 2]
                z = P3 + ts[2]
                if abs(z) <= 1e-12:
                    z = 1e-12
                a, b = (P1 + ts[0]) / z, (P2 + ts[1]) / z
                iz = 1.0 / z
                na = (-a * P2 * iz, (P3 + a * P1) * iz, -P2 * iz, iz, 0.0, -a * iz)
                nb = (-(P3 + b * P2) * iz, b * P1 * iz, P1 * iz, 0.0, iz, -b * iz)
                for i in range(6):
                    J0[i] = (fx * na[i] + sk * nb[i]) * wn
                    J1[i] = fy * nb[i] * wn
                ru = (fx * a + sk * b + cx - u[s, n, 0]) * wn
                rv = (fy * b + cy - u[s, n, 1]) * wn
                for i in range(6):
                    g[i] += J0[i] * ru + J1[i] * rv
                    for j in range(i + 1):
                        H[i, j] += J0[i] * J0[j] + J1[i] * J1[j]
            # Cholesky of H + lam * diag(max(diag H, 1e-12)) (lower triangle), then the two triangular solves
            good = True
            for i in range(6):
                for j in range(i + 1):
                    acc = H[i, j]
                    if i == j:
                        acc += lam * max(H[i, i], 1e-12)
                    for m in range(j):
                        acc -= L[i, m] * L[j, m]
                    if i == j:
                        if not acc > 0.0:
                            good = False
                            break
                        L[i, i] = np.sqrt(acc)
                    else:
                        L[i, j] = acc / L[j, j]
                if not good:
                    break
            if not good:
                break
            for i in range(6):
                acc = -g[i]
                for m in range(i):
                    acc -= L[i, m] * y[m]
                y[i] = acc / L[i, i]
            for i in range(5, -1, -1):
                acc = y[i]
                for m in range(i + 1, 6):
                    acc -= L[m, i] * d[m]
                d[i] = acc / L[i, i]
            if not np.all(np.isfinite(d)):
                break
            # R <- exp(d[:3]) R (Rodrigues), t <- t + d[3:]
            th = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if th < 1e-8:
                ca, cb = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0
            else:
                ca, cb = np.sin(th) / th, (1.0 - np.cos(th)) / (th * th)
            W = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
            E = np.eye(3) + ca * W + cb * (W @ W)
            for i in range(3):
                for j in range(3):
                    Rn[i, j] = E[i, 0] * Rs[0, j] + E[i, 1] * Rs[1, j] + E[i, 2] * Rs[2, j]
            tn = ts + d[3:]
            cn = _lm_cost(X[s], u[s], w[s], Rn, tn, fx, sk, cx, fy, cy)
            change = 0.0
            if np.isfinite(cn) and cn < cost:
                change = (cost - cn) / max(cost, 1e-300)
                Rs[:, :] = Rn
                ts[:] = tn
                cost = cn
                lam *= 0.1
                accepted = True
            else:
                lam *= 10.0
                accepted = False
            tiny = max(abs(d[0]), abs(d[1]), abs(d[2])) < 1e-12 and max(abs(d[3]), abs(d[4]), abs(d[5])) < 1e-9
            if (accepted and change < tol) or tiny or lam >= 1e10 or cost <= 0.0:
                break
        R[s] = Rs
        t[s] = ts
