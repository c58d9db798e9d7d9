"""The vote error of a trained network, measured in the oracle's terms, and the oracle noise fitted to it.

The oracle (keygnet.pose.oracle) says: voter i votes exactly for a displaced keypoint k + e_i, with
e_i = sigma_i (sqrt(shared) z + sqrt(1 - shared) z_i), sigma_i = noise_mm + noise_per_100mm ||k - p_i|| / 100, and a
fraction of outliers. A network's votes are read the same way: each scheme turns a vote error into residuals
r_i = J_i e_i (`Scheme.displacement_residuals`: offset J = I; radial the direction to the keypoint; vector the
image-plane normal of the ray). Then, over all validation segments and keypoints (`fit_noise_model`):

1. sigma(d): the robust scale (1.4826 x median |r|) of the residuals in bins of voter-keypoint distance d, fitted
   by weighted least squares as a + b d / 100 (a, b >= 0);
2. outliers: votes with a residual beyond `outlier_z` sigma(d) (their fraction);
3. shared: per segment and keypoint, the inliers' residuals in units of sigma(d) are split into the least-squares
   common displacement (J_i z) and the rest; shared = the common part's variance over the total.

Per segment and keypoint the same split gives the table's columns (`VoteErrorSamples`, in mm): the shared part, the
per-voter part, the outlier rate, against the mean voter-keypoint distance, the keypoint's distance from the
visible surface (its nearest voter), the visible fraction, and the keypoint's cross-view W1 (`cross_view_w1`: how
alike its distance distributions look from segment to segment, the quantity the paper's loss makes small).
`w1_beyond_distance` tests whether W1 explains the vote error beyond what the distance explains.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from ..errors import ConfigError, DataError


@dataclass(frozen=True)
class NoiseModel:
    """Oracle noise fitted to a network (keygnet.pose.oracle.OracleConfig's parameters) and the fit's bins.

    bins: per distance bin (d_low mm, d_high mm, residuals, robust sigma mm)
    """

    scheme: str
    noise_mm: float
    noise_per_100mm: float
    shared: float
    outlier_fraction: float
    samples: int = 0
    bins: tuple[tuple[float, float, int, float], ...] = ()
    source: str = ""

    def __post_init__(self) -> None:
        from ..validation import check_number
        from .schemes import get_scheme

        get_scheme(self.scheme)
        check_number("NoiseModel", "noise_mm", self.noise_mm, 0.0, 1e5)
        check_number("NoiseModel", "noise_per_100mm", self.noise_per_100mm, 0.0, 1e5)
        check_number("NoiseModel", "shared", self.shared, 0.0, 1.0)
        check_number("NoiseModel", "outlier_fraction", self.outlier_fraction, 0.0, 1.0, hi_open=True)
        check_number("NoiseModel", "samples", self.samples, 0, integer=True)
        object.__setattr__(self, "bins", tuple(tuple(b) for b in self.bins))

    def oracle_config(self, seed: int = 0) -> Any:
        """The OracleConfig of this noise."""
        from .oracle import OracleConfig

        return OracleConfig(self.noise_mm, self.noise_per_100mm, self.outlier_fraction, seed, self.shared)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["bins"] = [list(b) for b in self.bins]
        d["format"] = "keygnet-noise-model-1"
        return d

    def save(self, path: str | Path) -> Path:
        from ..fileio import write_json

        return write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> NoiseModel:
        """A noise model file; a missing, malformed or out-of-range one raises an error naming the file."""
        from ..fileio import read_json

        d = read_json(path)
        if not isinstance(d, dict) or d.get("format") != "keygnet-noise-model-1":
            raise DataError(path, "not a keygnet noise model (format keygnet-noise-model-1)")
        keys = ("scheme", "noise_mm", "noise_per_100mm", "shared", "outlier_fraction", "samples", "bins", "source")
        try:
            return cls(**{k: d[k] for k in keys if k in d})
        except (ConfigError, TypeError) as exc:
            raise DataError(path, str(exc)) from None


class VoteErrorSamples(NamedTuple):
    """Per segment and keypoint (S, K), mm: the shared and per-voter parts of the vote error (RMS per component, in
    the oracle's displacement terms), the outlier rate, the mean and the smallest voter-keypoint distance (the
    latter: the keypoint's distance from the visible surface), and per segment (S,) the object and visible fraction."""

    shared: np.ndarray
    per_voter: np.ndarray
    outliers: np.ndarray
    distance: np.ndarray
    surface: np.ndarray
    obj_ids: np.ndarray
    visib_fract: np.ndarray


class _Residuals(NamedTuple):
    r: list[np.ndarray]  # per segment (K, N, C)
    J: list[np.ndarray]  # per segment (K, N, C, 3)
    d: list[np.ndarray]  # per segment (K, N) voter-keypoint distance mm


def _residuals(scheme: str, pred: np.ndarray, gt: np.ndarray, points_cam: np.ndarray, kps_cam: np.ndarray,
               K: np.ndarray) -> _Residuals:
    from .schemes import get_scheme

    sch = get_scheme(scheme)
    rs, Js, ds = [], [], []
    for s in range(len(pred)):
        disp = sch.displacement_residuals(pred[s:s + 1], gt[s:s + 1], points_cam[s:s + 1], kps_cam[s:s + 1],
                                          K[s:s + 1])
        rs.append(np.asarray(disp.residuals[0], np.float64))
        Js.append(np.asarray(disp.jacobian[0], np.float64))
        ds.append(np.linalg.norm(kps_cam[s][:, None, :] - points_cam[s][None, :, :], axis=-1))
    return _Residuals(rs, Js, ds)


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x))) if x.size else float("nan")


def _fit_sigma(d: np.ndarray, r: np.ndarray, bins: int) -> tuple[float, float, list[tuple[float, float, int, float]]]:
    """a, b of sigma = a + b d / 100 from the robust scale per distance-quantile bin (d (V,), r (V, C))."""
    edges = np.unique(np.quantile(d, np.linspace(0, 1, bins + 1)))
    rows, x, y, w = [], [], [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (d >= lo) & (d <= hi)
        if m.sum() < 10:
            continue
        sig = _robust_sigma(r[m].ravel())
        rows.append((float(lo), float(hi), int(m.sum()), sig))
        x.append(float(np.median(d[m])))
        y.append(sig)
        w.append(float(m.sum()))
    if len(x) < 2:
        s = _robust_sigma(r.ravel())
        return max(s, 0.0), 0.0, rows
    A = np.column_stack([np.ones(len(x)), np.asarray(x) / 100.0]) * np.sqrt(np.asarray(w))[:, None]
    coef, *_ = np.linalg.lstsq(A, np.asarray(y) * np.sqrt(np.asarray(w)), rcond=None)
    a, b = float(coef[0]), float(coef[1])
    if b < 0:  # no growth: a constant
        a, b = float(np.average(y, weights=w)), 0.0
    if a < 0:  # through the origin
        b = float(np.sum(np.asarray(w) * np.asarray(x) / 100 * np.asarray(y)) /
                  np.sum(np.asarray(w) * (np.asarray(x) / 100) ** 2))
        a = 0.0
    return a, b, rows


def _split(rho: np.ndarray, J: np.ndarray, ridge: float = 1e-6) -> tuple[float, float]:
    """Shared and per-voter variance (per component) of normalised residuals rho (n, C) with Jacobians J (n, C, 3):
    the least-squares common displacement z, its prediction J_i z, and the rest."""
    if len(rho) < 4:
        return float("nan"), float("nan")
    A = np.einsum("nci,ncj->ij", J, J) + ridge * np.eye(3)
    bvec = np.einsum("nci,nc->i", J, rho)
    z = np.linalg.solve(A, bvec)
    common = np.einsum("nci,i->nc", J, z)
    C = rho.shape[1]
    return float(np.mean(np.sum(common ** 2, 1)) / C), float(np.mean(np.sum((rho - common) ** 2, 1)) / C)


def fit_noise_model(scheme: str, pred: np.ndarray, gt: np.ndarray, points_cam: np.ndarray, kps_cam: np.ndarray,
                    K: np.ndarray, obj_ids: np.ndarray, visib_fract: np.ndarray | None = None, bins: int = 12,
                    outlier_z: float = 4.5, source: str = "") -> tuple[NoiseModel, VoteErrorSamples]:
    """The oracle noise of predicted votes (S, K, N[, D]) against GT votes, and the per-segment, per-keypoint table
    (see the module docstring). points (S, N, 3), keypoints (S, K, 3) camera mm, K (S, 3, 3), obj_ids (S,)."""
    from ..validation import check_number

    check_number("", "bins", bins, 2, 1000, integer=True)
    check_number("", "outlier_z", outlier_z, 1.0, 100.0)
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape or pred.ndim < 3 or len(pred) == 0:
        raise ConfigError(f"fit_noise_model: predicted {pred.shape} and GT {gt.shape} votes must match, S >= 1")
    res = _residuals(scheme, pred, gt, np.asarray(points_cam, np.float64), np.asarray(kps_cam, np.float64),
                     np.asarray(K, np.float64))
    d_all = np.concatenate([d.ravel() for d in res.d])
    r_all = np.concatenate([r.reshape(-1, r.shape[-1]) for r in res.r])
    ok = np.all(np.isfinite(r_all), 1) & np.isfinite(d_all)
    a, b, _ = _fit_sigma(d_all[ok], r_all[ok], bins)
    sig_all = np.maximum(a + b * d_all / 100.0, 1e-9)
    inl_all = ok & np.all(np.abs(r_all) <= outlier_z * sig_all[:, None], 1)
    a, b, rows = _fit_sigma(d_all[inl_all], r_all[inl_all], bins)  # again, on the inliers
    S, Kn = pred.shape[:2]
    shared = np.full((S, Kn), np.nan)
    perv = np.full((S, Kn), np.nan)
    outl = np.full((S, Kn), np.nan)
    sh_var, pv_var = [], []
    for s in range(S):
        for k in range(Kn):
            r, J, d = res.r[s][k], res.J[s][k], res.d[s][k]
            sig = np.maximum(a + b * d / 100.0, 1e-9)
            fin = np.all(np.isfinite(r), 1)
            inl = fin & np.all(np.abs(r) <= outlier_z * sig[:, None], 1)
            outl[s, k] = 1.0 - inl.sum() / max(fin.sum(), 1)
            vs, vp = _split(r[inl] / sig[inl, None], J[inl])
            if np.isfinite(vs):
                sh_var.append(vs)
                pv_var.append(vp)
                scale = float(np.sqrt(np.mean(sig[inl] ** 2)))
                shared[s, k] = np.sqrt(vs) * scale
                perv[s, k] = np.sqrt(vp) * scale
    tot = np.mean(sh_var) + np.mean(pv_var) if sh_var else float("nan")
    sh = float(np.clip(np.mean(sh_var) / tot, 0.0, 1.0)) if sh_var and tot > 0 else 0.0
    model = NoiseModel(scheme, max(a, 0.0), max(b, 0.0), sh, float(np.clip(1.0 - inl_all.sum() / max(ok.sum(), 1),
                                                                             0.0, 0.999)),
                       int(ok.sum()), tuple(rows), source)
    dist = np.array([[res.d[s][k].mean() for k in range(Kn)] for s in range(S)])
    surf = np.array([[res.d[s][k].min() for k in range(Kn)] for s in range(S)])
    vis = np.full(S, np.nan) if visib_fract is None else np.asarray(visib_fract, np.float64)
    return model, VoteErrorSamples(shared, perv, outl, dist, surf, np.asarray(obj_ids).copy(), vis)


def cross_view_w1(points_cam: np.ndarray, kps_cam: np.ndarray, obj_ids: np.ndarray,
                  max_segments: int = 64, seed: int = 0) -> dict[int, np.ndarray]:
    """Per object, each keypoint's mean W1 (mm) between its voter-distance distributions in pairs of the object's
    segments (at most `max_segments`, seeded): small = its votes look alike from view to view. Equal voter counts:
    W1 = mean |sort(a) - sort(b)|. points (S, N, 3), keypoints (S, K, 3) camera mm."""
    rng = np.random.default_rng(seed)
    out: dict[int, np.ndarray] = {}
    for o in sorted({int(x) for x in obj_ids}):
        idx = np.flatnonzero(np.asarray(obj_ids) == o)
        if len(idx) > max_segments:
            idx = np.sort(rng.choice(idx, max_segments, replace=False))
        if len(idx) < 2:
            out[o] = np.full(kps_cam.shape[1], np.nan)
            continue
        d = np.sort(np.linalg.norm(kps_cam[idx][:, :, None, :] - points_cam[idx][:, None, :, :], axis=-1), -1)
        iu = np.triu_indices(len(idx), 1)
        w = np.abs(d[iu[0]] - d[iu[1]]).mean(-1)  # (pairs, K)
        out[o] = w.mean(0)
    return out


def w1_beyond_distance(samples: VoteErrorSamples, w1: Mapping[int, np.ndarray]) -> dict[str, Any]:
    """Does W1 explain the vote error beyond the distance? Per (object, keypoint): the mean total error (shared and
    per-voter parts in quadrature) regressed on [1, mean distance] and on [1, mean distance, W1]; R^2 of both, the
    partial (rank) correlation of W1 with the first fit's residuals, and the count."""
    from scipy.stats import spearmanr

    err, dist, ws = [], [], []
    for o, wk in w1.items():
        m = samples.obj_ids == o
        if not m.any():
            continue
        tot = np.sqrt(np.nanmean(samples.shared[m] ** 2 + samples.per_voter[m] ** 2, axis=0))
        err += list(tot)
        dist += list(np.nanmean(samples.distance[m], axis=0))
        ws += list(wk)
    err, dist, ws = map(np.asarray, (err, dist, ws))
    good = np.isfinite(err) & np.isfinite(dist) & np.isfinite(ws)
    err, dist, ws = err[good], dist[good], ws[good]
    n = len(err)
    if n < 4:
        return {"n": n, "r2_distance": None, "r2_distance_w1": None, "w1_residual_spearman": None, "p_value": None}

    def r2(X: np.ndarray) -> tuple[float, np.ndarray]:
        coef, *_ = np.linalg.lstsq(X, err, rcond=None)
        resid = err - X @ coef
        return 1.0 - float(np.sum(resid ** 2) / np.sum((err - err.mean()) ** 2)), resid

    r2d, resid = r2(np.column_stack([np.ones(n), dist]))
    r2w, _ = r2(np.column_stack([np.ones(n), dist, ws]))
    if np.ptp(ws) == 0 or np.ptp(resid) == 0:  # no variation to rank
        return {"n": n, "r2_distance": r2d, "r2_distance_w1": r2w, "w1_residual_spearman": None, "p_value": None}
    rho, p = spearmanr(ws, resid)
    return {"n": n, "r2_distance": r2d, "r2_distance_w1": r2w, "w1_residual_spearman": float(rho),
            "p_value": float(p)}


def binned_table(samples: VoteErrorSamples, covariate: str, bins: int = 6) -> list[dict[str, float]]:
    """Mean shared / per-voter part and outlier rate per quantile bin of one covariate (distance, surface,
    visib_fract): rows {low, high, n, shared_mm, per_voter_mm, outliers}."""
    x = getattr(samples, covariate)
    if covariate == "visib_fract":
        x = np.broadcast_to(x[:, None], samples.shared.shape)
    x = np.asarray(x, np.float64).ravel()
    sh, pv, ou = samples.shared.ravel(), samples.per_voter.ravel(), samples.outliers.ravel()
    good = np.isfinite(x) & np.isfinite(sh)
    if not good.any():
        return []
    edges = np.unique(np.quantile(x[good], np.linspace(0, 1, bins + 1)))
    rows = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        m = good & (x >= lo) & ((x <= hi) if i == len(edges) - 2 else (x < hi))
        if m.any():
            rows.append({"low": float(lo), "high": float(hi), "n": int(m.sum()),
                         "shared_mm": float(np.sqrt(np.mean(sh[m] ** 2))),
                         "per_voter_mm": float(np.sqrt(np.mean(pv[m] ** 2))), "outliers": float(np.mean(ou[m]))})
    return rows
