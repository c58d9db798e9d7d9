"""Vote accumulation: per-point votes -> keypoints, each scheme as its anchor does it (numpy, mm, camera frame;
pixels for the 2D scheme).

- radial (RCVPose): every voter p_i with radius r_i votes for the spherical shell ||x - p_i|| = r_i on a voxel
  grid; the keypoint is the accumulator peak, refined by robust trilateration (Gauss-Newton on the inlier
  voters). Final resolution `RadialConfig.resolution_mm` (5 mm, as RCVPose); the grid is searched coarse to fine
  (a coarse grid `coarse_factor` times larger locates the peaks, a 5 mm grid around each locates it finely).
  A voxel counts voter i when |  ||c - p_i|| - r_i | <= half the voxel diagonal.
  Mirror ambiguity: a near-planar patch gives two shell intersections mirrored about the patch. Several peaks
  are kept per keypoint and `select_consistent` picks, across keypoints, the candidates whose configuration
  matches the model keypoints' (mutual distances, measured as the residual of a proper rigid fit: it also
  rejects the all-mirrored set when the keypoints are not coplanar). For 3 keypoints the all-mirrored set is
  congruent to the model's; then the segment itself breaks the tie when the model points are given
  (the candidate pose whose posed model surface lies closest to the segment wins).
- offset (PVN3D): candidates p_i + o_i, MeanShift with a Gaussian kernel of bandwidth `OffsetConfig.bandwidth_mm`
  (PVN3D: 80 mm; FFB6D: 40 mm) started from `max_seeds` seeded candidates; the converged mode with the most
  candidates within one bandwidth is the keypoint.
- vector (PVNet): RANSAC over pairs of voters: two pixels and their unit vectors give one hypothesis (the rays'
  intersection); 128 hypotheses per round; voter i is an inlier of hypothesis h when cos(h - x_i, v_i) > 0.99;
  rounds stop when 1 - (1 - w^2)^n > confidence (w: best inlier ratio, n: hypotheses drawn) or after
  max_rounds; the best hypothesis is refined by least squares over its inliers (the point nearest to all
  inlier lines), as PVNet does.

Every random choice takes a seed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from .fitting import kabsch, rigid_residual


@dataclass
class VotedKeypoints:
    """Voted keypoints of one segment: (K, 3) mm camera frame (radial, offset) or (K, 2) pixels (vector).

    support (K,) is the fraction of voters that agree with each keypoint (inliers of the final estimate).
    """

    keypoints: np.ndarray
    support: np.ndarray
    info: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ radial


@dataclass(frozen=True)
class RadialConfig:
    """Radial voting (RCVPose): shell accumulator, resolution in mm, then robust trilateration."""

    resolution_mm: float = 5.0  # final voxel size (RCVPose: 5 mm)
    coarse_factor: int = 4  # coarse voxel = coarse_factor * resolution_mm (1: a single full-resolution grid)
    max_voters: int = 256  # voters (seeded subsample) that fill the accumulators; the refinement uses all
    max_coarse_voxels: int = 400_000  # the coarse voxel grows when the search box would need more
    candidates: int = 3  # accumulator peaks kept per keypoint (mirror candidates)
    min_separation_mm: float | None = None  # peaks closer than this are one peak (default 2 coarse voxels)
    support_ratio: float = 0.5  # a peak with less support than ratio x the best peak's is dropped
    refine: bool = True  # robust trilateration (Gauss-Newton, inliers by a MAD scale) from each peak
    refine_iterations: int = 15
    inlier_mm: float = 1.0  # smallest inlier threshold (mm) of the refinement (the MAD scale takes over above it)
    seed: int = 0

    def __post_init__(self) -> None:
        from ..validation import check_number

        check_number("RadialConfig", "resolution_mm", self.resolution_mm, 0, lo_open=True)
        check_number("RadialConfig", "coarse_factor", self.coarse_factor, 1, integer=True)
        check_number("RadialConfig", "max_voters", self.max_voters, 1, integer=True)
        check_number("RadialConfig", "max_coarse_voxels", self.max_coarse_voxels, 1, integer=True)
        check_number("RadialConfig", "candidates", self.candidates, 1, integer=True)
        check_number("RadialConfig", "min_separation_mm", self.min_separation_mm, 0, allow_none=True)
        check_number("RadialConfig", "support_ratio", self.support_ratio, 0, 1)
        check_number("RadialConfig", "refine_iterations", self.refine_iterations, 0, integer=True)
        check_number("RadialConfig", "inlier_mm", self.inlier_mm, 0, lo_open=True)


def _shell_counts(centres: np.ndarray, points: np.ndarray, radii: np.ndarray, half_thickness: float,
                  chunk: int = 1 << 21) -> np.ndarray:
    """Votes (M,) of voters (N, 3) with radii (N,) for voxel centres (M, 3): |‖c - p‖ - r| <= half_thickness."""
    m, n = len(centres), len(points)
    counts = np.zeros(m, np.int64)
    step = max(1, chunk // max(n, 1))
    p = points.astype(np.float32)
    r = radii.astype(np.float32)
    lo2 = np.square(np.maximum(r - half_thickness, 0.0))[None, :]  # compare squared distances: no sqrt
    hi2 = np.square(r + half_thickness)[None, :]
    for s in range(0, m, step):
        c = centres[s:s + step].astype(np.float32)
        d2 = np.square(c[:, None, 0] - p[None, :, 0])  # broadcasting, not BLAS (inner size 3)
        d2 += np.square(c[:, None, 1] - p[None, :, 1])
        d2 += np.square(c[:, None, 2] - p[None, :, 2])
        counts[s:s + step] = np.count_nonzero((d2 >= lo2) & (d2 <= hi2), axis=1)
    return counts


def _grid(lo: np.ndarray, hi: np.ndarray, voxel: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Voxel centres (M, 3) covering [lo, hi] and the grid shape."""
    n = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 1)
    axes = [lo[i] + voxel * (np.arange(n[i]) + 0.5) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return g, (int(n[0]), int(n[1]), int(n[2]))


def _local_maxima(counts: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Flat indices of voxels that are >= all 26 neighbours and > 0, by decreasing count."""
    c = counts.reshape(shape).astype(np.float64)
    pad = np.pad(c, 1, constant_values=-1.0)
    nb = np.full(c.shape, -1.0)
    for dx, dy, dz in itertools.product((-1, 0, 1), repeat=3):
        if dx == dy == dz == 0:
            continue
        nb = np.maximum(nb, pad[1 + dx:1 + dx + shape[0], 1 + dy:1 + dy + shape[1], 1 + dz:1 + dz + shape[2]])
    idx = np.flatnonzero(((c >= nb) & (c > 0)).ravel())
    return idx[np.argsort(-counts[idx], kind="stable")]


def _nms(positions: np.ndarray, scores: np.ndarray, min_sep: float, keep: int) -> np.ndarray:
    """Greedy non-maximum suppression: indices of up to `keep` positions, best first, pairwise >= min_sep apart."""
    chosen: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if all(np.linalg.norm(positions[i] - positions[j]) >= min_sep for j in chosen):
            chosen.append(int(i))
            if len(chosen) == keep:
                break
    return np.array(chosen, dtype=int)


class Trilateration(NamedTuple):
    """One point located from its distances to voters.

    position: (3,) float64 mm, the voters' frame
    inliers: (N,) bool, the voters whose residual is within the final inlier threshold
    """

    position: np.ndarray
    inliers: np.ndarray


class RadialCandidates(NamedTuple):
    """Candidate positions of one keypoint from radial votes, strongest kept.

    positions: (M, 3) float64 mm, the voters' frame (M = 0 when too few voters)
    support: (M,) float64 in [0, 1], the fraction of all voters whose shell passes through each position
    """

    positions: np.ndarray
    support: np.ndarray


class ConsistentKeypoints(NamedTuple):
    """One candidate per keypoint, chosen to match the model keypoints rigidly.

    keypoints: (K, 3) float64 mm, the candidates' frame (NaN rows where a keypoint had no candidate)
    chosen: (K,) int, the index into candidates[j] of each choice (-1 where none)
    """

    keypoints: np.ndarray
    chosen: np.ndarray


class MeanShiftModes(NamedTuple):
    """The densest MeanShift mode of each keypoint's candidates.

    modes: (K, 3) float64 mm, the candidates' frame
    inliers: (K, N) bool, the candidates within one bandwidth of the mode
    """

    modes: np.ndarray
    inliers: np.ndarray


def trilaterate(points: np.ndarray, radii: np.ndarray, init: np.ndarray, iterations: int = 15,
                min_inlier_mm: float = 5.0) -> Trilateration:
    """Robust nonlinear trilateration: x (3,) minimising sum (‖x - p_i‖ - r_i)^2 over inliers, and the inlier mask (N,).

    Gauss-Newton with Levenberg damping from `init`; inliers are the voters whose residual is within
    max(min_inlier_mm, 3 x 1.4826 x MAD) of the current estimate, recomputed every iteration.
    """
    x = np.asarray(init, np.float64).copy()
    p = np.asarray(points, np.float64)
    r = np.asarray(radii, np.float64)
    inl = np.ones(len(p), bool)
    for _ in range(iterations):
        d = x[None, :] - p
        dist = np.linalg.norm(d, axis=1)
        res = dist - r
        mad = np.median(np.abs(res))
        tau = max(min_inlier_mm, 3.0 * 1.4826 * mad)
        inl = np.abs(res) <= tau
        if inl.sum() < 4:
            break
        J = d[inl] / np.maximum(dist[inl], 1e-9)[:, None]
        A = J.T @ J
        lam = 1e-6 * np.trace(A) + 1e-12
        step = np.linalg.solve(A + lam * np.eye(3), -J.T @ res[inl])
        x = x + step
        if np.linalg.norm(step) < 1e-6:
            break
    res = np.linalg.norm(x[None, :] - p, axis=1) - r
    tau = max(min_inlier_mm, 3.0 * 1.4826 * np.median(np.abs(res)))
    return Trilateration(x, np.abs(res) <= tau)


def radial_candidates(points: np.ndarray, radii: np.ndarray, config: RadialConfig = RadialConfig(),
                      rng: np.random.Generator | None = None) -> RadialCandidates:
    """Candidate positions (M, 3) mm of one keypoint from voters (N, 3) mm and radii (N,) mm, with support (M,) in [0, 1].

    Coarse shell accumulator over the box where the voters' balls meet (robust 10%/90% quantiles, padded),
    non-maximum suppression, a full-resolution accumulator around each coarse peak, then trilateration from it and
    from its mirror image about the voters' best-fit plane (so both solutions of a near-planar patch are found).
    Support is the fraction of all voters within half a voxel diagonal of the final position's shells.
    """
    rng = np.random.default_rng(config.seed) if rng is None else rng
    p = np.asarray(points, np.float64)
    r = np.asarray(radii, np.float64)
    ok = np.isfinite(r) & (r >= 0)
    p, r = p[ok], r[ok]
    if len(p) < 4:
        return RadialCandidates(np.zeros((0, 3)), np.zeros(0))
    res = float(config.resolution_mm)
    coarse = res * max(1, int(config.coarse_factor))
    pad = 2.0 * coarse
    lo = np.quantile(p - r[:, None], 0.9, axis=0) - pad
    hi = np.quantile(p + r[:, None], 0.1, axis=0) + pad
    bad = lo > hi
    mid = 0.5 * (lo + hi)
    lo = np.where(bad, mid - pad, lo)
    hi = np.where(bad, mid + pad, hi)
    vol = np.prod(np.maximum(hi - lo, coarse) / coarse)
    if vol > config.max_coarse_voxels:
        coarse *= (vol / config.max_coarse_voxels) ** (1.0 / 3.0)
    sub = rng.choice(len(p), size=config.max_voters, replace=False) if len(p) > config.max_voters else np.arange(len(p))
    centres, shape = _grid(lo, hi, coarse)
    counts = _shell_counts(centres, p[sub], r[sub], 0.5 * np.sqrt(3.0) * coarse)
    peaks = _local_maxima(counts, shape)[: 20 * config.candidates]
    if len(peaks) == 0:
        return RadialCandidates(np.zeros((0, 3)), np.zeros(0))
    min_sep = 2.0 * coarse if config.min_separation_mm is None else float(config.min_separation_mm)
    keep = _nms(centres[peaks], counts[peaks].astype(float), min_sep, config.candidates + 1)
    cands, supports = [], []
    half_fine = 0.5 * np.sqrt(3.0) * res
    # the patch plane (voters' centroid and least principal axis): a near-planar patch leaves each keypoint's
    # shells meeting twice, mirrored about it, so every refined peak also seeds a refinement from its mirror image
    centroid = p.mean(0)
    normal = np.linalg.svd(p - centroid, full_matrices=False)[2][2]

    def support(x: np.ndarray) -> float:
        return float(np.mean(np.abs(np.linalg.norm(x[None, :] - p, axis=1) - r) <= half_fine))

    def refine(x: np.ndarray) -> np.ndarray:
        if config.refine:
            x, _ = trilaterate(p, r, x, config.refine_iterations, float(config.inlier_mm))
        return x

    for c in centres[peaks[keep]]:
        if coarse > res:
            fc, _ = _grid(c - coarse - res, c + coarse + res, res)
            fcounts = _shell_counts(fc, p[sub], r[sub], half_fine)
            best = fc[int(np.argmax(fcounts))]
        else:
            best = c
        best = refine(best)
        mirror = refine(best - 2.0 * np.dot(best - centroid, normal) * normal)
        for x in (best, mirror):
            cands.append(x)
            supports.append(support(x))
    cands_a, sup_a = np.array(cands), np.array(supports)
    # refined peaks may have converged onto each other: merge again at the final resolution
    keep = _nms(cands_a, sup_a, max(2.0 * res, 0.5 * min_sep), config.candidates)
    cands_a, sup_a = cands_a[keep], sup_a[keep]
    strong = sup_a >= config.support_ratio * sup_a.max()
    return RadialCandidates(cands_a[strong], sup_a[strong])


def _descend_consistent(cand_lists: Sequence[np.ndarray], sup_lists: Sequence[np.ndarray], kp_model: np.ndarray,
                        passes: int = 4) -> list[int]:
    """One candidate index per keypoint by coordinate descent on the rigid residual (rigid_residual of kp_model (K, 3)
    onto the picked set), started from each keypoint's best-supported candidate: each pass changes a keypoint's pick
    to its candidate of least residual with the others fixed (the current pick kept on ties), until a pass changes
    nothing. K x candidates fits per pass instead of prod(candidates)."""
    pick = [int(np.argmax(s)) for s in sup_lists]
    for _ in range(passes):
        changed = False
        for j, cands in enumerate(cand_lists):
            if len(cands) < 2:
                continue
            cur = np.stack([cand_lists[i][p] for i, p in enumerate(pick)])  # (K, 3)
            trial = np.repeat(cur[None], len(cands), axis=0)  # (C_j, K, 3)
            trial[:, j] = cands
            resid = rigid_residual(np.broadcast_to(kp_model, trial.shape), trial)
            best = int(np.argmin(resid))
            if resid[best] < resid[pick[j]]:
                pick[j], changed = best, True
        if not changed:
            break
    return pick


def select_consistent(candidates: Sequence[np.ndarray], supports: Sequence[np.ndarray], model_keypoints: np.ndarray,
                      max_combinations: int = 4096, tie_mm: float = 1.0,
                      surface_check: tuple[np.ndarray, np.ndarray] | None = None) -> ConsistentKeypoints:
    """Pick one candidate per keypoint so that the set matches the model keypoints (K, 3) rigidly: (K, 3), chosen (K,).

    candidates[j] (M_j, 3) with supports[j] (M_j,). Combinations are ranked by the RMS residual of a proper rigid
    fit of the model keypoints onto them (the mutual-distance test, reflection-aware); among those within
    max(tie_mm, best residual) of the best, the segment's surface fit decides (surface_check = (segment points
    (N, 3) camera mm, model points (V, 3) model mm): the median distance from the segment to the posed model points),
    else the total support. A keypoint with no candidate gets NaN. When there are more than max_combinations,
    each keypoint keeps its two best.
    """
    K = len(candidates)
    kp_model = np.asarray(model_keypoints, np.float64)
    out = np.full((K, 3), np.nan)
    chosen = np.full(K, -1)
    have = [j for j in range(K) if len(candidates[j])]
    if not have:
        return ConsistentKeypoints(out, chosen)
    sizes = [len(candidates[j]) for j in have]
    cand_lists = [np.asarray(candidates[j], np.float64) for j in have]
    sup_lists = [np.asarray(supports[j], np.float64) for j in have]
    if len(have) >= 3 and np.prod(np.minimum(sizes, 2), dtype=float) > max_combinations:
        # too many keypoints to try every combination even of their two best (a keypoint bank votes 65 at once)
        pick = _descend_consistent(cand_lists, sup_lists, kp_model[have])
        for jj, j in enumerate(have):
            out[j] = cand_lists[jj][pick[jj]]
            chosen[j] = pick[jj]
        return ConsistentKeypoints(out, chosen)
    if np.prod(sizes, dtype=float) > max_combinations:
        order = [np.argsort(-s, kind="stable")[:2] for s in sup_lists]
        cand_lists = [c[o] for c, o in zip(cand_lists, order)]
        sup_lists = [s[o] for s, o in zip(sup_lists, order)]
        sizes = [len(c) for c in cand_lists]
        base = order
    else:
        base = [np.arange(n) for n in sizes]
    if len(have) < 3 or np.prod(sizes) == 1:
        pick = [int(np.argmax(s)) for s in sup_lists]
    else:
        combos = np.array(list(itertools.product(*[range(n) for n in sizes])))  # (C, K')
        sets = np.stack([cand_lists[j][combos[:, j]] for j in range(len(have))], axis=1)  # (C, K', 3)
        src = np.broadcast_to(kp_model[have], sets.shape)
        resid = rigid_residual(src, sets)
        total_sup = np.stack([sup_lists[j][combos[:, j]] for j in range(len(have))], axis=1).sum(1)
        near = np.flatnonzero(resid <= resid.min() + max(tie_mm, resid.min()))  # up to twice the best, or tie_mm
        if len(near) > 1 and surface_check is not None:
            seg, model_pts = surface_check
            from scipy.spatial import cKDTree

            seg = np.asarray(seg, np.float64)
            model_pts = np.asarray(model_pts, np.float64)
            scores = []
            for ci in near:  # the segment must lie on the posed model's surface
                R, t = kabsch(kp_model[have], sets[ci])
                d_seg, _ = cKDTree(model_pts @ R.T + t).query(seg)
                scores.append(float(np.median(d_seg)))
            best = near[int(np.argmin(scores))]
        else:
            best = near[int(np.argmax(total_sup[near]))]
        pick = [int(i) for i in combos[best]]
    for jj, j in enumerate(have):
        out[j] = cand_lists[jj][pick[jj]]
        chosen[j] = int(base[jj][pick[jj]])
    return ConsistentKeypoints(out, chosen)


def vote_radial(points: np.ndarray, radii: np.ndarray, model_keypoints: np.ndarray | None = None,
                config: RadialConfig = RadialConfig(), model_points: np.ndarray | None = None) -> VotedKeypoints:
    """Radial voting of K keypoints: voters (N, 3) camera mm, radii (K, N) mm -> VotedKeypoints (K, 3) camera mm.

    With model_keypoints (K, 3) model mm, the mirror ambiguity is resolved by `select_consistent` (and with
    model_points (V, 3) model mm also by the segment's surface fit); without, each keypoint takes its best peak.
    """
    rng = np.random.default_rng(config.seed)
    radii = np.asarray(radii, np.float64)
    cands, sups = [], []
    for j in range(radii.shape[0]):
        c, s = radial_candidates(points, radii[j], config, rng)
        cands.append(c)
        sups.append(s)
    if model_keypoints is not None:
        check = None if model_points is None else (np.asarray(points), np.asarray(model_points))
        kps, chosen = select_consistent(cands, sups, model_keypoints, surface_check=check)
    else:
        chosen = np.array([0 if len(c) else -1 for c in cands])
        kps = np.array([c[0] if len(c) else np.full(3, np.nan) for c in cands])
    support = np.array([sups[j][chosen[j]] if chosen[j] >= 0 else 0.0 for j in range(len(cands))])
    return VotedKeypoints(kps, support, {"candidates": cands, "candidate_support": sups, "chosen": chosen})


# ------------------------------------------------------------------------------------------------ offset


@dataclass(frozen=True)
class OffsetConfig:
    """Offset voting (PVN3D): MeanShift with a Gaussian kernel over the candidates p + offset."""

    bandwidth_mm: float = 80.0  # PVN3D: 0.08 m; FFB6D: 0.04 m
    max_iter: int = 300  # PVN3D's cap
    stop_ratio: float = 1e-3  # stop when no mode moves more than stop_ratio x bandwidth (PVN3D)
    max_seeds: int = 128  # MeanShift is started from this many candidates (seeded); the density uses all
    seed: int = 0

    def __post_init__(self) -> None:
        from ..validation import check_number

        check_number("OffsetConfig", "bandwidth_mm", self.bandwidth_mm, 0, lo_open=True)
        check_number("OffsetConfig", "max_iter", self.max_iter, 1, integer=True)
        check_number("OffsetConfig", "stop_ratio", self.stop_ratio, 0, lo_open=True)
        check_number("OffsetConfig", "max_seeds", self.max_seeds, 1, integer=True)


def meanshift_modes(candidates: np.ndarray, bandwidth: float, max_iter: int = 300, stop_ratio: float = 1e-3,
                    max_seeds: int = 128, rng: np.random.Generator | None = None) -> MeanShiftModes:
    """Gaussian MeanShift over candidates (K, N, 3), per keypoint: the densest mode (K, 3) and its inlier mask (K, N).

    Seeds start at S <= max_seeds candidates (seeded choice); each iteration moves every seed to the
    kernel-weighted mean of all N candidates (non-blurring), and a seed stops once it moves less than
    stop_ratio x bandwidth (or after max_iter). The mode kept per keypoint is the converged seed with the most
    candidates within one bandwidth (PVN3D's rule); inliers are those candidates.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    A = np.asarray(candidates, np.float64)
    Kn, N, _ = A.shape
    S = min(N, max_seeds)
    seeds_idx = np.sort(rng.choice(N, size=S, replace=False)) if S < N else np.arange(N)
    inv2 = 1.0 / (2.0 * bandwidth * bandwidth)
    stop = stop_ratio * bandwidth
    modes = np.zeros((Kn, 3))
    inliers = np.zeros((Kn, N), bool)
    for k in range(Kn):
        a = A[k]
        a2 = (a * a).sum(1)
        C = a[seeds_idx].copy()
        active = np.ones(S, bool)
        for _ in range(max_iter):
            idx = np.flatnonzero(active)
            if len(idx) == 0:
                break
            c = C[idx]
            d2 = np.maximum((c * c).sum(1)[:, None] + a2[None, :] - 2.0 * (c @ a.T), 0.0)
            w = np.exp(-d2 * inv2)
            new = (w @ a) / np.maximum(w.sum(1, keepdims=True), 1e-300)
            moved = np.linalg.norm(new - c, axis=1)
            C[idx] = new
            active[idx[moved < stop]] = False
        d2 = np.maximum((C * C).sum(1)[:, None] + a2[None, :] - 2.0 * (C @ a.T), 0.0)
        within = d2 < bandwidth * bandwidth
        best = int(within.sum(1).argmax())
        modes[k] = C[best]
        inliers[k] = within[best]
    return MeanShiftModes(modes, inliers)


def vote_offset(points: np.ndarray, offsets: np.ndarray, config: OffsetConfig = OffsetConfig()) -> VotedKeypoints:
    """Offset voting of K keypoints: voters (N, 3) and offsets (K, N, 3) camera mm (k - p) -> VotedKeypoints (K, 3) mm."""
    cand = np.asarray(points, np.float64)[None] + np.asarray(offsets, np.float64)
    finite = np.all(np.isfinite(cand), axis=(0, 2))
    cand = cand[:, finite]
    if cand.shape[1] == 0:
        K = offsets.shape[0]
        return VotedKeypoints(np.full((K, 3), np.nan), np.zeros(K))
    mode, inl = meanshift_modes(cand, config.bandwidth_mm, config.max_iter, config.stop_ratio, config.max_seeds,
                                np.random.default_rng(config.seed))
    return VotedKeypoints(mode, inl.mean(-1), {"bandwidth_mm": config.bandwidth_mm})


# ------------------------------------------------------------------------------------------------ vector


@dataclass(frozen=True)
class VectorConfig:
    """Vector voting (PVNet): RANSAC over pairs of image-plane rays, then least squares over the inliers."""

    hypotheses: int = 128  # per round (PVNet's round_hyp_num)
    inlier_cos: float = 0.99  # inlier when cos(angle(h - x_i, v_i)) > inlier_cos
    confidence: float = 0.99
    max_rounds: int = 20
    refine: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        from ..validation import check_number

        check_number("VectorConfig", "hypotheses", self.hypotheses, 1, integer=True)
        check_number("VectorConfig", "inlier_cos", self.inlier_cos, -1, 1, lo_open=True, hi_open=True)
        check_number("VectorConfig", "confidence", self.confidence, 0, 1, lo_open=True, hi_open=True)
        check_number("VectorConfig", "max_rounds", self.max_rounds, 1, integer=True)


def _line_intersections(x: np.ndarray, v: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intersections (K, H, 2) of rays x[ia] + s v[ia] and x[ib] + u v[ib], x (N, 2), v (K, N, 2); valid (K, H)."""
    xa, xb = x[ia], x[ib]  # (K, H, 2)
    ar = np.arange(v.shape[0])[:, None]
    va, vb = v[ar, ia], v[ar, ib]
    det = va[..., 0] * (-vb[..., 1]) - va[..., 1] * (-vb[..., 0])
    rhs = xb - xa
    s = (rhs[..., 0] * (-vb[..., 1]) - rhs[..., 1] * (-vb[..., 0])) / np.where(np.abs(det) > 1e-12, det, 1.0)
    h = xa + s[..., None] * va
    return h, np.abs(det) > 1e-8


def _cos_to(h: np.ndarray, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """cos of the angle between (h - x_i) and v_i: h (K, H, 2), x (N, 2), v (K, N, 2) -> (K, H, N)."""
    d = h[:, :, None, :] - x[None, None, :, :]
    nd = np.sqrt((d * d).sum(-1))
    return np.einsum("khnd,knd->khn", d, v) / np.maximum(nd, 1e-12)


def least_squares_intersection(x: np.ndarray, v: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Point (K, 2) nearest (weighted least squares) to the lines x_i + s v_i: x (N, 2), v (K, N, 2), weights (K, N)."""
    n = np.stack([v[..., 1], -v[..., 0]], -1)  # line normals (K, N, 2)
    A = np.einsum("kn,kni,knj->kij", weights, n, n)
    b = np.einsum("kn,kni,knj,nj->ki", weights, n, n, x)
    A = A + 1e-9 * np.eye(2)
    return np.linalg.solve(A, b[..., None])[..., 0]


def vote_vector(pixels: np.ndarray, directions: np.ndarray, config: VectorConfig = VectorConfig()) -> VotedKeypoints:
    """Vector voting of K keypoints: voter pixels (N, 2), unit directions (K, N, 2) -> VotedKeypoints (K, 2) pixels."""
    rng = np.random.default_rng(config.seed)
    x = np.asarray(pixels, np.float64)
    v = np.asarray(directions, np.float64)
    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    Kn, N = v.shape[0], v.shape[1]
    if N < 2:
        return VotedKeypoints(np.full((Kn, 2), np.nan), np.zeros(Kn))
    best_h = np.full((Kn, 2), np.nan)
    best_cnt = np.full(Kn, -1)
    drawn = 0
    H = config.hypotheses
    for _ in range(config.max_rounds):
        ia = rng.integers(0, N, size=(Kn, H))
        ib = (ia + rng.integers(1, N, size=(Kn, H))) % N  # a different voter
        h, valid = _line_intersections(x, v, ia, ib)
        cnt = (_cos_to(h, x, v) > config.inlier_cos).sum(-1)
        cnt = np.where(valid, cnt, -1)
        arg = cnt.argmax(-1)
        top = cnt[np.arange(Kn), arg]
        better = top > best_cnt
        best_h[better] = h[np.arange(Kn), arg][better]
        best_cnt = np.where(better, top, best_cnt)
        drawn += H
        ratio = np.maximum(best_cnt, 0).min() / N
        if 1.0 - (1.0 - ratio * ratio) ** drawn > config.confidence:
            break
    ok = best_cnt > 0
    inl = np.zeros((Kn, N), bool)
    if ok.any():
        inl[ok] = (_cos_to(best_h[ok][:, None, :], x, v[ok])[:, 0] > config.inlier_cos)
    kps = best_h.copy()
    if config.refine:
        refine = inl.sum(-1) >= 2
        if refine.any():
            kps[refine] = least_squares_intersection(x, v[refine], inl[refine].astype(np.float64))
    return VotedKeypoints(kps, inl.mean(-1), {"hypotheses": drawn})


# ------------------------------------------------------------------------------------------------ dispatch


@dataclass(frozen=True)
class VotingConfig:
    """The voting settings of all three schemes (only the one used matters)."""

    radial: RadialConfig = RadialConfig()
    offset: OffsetConfig = OffsetConfig()
    vector: VectorConfig = VectorConfig()
