"""Benchmark: pose refinement (keygnet.pose.refine) on oracle votes, against the keypoint fit of the same votes.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_refine.py [--quick] [--out bench_out/bench_refine.json]

Data: a small synthetic LM-O test split generated here (`keygnet.bop.synth`, seed 0; 2 scenes x 4 images, the 8
LM-O objects, exact depth quantised to 0.1 mm), its segments (1024 points, `keygnet.segments`). Keypoints: radial
3 bbox corners x 2 (RCVPose), offset and vector 8 FPS + centre. Votes: `OracleVotes` at three levels, the
`OracleConfig` defaults (exact votes) and three noisy ones (sigma = a + b per 100 mm, independent or half shared by
the voters of a keypoint, outliers).

Rows per scheme and level: the keypoint fit (radial: trilateration + Kabsch; offset: Kabsch; vector: PnP), then
radial + the joint least squares on all radii (`refine_radial_pose`, soft_l1, huber, cauchy; cauchy is the default), and
each scheme's default pose + point-to-plane ICP (`icp_point_to_plane`, models from `icp_model_points`). Errors:
ADD(S) (mm; ADD-S for LM-O's symmetric 10, 11) mean and median, and recall of ADD(S) < 0.1 diameter; time: ms per
segment of that stage alone (voting and the keypoint fit are timed once, on the fit row), one thread.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from keygnet.fileio import write_json  # noqa: E402
from keygnet.pose.fitting import nearest_rotation  # noqa: E402
from keygnet.pose.oracle import OracleConfig, OracleVotes  # noqa: E402
from keygnet.pose.pipeline import icp_model_points, tiebreak_model_points  # noqa: E402
from keygnet.pose.refine import RefineConfig, icp_point_to_plane, refine_radial_pose  # noqa: E402
from keygnet.pose.schemes import get_scheme  # noqa: E402
from keygnet.pose.vote_accumulation import VotingConfig  # noqa: E402
from keygnet.pose.vote_targets import scheme_keypoints, segment_points_camera, stack_keypoints  # noqa: E402

LEVELS = {"exact (OracleConfig defaults)": OracleConfig(),
          "1 + 1/100 mm": OracleConfig(1.0, 1.0),
          "1 + 1/100 mm, shared 0.5": OracleConfig(1.0, 1.0, shared=0.5),
          "3 + 5/100 mm, 30 % outliers": OracleConfig(3.0, 5.0, 0.3)}
LOSSES = ("soft_l1", "huber", "cauchy")


def make_data(tmp: Path, scenes: int, images: int, points: int):
    """Synthetic LM-O test segments, the dataset, and the keypoints of each scheme."""
    from keygnet.bop.dataset import BopDataset
    from keygnet.bop.synth import SynthConfig, generate_dataset
    from keygnet.keypoints.heuristics import fps_keypoints
    from keygnet.segments import SegmentConfig, extract_segments

    root = generate_dataset(tmp / "synth", SynthConfig(scenes=scenes, images=images, seed=0, objects=("lmo",),
                                                       splits=("test",)), progress=False)
    seg = extract_segments(root, "test", SegmentConfig(num_points=points), progress=False)
    ds = BopDataset(root)
    objs = sorted(int(o) for o in seg.object_ids)
    centres = {o: ds.models_info[o].bbox_center for o in objs}
    fps = {o: fps_keypoints(ds.model(o, eval=True), 8, samples=20_000, seed=0) for o in objs}
    bbox = {}
    for o in objs:
        mn, mx = ds.models_info[o].min_xyz, ds.models_info[o].max_xyz
        c = np.array([[x, y, z] for x in (mn[0], mx[0]) for y in (mn[1], mx[1]) for z in (mn[2], mx[2])])
        bbox[o] = 2.0 * c[[0, 3, 5]]
    kps = {"radial": scheme_keypoints(bbox, centres, "radial"), "offset": scheme_keypoints(fps, centres, "offset"),
           "vector": scheme_keypoints(fps, centres, "vector")}
    return ds, seg, kps


def add_s(ds, seg, R, t, cache={}):
    """ADD(S) (S,) mm of poses R (S, 3, 3), t (S, 3) against the nearest-rotation GT."""
    from keygnet.metrics.errors import add_or_adi

    Rg = nearest_rotation(seg.R_m2c)
    out = np.empty(len(seg))
    for s in range(len(seg)):
        o = int(seg.obj_ids[s])
        if o not in cache:
            cache[o] = np.asarray(ds.model(o, eval=True).vertices, float)
        out[s] = float(add_or_adi(R[s][None], t[s][None], Rg[s][None], seg.t_m2c[s][None], cache[o],
                                  ds.models_info[o].is_symmetric)[0])
    return out


def row(ds, seg, scheme, level, stage, R, t, seconds):
    e = add_s(ds, seg, R, t)
    d = np.array([ds.models_info[int(o)].diameter for o in seg.obj_ids])
    return {"scheme": scheme, "votes": level, "stage": stage, "add_s_mean_mm": float(np.mean(e)),
            "add_s_median_mm": float(np.median(e)), "recall_0.1d": float(np.mean(e < 0.1 * d)),
            "ms_per_segment": 1000.0 * float(np.mean(seconds))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 scene x 2 images, 256 points, one noisy level")
    ap.add_argument("--out", type=Path, default=Path("bench_out/bench_refine.json"))
    args = ap.parse_args()
    scenes, images, points = (1, 2, 256) if args.quick else (2, 4, 1024)
    levels = dict(list(LEVELS.items())[:2]) if args.quick else LEVELS
    tmp = Path(tempfile.mkdtemp(prefix="bench_refine_"))
    t_start, cpu_start = time.perf_counter(), time.process_time()
    try:
        ds, seg, kps = make_data(tmp, scenes, images, points)
        objs = sorted(int(o) for o in seg.object_ids)
        tie = tiebreak_model_points(ds, objs, seed=0)
        icp_models = icp_model_points(ds, objs, seed=0)
        pts = segment_points_camera(seg)
        S = len(seg)
        rows = []
        for level, oc in levels.items():
            for scheme in ("radial", "offset", "vector"):
                sch = get_scheme(scheme)
                kp_model = stack_keypoints(kps[scheme], seg.obj_ids)
                votes = OracleVotes(scheme, oc).predict(seg, kps[scheme])
                R = np.repeat(np.eye(3)[None], S, 0)
                t = np.zeros((S, 3))
                sec = np.zeros(S)
                for s in range(S):  # what estimate_poses does: vote, then fit
                    t0 = time.perf_counter()
                    mp = tie[int(seg.obj_ids[s])] if sch.uses_model_points else None
                    vk = sch.vote(pts[s], votes[s], seg.K[s], kp_model[s], VotingConfig(), mp)
                    R[s], t[s], _ = sch.fit_pose(vk.keypoints, kp_model[s], seg.K[s])
                    sec[s] = time.perf_counter() - t0
                fit_name = {"radial": "trilateration + Kabsch", "offset": "Kabsch", "vector": "PnP"}[scheme]
                rows.append(row(ds, seg, scheme, level, f"{fit_name} (voting + fit)", R, t, sec))
                base_R, base_t = R, t
                if scheme == "radial":
                    for loss in LOSSES:
                        cfg = RefineConfig(lsq_loss=loss)
                        Rl, tl, sl = R.copy(), t.copy(), np.zeros(S)
                        for s in range(S):
                            t0 = time.perf_counter()
                            ref = refine_radial_pose(pts[s], votes[s], kp_model[s], R[s], t[s], cfg)
                            sl[s] = time.perf_counter() - t0
                            if ref.ok:
                                Rl[s], tl[s] = ref.R, ref.t
                        default = " (default)" if loss == RefineConfig().lsq_loss else ""
                        rows.append(row(ds, seg, scheme, level, f"+ LSQ on all radii, {loss}{default}", Rl, tl, sl))
                        if default:
                            base_R, base_t = Rl, tl
                Ri, ti, si = base_R.copy(), base_t.copy(), np.zeros(S)
                for s in range(S):
                    m = icp_models[int(seg.obj_ids[s])]
                    t0 = time.perf_counter()
                    ref = icp_point_to_plane(pts[s], m[:, :3], m[:, 3:], base_R[s], base_t[s], RefineConfig())
                    si[s] = time.perf_counter() - t0
                    if ref.ok:
                        Ri[s], ti[s] = ref.R, ref.t
                rows.append(row(ds, seg, scheme, level, "+ point-to-plane ICP" + (" (after LSQ)" if scheme == "radial"
                                                                                  else ""), Ri, ti, si))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    total, cpu = time.perf_counter() - t_start, time.process_time() - cpu_start
    print(f"{S} synthetic LM-O test segments x {points} points ({scenes} scenes x {images} images), oracle votes; "
          f"{total:.0f} s in all ({cpu:.0f} s CPU)")
    print("| votes | scheme | stage | mean ADD(S) mm | median ADD(S) mm | ADD(S) < 0.1 d | ms / segment |")
    print("|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['votes']} | {r['scheme']} | {r['stage']} | {r['add_s_mean_mm']:.2f} | "
              f"{r['add_s_median_mm']:.2f} | {100 * r['recall_0.1d']:.1f} % | {r['ms_per_segment']:.1f} |")
    write_json(args.out, {"rows": rows, "segments": S, "points": points, "scenes": scenes, "images": images,
                          "seconds": total, "cpu_seconds": cpu, "machine": platform.platform(),
                          "python": platform.python_version()})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
