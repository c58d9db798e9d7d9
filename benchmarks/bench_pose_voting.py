"""Benchmark: keypoint voting per segment for the three schemes, against simpler baselines measured in the same run.

    .venv/bin/python benchmarks/bench_pose_voting.py [--quick] [--threads 1] [--out bench_out/bench_pose_voting.json]

On the real LM-O sample frame (8 segments; `--quick`: 1 segment of 256 points, 1 repeat), every scheme is timed on
two vote sets of the same segments:
- votes "exact": the GT (oracle, noise-free) votes, where every candidate sits on its keypoint (MeanShift stops at
  once, which flatters it);
- votes "noisy": `keygnet.pose.oracle.OracleVotes` with the `small` benchmark preset's noise (oracle_noise_mm,
  oracle_noise_per_100mm, oracle_shared, oracle_outliers) and a fixed seed (`--noise-seed`, 0).
Rows, per scheme and vote set (the first named is ours; every ratio is that row's time / ours):
- radial: coarse-to-fine shell accumulator (5 mm) vs one full 5 mm grid (coarse_factor=1), same voters;
- offset: `vote_offset` (numpy MeanShift from 128 seeds) vs the same from every candidate (PVN3D starts from all),
  and vs the anchor "PVN3D MeanShiftTorch": a torch re-implementation of PVN3D's pvn3d/lib/utils/meanshift_pytorch.py
  (every candidate a seed, all seeds iterated together, Gaussian kernel, 80 mm bandwidth as PVN3D's eval code passes
  for keypoints, float32, one keypoint at a time). all seeds / ours is the part of the gap due to the seed count,
  anchor / all seeds the part due to the implementation;
- vector: RANSAC (128 hypotheses/round) + least squares (no baseline: one row per vote set).
Every time is the median over `repeats` passes of the mean wall time per segment, after a warm-up pass whose results
give the keypoint errors (max over segments and keypoints, mm or px; the JSON also keeps the median and, for a
baseline, the largest distance to our keypoints). torch and numba run on `--threads` threads (keygnet.jit.set_threads).
The JSON (`--out`) is a list of rows {scheme, votes, method, ms_per_segment, baseline, ratio, kp_err, ...}:
`baseline` is false for ours and true for the rows measured against it.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from keygnet.bench.presets import PRESETS  # noqa: E402
from keygnet.data import LMO_SAMPLE  # noqa: E402
from keygnet.jit import set_threads  # noqa: E402
from keygnet.pose.oracle import OracleConfig, OracleVotes  # noqa: E402
from keygnet.pose.vote_accumulation import (OffsetConfig, RadialConfig, vote_offset, vote_radial,  # noqa: E402
                                             vote_vector)
from keygnet.pose.vote_targets import (gt_keypoints_camera, gt_votes, scheme_keypoints,  # noqa: E402
                                       segment_points_camera, voter_pixels)

LMO = LMO_SAMPLE
PVN3D_BANDWIDTH_MM = 80.0  # PVN3D pvn3d/lib/utils/pvn3d_eval_utils.py: radius = 0.08 (m) for the centre and keypoints


def lmo_segments(points: int):
    """Real LM-O segments, FPS (8 + centre) and RCVPose-like keypoints (3 bbox corners x 2), or None."""
    if not (LMO / "models" / "models_info.json").is_file():
        return None
    from keygnet.bop.dataset import BopDataset
    from keygnet.bop.masks import derive_masks
    from keygnet.keypoints.heuristics import fps_keypoints
    from keygnet.segments import SegmentConfig, extract_segments

    tmp = Path(tempfile.mkdtemp()) / "lmo"
    shutil.copytree(LMO, tmp)
    derive_masks(tmp, "test", progress=False)
    seg = extract_segments(tmp, "test", SegmentConfig(num_points=points), progress=False)
    ds = BopDataset(tmp)
    centres = {o: ds.models_info[o].bbox_center for o in seg.object_ids}
    fps = {o: fps_keypoints(ds.model(o, eval=True), 8, samples=20_000) for o in seg.object_ids}
    bbox = {}
    for o in seg.object_ids:
        mn, mx = ds.models_info[o].min_xyz, ds.models_info[o].max_xyz
        c = np.array([[x, y, z] for x in (mn[0], mx[0]) for y in (mn[1], mx[1]) for z in (mn[2], mx[2])])
        bbox[o] = 2.0 * c[[0, 3, 5]]
    shutil.rmtree(tmp.parent, ignore_errors=True)
    return seg, scheme_keypoints(fps, centres, "offset"), bbox


# ------------------------------------------------------------------------- anchor: PVN3D's MeanShiftTorch
# Written for this benchmark after reading PVN3D's pvn3d/lib/utils/meanshift_pytorch.py (MeanShiftTorch.fit) and its
# callers in pvn3d/lib/utils/pvn3d_eval_utils.py (github ethnhe/PVN3D); it follows that algorithm, not its code:
# - every candidate is a seed (C starts as a copy of the N candidates A); each iteration moves all seeds together to
#   the mean of A weighted by a Gaussian kernel of the seed-candidate distance, exp(-d^2 / 2h^2) / (h sqrt(2 pi)),
#   over the full N x N distance matrix (non-blurring: the weights are always over the original A);
# - it stops when the largest shift of any seed is below 1e-3 h, or after the iteration that exceeds max_iter = 300;
# - the mode: the candidate A_i with the most candidates A within h (strict <, the original positions, not the
#   converged ones); its converged seed C_i is the keypoint, the candidates within h of A_i its inliers;
# - the eval code calls it with h = 0.08 m (80 mm here, the same in mm) once per keypoint, on float32 tensors.
# (FFB6D's ffb6d/utils/meanshift_pytorch.py differs: it shifts C over C itself (blurring) and counts converged
# modes within h for the final pick; its eval code passes h = 0.04 m. Not measured here.)


def pvn3d_meanshift(A: torch.Tensor, bandwidth: float, max_iter: int = 300) -> tuple[torch.Tensor, torch.Tensor, int]:
    """PVN3D-style MeanShift of candidates A (N, 3): (mode (3,), inlier mask (N,), iterations)."""
    stop = 1e-3 * bandwidth
    scale = 1.0 / (bandwidth * math.sqrt(2.0 * math.pi))
    C = A.clone()
    it = 0
    while True:
        it += 1
        d = torch.linalg.vector_norm(C[:, None, :] - A[None, :, :], dim=2)  # (N seeds, N candidates)
        w = scale * torch.exp(-0.5 * (d / bandwidth) ** 2)
        moved = (w[:, :, None] * A[None, :, :]).sum(1) / w.sum(1, keepdim=True)
        shift = torch.linalg.vector_norm(moved - C, dim=1)
        C = moved
        if bool(shift.max() < stop) or it > max_iter:
            break
    d0 = torch.linalg.vector_norm(A[:, None, :] - A[None, :, :], dim=2)
    best = int(torch.argmax((d0 < bandwidth).sum(1)))
    return C[best], d0[best] < bandwidth, it


def pvn3d_vote_offset(points: np.ndarray, offsets: np.ndarray, bandwidth: float = PVN3D_BANDWIDTH_MM):
    """Offset voting with the PVN3D anchor: voters (N, 3), offsets (K, N, 3) mm -> keypoints (K, 3), iterations (K,)."""
    cand = np.asarray(points, np.float64)[None] + np.asarray(offsets, np.float64)
    cand = cand[:, np.all(np.isfinite(cand), axis=(0, 2))]
    A = torch.from_numpy(cand.astype(np.float32))
    kps, iters = np.zeros((A.shape[0], 3)), np.zeros(A.shape[0], int)
    with torch.no_grad():
        for k in range(A.shape[0]):  # one fit per keypoint, as PVN3D's cal_frame_poses
            mode, _, iters[k] = pvn3d_meanshift(A[k], bandwidth)
            kps[k] = mode.numpy()
    return kps, iters


# ------------------------------------------------------------------------------------------------ timing


def measure(fn, n: int, repeats: int):
    """(results of a warm-up pass over the n segments, median over `repeats` passes of the mean s per segment)."""
    results = [fn(i) for i in range(n)]
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(n):
            fn(i)
        times.append((time.perf_counter() - t) / n)
    return results, statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 segment, 1 repeat, 256 points")
    ap.add_argument("--out", type=Path, default=Path("bench_out/bench_pose_voting.json"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (keygnet.jit.set_threads)")
    ap.add_argument("--noise-seed", type=int, default=0, help="seed of the noisy oracle votes")
    args = ap.parse_args()
    set_threads(args.threads)
    points = 256 if args.quick else 1024
    repeats = 1 if args.quick else args.repeats
    data = lmo_segments(points)
    if data is None:
        print(f"LM-O sample absent at {LMO}: nothing to measure on real segments (skipped)")
        return 0
    seg, kp9, kp3 = data
    n = 1 if args.quick else len(seg)
    pc = segment_points_camera(seg)
    k9 = gt_keypoints_camera(seg, kp9)
    k3 = gt_keypoints_camera(seg, kp3)
    px = voter_pixels(pc, seg.K)
    kpx = voter_pixels(k9, seg.K)
    small = PRESETS["small"]
    noise = OracleConfig(noise_mm=small.oracle_noise_mm, noise_per_100mm=small.oracle_noise_per_100mm,
                         outlier_fraction=small.oracle_outliers, seed=args.noise_seed, shared=small.oracle_shared)
    votes = {"exact": {"radial": gt_votes("radial", pc, k3), "offset": gt_votes("offset", pc, k9),
                       "vector": gt_votes("vector", pc, k9, seg.K)},
             "noisy": {"radial": OracleVotes("radial", noise).predict(seg, kp3),
                       "offset": OracleVotes("offset", noise).predict(seg, kp9),
                       "vector": OracleVotes("vector", noise).predict(seg, kp9)}}
    meta = {"segments": n, "points": points, "repeats": repeats, "threads": args.threads}
    rows: list[dict] = []

    def errors(kps, truth):
        e = np.stack([np.linalg.norm(k - t, axis=-1) for k, t in zip(kps, truth)])  # (n, K)
        return float(np.nanmax(e)), float(np.nanmedian(e))

    def group(scheme, kind, unit, truth, methods):
        """Time methods [(name, fn(i) -> result, result -> keypoints)] on one vote set; the first is ours."""
        ours_t, ours_k = None, None
        for name, fn, keypoints in methods:
            res, t = measure(fn, n, repeats)
            kps = [keypoints(r) for r in res]
            e_max, e_med = errors(kps, truth[:n])
            row = {"scheme": scheme, "votes": kind, "method": name, "ms_per_segment": 1000.0 * t,
                   "baseline": ours_t is not None, "ratio": 1.0 if ours_t is None else t / ours_t,
                   "kp_err": e_max, "kp_err_median": e_med, "unit": unit}
            if ours_t is None:
                ours_t, ours_k = t, kps
            else:
                row["kp_diff_to_ours"] = float(np.nanmax([np.linalg.norm(a - b, axis=-1) for a, b in zip(kps, ours_k)]))
            if name.startswith("PVN3D"):
                row["iterations_mean"] = float(np.mean([r[1] for r in res]))
                row["bandwidth_mm"] = PVN3D_BANDWIDTH_MM
            rows.append({**row, **meta})

    for kind, v in votes.items():
        radii, offs, vecs = v["radial"], v["offset"], v["vector"]
        group("radial", kind, "mm", k3, [
            (name, lambda i, cfg=cfg: vote_radial(pc[i], radii[i], kp3[int(seg.obj_ids[i])], cfg),
             lambda r: r.keypoints)
            for name, cfg in (("coarse-to-fine", RadialConfig()), ("full 5 mm grid", RadialConfig(coarse_factor=1)))])
        group("offset", kind, "mm", k9, [
            ("MeanShift 128 seeds", lambda i: vote_offset(pc[i], offs[i], OffsetConfig()), lambda r: r.keypoints),
            (f"MeanShift all {points} seeds", lambda i: vote_offset(pc[i], offs[i], OffsetConfig(max_seeds=points)),
             lambda r: r.keypoints),
            ("PVN3D MeanShiftTorch", lambda i: pvn3d_vote_offset(pc[i], offs[i]), lambda r: r[0])])
        group("vector", kind, "px", kpx,
              [("RANSAC + LSQ", lambda i: vote_vector(px[i], vecs[i]), lambda r: r.keypoints)])

    print(f"{n} real LM-O segments x {points} points; median of {repeats}; {args.threads} thread(s); noisy votes: "
          f"sigma = {noise.noise_mm:g} mm + {noise.noise_per_100mm:g} mm / 100 mm, shared {noise.shared:g}, "
          f"outliers {noise.outlier_fraction:g}, seed {noise.seed} (preset small)")
    print("| scheme | votes | method | ms / segment | ratio | max keypoint error |\n|---|---|---|---:|---:|---:|")
    for r in rows:
        ratio = f"{r['ratio']:.1f}x" if r["baseline"] else "ours"
        print(f"| {r['scheme']} | {r['votes']} | {r['method']} | {r['ms_per_segment']:.1f} | {ratio} | "
              f"{r['kp_err']:.4f} {r['unit']} |")
    for r in rows:
        r.update(machine=platform.platform(), python=platform.python_version(), torch=torch.__version__)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
