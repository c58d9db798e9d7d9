"""Pose refinement after the keypoint fit: a joint SE(3) least squares on all radial votes, and point-to-plane ICP.

Both start from the pose that `Scheme.fit_pose` gives (Kabsch on the voted keypoints, or PnP) and return a
`Refined` pose; poses map the model frame to the camera frame, x_cam = R x_model + t, in mm.

- `refine_radial_pose` (the radial scheme's pose fit, `RefineConfig.radial_lsq`): instead of trusting the
  trilaterated keypoints, fit the pose to every voter's radius at once. With voters p_n (camera mm), radii r_kn
  (mm) and model keypoints k_k, the residuals are

      e_kn = || R k_k + t - p_n || - r_kn            (K x N of them),

  minimised with a robust loss (`lsq_loss` "cauchy" (default) / "arctan" / "soft_l1" / "huber" / "linear" with
  scale `lsq_f_scale_mm`, 5 mm, the losses and cost of `scipy.optimize.least_squares`) by Levenberg-Marquardt on
  the 6 x 6 IRLS normal equations (`robust_lm`; scipy's trust-region solver gives the same optimum but takes an
  SVD of the K N x 6 Jacobian per step, several times slower here). The rotation is a rotation-vector increment on the left of the start
  rotation, about the keypoints' centroid, scaled by the keypoints' RMS radius so that its 3 unknowns are in mm as
  the translation's are; the Jacobian is analytic (the left Jacobian of SO(3)).
- `icp_point_to_plane` (`RefineConfig.icp`, any scheme): the posed model (points + normals) is aligned to the
  segment's depth points. Each iteration matches every segment point to its nearest model point among the model
  points facing the camera (n . ray < 0 with the ray from the camera centre to the posed model point: the back of
  the model cannot be seen, and matching it would pull thin objects through themselves; self-occlusion of
  camera-facing parts is not modelled), keeps the matches within the current correspondence distance and, of
  those, the `icp_trim` fraction closest, then takes one Huber-weighted (`icp_huber_mm`) Gauss-Newton step on the
  point-to-plane residuals n . (q - m) in the model frame. A step that does not lower the cost (below, at the same
  correspondence distance) is halved, up to 4 times; if none does, ICP stops. The correspondence distance shrinks
  geometrically (`icp_dist_decay`) from `icp_max_dist_mm` to `icp_min_dist_mm`, and straight to it once a step
  moves the segment by less than `icp_tol_mm`; ICP stops when a step at the narrowest distance moves less than
  that, or after `icp_iterations` steps.

ICP cost (`Refined.cost`, `Refined.costs`): the mean over the segment points of the Huber loss of the point-to-plane
residual for kept matches and the Huber loss of the current correspondence distance for the others (a truncated
cost: a point outside the gate counts as much as one at the gate).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import ConfigError

LSQ_LOSSES = ("soft_l1", "huber", "cauchy", "arctan", "linear")


def _check_bool(owner: str, name: str, value: object) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{owner}.{name} = {value!r}: must be True or False")


@dataclass(frozen=True)
class RefineConfig:
    """Pose refinement after the keypoint fit (`keygnet.pose.pipeline.PipelineConfig.refine`).

    radial_lsq: radial scheme, refine the Kabsch pose by the joint robust least squares on all radii (off by
        default: with the correlated vote errors of trained networks and of the benchmark's oracle it is worse than
        the Kabsch pose, docs/pose.md "Pose refinement"); lsq_loss one of LSQ_LOSSES (default cauchy: a redescending
        loss; soft_l1 and huber are biased by the one-sided random radii of outliers, see docs/pose.md "Pose
        refinement"), lsq_f_scale_mm its inlier scale (mm), lsq_max_nfev the most residual evaluations, lsq_tol
        the relative cost decrease, step or gradient at which it stops (`robust_lm`). With votes whose errors are
        correlated across voters it is worse than the Kabsch pose (docs/pose.md "Pose refinement").
    icp: any scheme, point-to-plane ICP of the posed model onto the segment (off by default; needs model points
        and normals, `keygnet.pose.pipeline.icp_model_points`); icp_iterations the most iterations; correspondence
        distance from icp_max_dist_mm, times icp_dist_decay per iteration, down to icp_min_dist_mm; icp_trim the
        fraction of the gated matches kept (closest first); icp_huber_mm the Huber scale of the residuals;
        icp_tol_mm stop when a step moves the segment by less (mm, RMS); icp_min_points the fewest kept matches
        for a step (fewer: ICP fails and the start pose stays).
    """

    radial_lsq: bool = False
    lsq_loss: str = "cauchy"
    lsq_f_scale_mm: float = 5.0
    lsq_max_nfev: int = 100
    lsq_tol: float = 1e-10
    icp: bool = False
    icp_iterations: int = 30
    icp_max_dist_mm: float = 20.0
    icp_min_dist_mm: float = 3.0
    icp_dist_decay: float = 0.85
    icp_trim: float = 0.9
    icp_huber_mm: float = 2.0
    icp_tol_mm: float = 1e-4
    icp_min_points: int = 12

    def __post_init__(self) -> None:
        from ..validation import check_choice, check_number

        o = "RefineConfig"
        _check_bool(o, "radial_lsq", self.radial_lsq)
        _check_bool(o, "icp", self.icp)
        check_choice(o, "lsq_loss", self.lsq_loss, LSQ_LOSSES)
        check_number(o, "lsq_f_scale_mm", self.lsq_f_scale_mm, 0, lo_open=True)
        check_number(o, "lsq_max_nfev", self.lsq_max_nfev, 1, integer=True)
        check_number(o, "lsq_tol", self.lsq_tol, 0, 1, lo_open=True, hi_open=True)
        check_number(o, "icp_iterations", self.icp_iterations, 1, integer=True)
        check_number(o, "icp_max_dist_mm", self.icp_max_dist_mm, 0, lo_open=True)
        check_number(o, "icp_min_dist_mm", self.icp_min_dist_mm, 0, self.icp_max_dist_mm, lo_open=True)
        check_number(o, "icp_dist_decay", self.icp_dist_decay, 0, 1, lo_open=True)
        check_number(o, "icp_trim", self.icp_trim, 0, 1, lo_open=True)
        check_number(o, "icp_huber_mm", self.icp_huber_mm, 0, lo_open=True)
        check_number(o, "icp_tol_mm", self.icp_tol_mm, 0, lo_open=True)
        check_number(o, "icp_min_points", self.icp_min_points, 6, integer=True)


class Refined(NamedTuple):
    """A refined pose, model to camera.

    R: (3, 3) rotation; t: (3,) mm (the start pose when ok is False)
    ok: the refinement ran and its pose is to be used
    cost: the final cost (radial: the robust cost 0.5 sum f^2 rho(e^2 / f^2), mm^2; ICP: the truncated mean Huber
        cost, mm^2)
    iterations: residual evaluations (radial) or accepted ICP steps
    costs: ICP, the cost (S,) after each accepted step, the start's first; empty for the radial fit
    """

    R: np.ndarray
    t: np.ndarray
    ok: bool
    cost: float
    iterations: int
    costs: tuple[float, ...] = ()


# ------------------------------------------------------------------------------------------------ SO(3)


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector w (3,) rad (Rodrigues)."""
    th = float(np.linalg.norm(w))
    W = _hat(w)
    if th < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(th) / th * W + (1.0 - np.cos(th)) / th ** 2 * W @ W


def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian (3, 3) of SO(3) at w: exp(w + d) ~ exp(J_l(w) d) exp(w) for small d."""
    th = float(np.linalg.norm(w))
    W = _hat(w)
    if th < 1e-6:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return np.eye(3) + (1.0 - np.cos(th)) / th ** 2 * W + (th - np.sin(th)) / th ** 3 * W @ W


# ------------------------------------------------------------------------------------------ radial LSQ


def robust_loss(z: np.ndarray, loss: str) -> tuple[np.ndarray, np.ndarray]:
    """rho(z) and rho'(z) of squared scaled residuals z >= 0, as scipy.optimize.least_squares defines them."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "soft_l1":
        s = np.sqrt(1.0 + z)
        return 2.0 * (s - 1.0), 1.0 / s
    if loss == "huber":
        big = z > 1.0
        sz = np.sqrt(np.where(big, z, 1.0))
        return np.where(big, 2.0 * sz - 1.0, z), np.where(big, 1.0 / sz, 1.0)
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z)
    if loss == "arctan":
        return np.arctan(z), 1.0 / (1.0 + z * z)
    raise ValueError(f"unknown loss {loss!r}; expected one of {', '.join(LSQ_LOSSES)}")


def robust_lm(fun, jac, x0: np.ndarray, loss: str, f_scale: float, max_nfev: int, tol: float
              ) -> tuple[np.ndarray, float, int]:
    """Minimise 0.5 sum f_scale^2 rho((f(x) / f_scale)^2) (scipy.optimize.least_squares's robust cost) by
    Levenberg-Marquardt on the IRLS normal equations (weights rho'): (x, cost, residual evaluations).

    Small dense problems only (a few unknowns): the normal equations are P x P, so a step costs one pass over the
    residuals, where scipy's trust-region solver takes an SVD of the whole Jacobian per step.
    Stops when the relative cost decrease or the relative step falls below tol, at a (numerically) zero cost or
    gradient, when the damping grows past 1e12 without a lower cost, or after max_nfev evaluations.
    """
    f2 = f_scale * f_scale

    def cost_of(r: np.ndarray) -> tuple[float, np.ndarray]:
        rho, drho = robust_loss(r * r / f2, loss)
        return 0.5 * f2 * float(rho.sum()), drho

    x = np.asarray(x0, np.float64).copy()
    r = fun(x)
    cost, w = cost_of(r)
    nfev, lam = 1, 1e-3
    while nfev < max_nfev:
        J = jac(x)
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        if not np.all(np.isfinite(H)) or cost <= 1e-24 * len(r) or np.max(np.abs(g)) <= tol * cost:
            break  # an exact fit (no step can lower a zero cost) or a stationary point
        d = np.diag(H).copy()
        d = np.where(d > 0, d, 1.0)
        while nfev < max_nfev:
            try:
                step = -np.linalg.solve(H + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                if lam > 1e12:
                    cost1 = np.inf
                    break
                continue
            r1 = fun(x + step)
            nfev += 1
            cost1, w1 = cost_of(r1)
            if np.isfinite(cost1) and cost1 <= cost:
                break
            lam *= 4.0
            if lam > 1e12:  # no step along the gradient lowers the cost: a minimum to rounding
                break
        else:
            break
        if not (np.isfinite(cost1) and cost1 <= cost):
            break
        small = np.linalg.norm(step) <= tol * (np.linalg.norm(x) + tol)
        flat = cost - cost1 <= tol * cost
        x, r, cost, w = x + step, r1, cost1, w1
        lam = max(lam / 3.0, 1e-12)
        if small or flat:
            break
    return x, cost, nfev


def _fail(R0: np.ndarray, t0: np.ndarray) -> Refined:
    return Refined(np.asarray(R0, np.float64).copy(), np.asarray(t0, np.float64).copy(), False, float("nan"), 0)


def refine_radial_pose(points_cam: np.ndarray, radii: np.ndarray, model_keypoints: np.ndarray, R0: np.ndarray,
                       t0: np.ndarray, config: RefineConfig = RefineConfig()) -> Refined:
    """The pose minimising the robust loss of || R k_k + t - p_n || - r_kn over all K x N radial votes.

    points_cam (N, 3) camera mm, radii (K, N) mm, model_keypoints (K, 3) model mm, start pose R0 (3, 3), t0 (3,) mm
    (the voted keypoints' Kabsch pose). Votes with a non-finite radius or point are left out; fewer than 6 votes
    or a non-finite start give ok=False and the start pose.
    """
    p = np.asarray(points_cam, np.float64).reshape(-1, 3)
    r = np.asarray(radii, np.float64)
    k = np.asarray(model_keypoints, np.float64).reshape(-1, 3)
    R0 = np.asarray(R0, np.float64)
    t0 = np.asarray(t0, np.float64)
    if r.shape != (len(k), len(p)):
        raise ValueError(f"radii must be (K, N) = ({len(k)}, {len(p)}), got {r.shape}")
    valid = np.isfinite(r) & np.all(np.isfinite(p), axis=1)[None, :]
    if valid.sum() < 6 or not (np.all(np.isfinite(R0)) and np.all(np.isfinite(t0)) and np.all(np.isfinite(k))):
        return _fail(R0, t0)
    kk, nn = np.nonzero(valid)
    P = np.ascontiguousarray(p[nn].T)  # (3, M) voters, one column per vote
    rad = r[kk, nn]
    c = k.mean(0)
    a0 = (k - c) @ R0.T  # keypoints about their centroid, start rotation (K, 3)
    L = float(np.sqrt(np.mean(np.sum((k - c) ** 2, axis=1))))
    L = L if L > 1e-9 else 1.0
    u0 = R0 @ c + t0  # posed centroid (3,)

    def diff(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = (a0 @ so3_exp(x[:3] / L).T + (u0 + x[3:]))[kk].T  # posed keypoint of each vote (3, M)
        d = a - P
        return d, np.sqrt(np.einsum("im,im->m", d, d))

    def fun(x: np.ndarray) -> np.ndarray:
        return diff(x)[1] - rad

    def jac(x: np.ndarray) -> np.ndarray:
        w = x[:3] / L
        d, dist = diff(x)
        e = d / np.maximum(dist, 1e-12)
        a = (a0 @ so3_exp(w).T)[kk].T  # (3, M) rotated keypoint offsets
        axe = np.stack([a[1] * e[2] - a[2] * e[1], a[2] * e[0] - a[0] * e[2], a[0] * e[1] - a[1] * e[0]])
        J = np.empty((len(rad), 6))
        J[:, :3] = axe.T @ (so3_left_jacobian(w) / L)  # d e_kn / d x_rot = (a x e)^T J_l(w) / L
        J[:, 3:] = e.T
        return J

    x, cost, nfev = robust_lm(fun, jac, np.zeros(6), config.lsq_loss, config.lsq_f_scale_mm, config.lsq_max_nfev,
                              config.lsq_tol)
    Rr = so3_exp(x[:3] / L) @ R0
    tr = u0 + x[3:] - Rr @ c
    if not (np.isfinite(cost) and np.all(np.isfinite(Rr)) and np.all(np.isfinite(tr))):
        return _fail(R0, t0)
    return Refined(Rr, tr, True, cost, nfev)


# ------------------------------------------------------------------------------------------------- ICP


def _huber(r: np.ndarray, delta: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


class _Matches(NamedTuple):
    q: np.ndarray  # (M, 3) kept segment points, model frame
    m: np.ndarray  # (M, 3) their model points
    n: np.ndarray  # (M, 3) model normals
    cost: float


def _match(p: np.ndarray, mpts: np.ndarray, mnrm: np.ndarray, R: np.ndarray, t: np.ndarray, gate: float,
           config: RefineConfig, trees: dict) -> _Matches | None:
    """Matches of segment points p (N, 3) camera to camera-facing model points under pose (R, t); None if too few.
    trees caches the KD-tree of the last visible set (it rarely changes between iterations)."""
    from scipy.spatial import cKDTree

    eye = -R.T @ t  # the camera centre in the model frame
    vis = np.einsum("vi,vi->v", mnrm, mpts - eye) < 0.0
    if vis.sum() < 3:
        return None
    key = np.packbits(vis).tobytes()
    if key not in trees:
        trees.clear()
        trees[key] = cKDTree(mpts[vis])
    q = (p - t) @ R  # R^T (p - t), (N, 3)
    d, j = trees[key].query(q, k=1, distance_upper_bound=gate)
    matched = np.flatnonzero(np.isfinite(d))
    if len(matched) < config.icp_min_points:
        return None
    keep = matched[np.argsort(d[matched], kind="stable")[:int(np.ceil(config.icp_trim * len(matched)))]]
    if len(keep) < config.icp_min_points:
        return None
    m = mpts[vis][j[keep]]
    n = mnrm[vis][j[keep]]
    res = np.einsum("mi,mi->m", n, q[keep] - m)
    cost = (_huber(res, config.icp_huber_mm).sum()
            + (len(p) - len(keep)) * float(_huber(np.array([gate]), config.icp_huber_mm)[0])) / len(p)
    return _Matches(q[keep], m, n, float(cost))


def icp_point_to_plane(points_cam: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray, R0: np.ndarray,
                       t0: np.ndarray, config: RefineConfig = RefineConfig()) -> Refined:
    """Robust point-to-plane ICP of the posed model onto a segment (see the module docstring).

    points_cam (N, 3) camera mm (the segment's depth points), model_points (V, 3) model mm with unit outward
    normals model_normals (V, 3), start pose R0 (3, 3), t0 (3,) mm. ok=False (and the start pose) when the start
    already has fewer than `icp_min_points` matches; later iterations with too few matches stop ICP.
    """
    p = np.asarray(points_cam, np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    mpts = np.asarray(model_points, np.float64).reshape(-1, 3)
    mnrm = np.asarray(model_normals, np.float64).reshape(-1, 3)
    if mnrm.shape != mpts.shape:
        raise ValueError(f"model_normals {mnrm.shape} must match model_points {mpts.shape}")
    mnrm = mnrm / np.maximum(np.linalg.norm(mnrm, axis=1, keepdims=True), 1e-12)
    R = np.asarray(R0, np.float64).copy()
    t = np.asarray(t0, np.float64).copy()
    if len(p) < config.icp_min_points or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return _fail(R, t)
    gate = config.icp_max_dist_mm
    trees: dict = {}
    cur = _match(p, mpts, mnrm, R, t, gate, config, trees)
    if cur is None:
        return _fail(R, t)
    costs = [cur.cost]
    steps = 0
    for _ in range(config.icp_iterations):
        cur = _match(p, mpts, mnrm, R, t, gate, config, trees)
        if cur is None:
            break
        c = cur.q.mean(0)
        qc = cur.q - c
        res = np.einsum("mi,mi->m", cur.n, cur.q - cur.m)
        a = np.abs(res)
        w = np.where(a <= config.icp_huber_mm, 1.0, config.icp_huber_mm / np.maximum(a, 1e-12))
        J = np.hstack([np.cross(qc, cur.n), cur.n])  # d res / d (omega, tau) of q' = exp(omega)(q - c) + c + tau
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * res)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.trace(H) / 6.0 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        accepted = False
        for alpha in (1.0, 0.5, 0.25, 0.125, 0.0625):
            A = so3_exp(alpha * delta[:3])
            b = c - A @ c + alpha * delta[3:]  # q' = A q + b  (model frame)
            R1 = R @ A.T
            t1 = t - R1 @ b
            nxt = _match(p, mpts, mnrm, R1, t1, gate, config, trees)
            if nxt is not None and nxt.cost <= cur.cost:
                accepted = True
                break
        if not accepted:
            break
        move = float(np.sqrt(np.mean(np.sum((qc @ A.T - qc + alpha * delta[3:]) ** 2, axis=1))))
        R, t = R1, t1
        steps += 1
        costs.append(nxt.cost)
        if move < config.icp_tol_mm:
            if gate <= config.icp_min_dist_mm:
                break
            gate = config.icp_min_dist_mm  # converged at a wide gate: go on at the narrowest
        else:
            gate = max(config.icp_min_dist_mm, gate * config.icp_dist_decay)
    return Refined(R, t, True, costs[-1], steps, tuple(costs))
