"""Vector (PVNet) voting fed by an offset network: does the vector scheme fail at regression or at voting?

The bench's vector networks regress per-point unit image vectors and score ~1 % ADD(S) (docs/bench.md). The offset
(PVN3D) networks regress 3D offsets to the same keypoints (FPS-8 + centre) and score ~38 %. This script takes the
bench's paired offset MIMO network, turns its predicted offsets into the image directions PVNet votes with
(from each point's pixel to the pixel of p + offset), and runs the vector pipeline (RANSAC voting, PnP) on the bench's
test segments; beside it, the vector network's own votes and the offset pipeline on the same offsets. ADD(S) < 0.1 d
over the test segments (ADI for the symmetric objects), first network only (no refiner).

    python experiments/vector_from_offsets.py --bench bench_small
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


class _Directions:
    """Vector votes from an offset source: unit vectors from each point's pixel to the pixel of point + offset."""

    scheme = "vector"

    def __init__(self, offsets, cols: np.ndarray):
        self.offsets, self.cols = offsets, cols

    def predict(self, segments, keypoints=None):
        from keygnet.geometry import project
        from keygnet.pose.vote_targets import segment_points_camera

        off = self.offsets.predict(segments)[:, self.cols]  # (S, K, N, 3) mm
        p = segment_points_camera(segments)  # (S, N, 3)
        S, K, N, _ = off.shape
        k_uv = project((p[:, None] + off).reshape(S, K * N, 3), segments.K).reshape(S, K, N, 2)
        d = k_uv - project(p, segments.K)[:, None]
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


class _Columns:
    def __init__(self, source, cols: np.ndarray):
        self.source, self.cols, self.scheme = source, cols, source.scheme

    def predict(self, segments, keypoints=None):
        return self.source.predict(segments)[:, self.cols]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True, help="a finished `keygnet bench --preset small` folder")
    ap.add_argument("--seed", type=int, default=0, help="the training seed of the networks read")
    args = ap.parse_args()

    from keygnet.bench.data import prepare_data
    from keygnet.bench.presets import PRESETS
    from keygnet.bench.stats import bootstrap_ci
    from keygnet.bop.dataset import BopDataset
    from keygnet.keypoints.io import load_keypoints
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses, tiebreak_model_points
    from keygnet.pose.regressor import VoteRegressor
    from keygnet.metrics.errors import ModelPoints, add, adi
    from keygnet.pose.vote_targets import model_centres, scheme_keypoints

    preset = PRESETS["small"]
    data = prepare_data(args.bench, preset.data, progress=False)
    tds = BopDataset(data.test_dataset_root) if data.test_root is not None else BopDataset(data.root)
    test = data.test
    objs = sorted(int(o) for o in test.object_ids)
    fps = dict(load_keypoints(args.bench / "keypoints" / "offset_fps.json").keypoints)
    kps = scheme_keypoints(fps, model_centres(tds.models_info), "offset")  # FPS-8 + centre, as vector's
    cols = np.arange(9)  # the paired networks list the heuristic set first
    off_net = VoteRegressor.load(args.bench / "nets" / f"synth__offset__paired__mimo__paired__t{args.seed}" /
                                 "regressor.pt")
    vec_net = VoteRegressor.load(args.bench / "nets" / f"synth__vector__paired__mimo__paired__t{args.seed}" /
                                 "regressor.pt")
    for net in (off_net, vec_net):
        for o in objs:
            if not np.allclose(net.keypoints[o][:9], kps[o], atol=1e-6):
                raise SystemExit(f"{args.bench}: the networks' first 9 keypoints are not FPS-8 + centre")
    pts = tiebreak_model_points(tds, objs, 1000, args.seed)
    info = tds.models_info
    rows = []
    for name, scheme, source in (("vector network -> vector voting", "vector", _Columns(vec_net, cols)),
                                 ("offset network -> image directions -> vector voting", "vector",
                                  _Directions(off_net, cols)),
                                 ("offset network -> offset voting", "offset", _Columns(off_net, cols))):
        res = estimate_poses(test, kps, source, PipelineConfig(scheme=scheme), progress=True)
        ok = np.zeros(len(test), bool)
        for o in objs:  # ADD (ADI for the symmetric objects) < 0.1 d of each segment's pose
            m = np.flatnonzero(test.obj_ids == o)
            found = res.ok[m] & np.all(np.isfinite(res.R[m]), axis=(1, 2)) & np.all(np.isfinite(res.t[m]), axis=1)
            R = np.where(found[:, None, None], res.R[m], np.eye(3))
            t = np.where(found[:, None], res.t[m], 0.0)
            e = (adi if info[o].is_symmetric else add)(R, t, test.R_m2c[m], test.t_m2c[m], ModelPoints(pts[o]))
            ok[m] = found & (e < 0.1 * float(info[o].diameter))
        ci = bootstrap_ci(ok)
        px = np.nanmean(res.kp_err_px) if scheme == "vector" else float("nan")
        rows.append((name, ci, float(np.nanmean(res.kp_err_mm)), px))
    print("\n| votes -> voting | ADD(S) % (segments) | kp err mm | kp err px |\n|---|---:|---:|---:|")
    for name, ci, mm, px in rows:
        print(f"| {name} | {100 * ci.mean:.1f} [{100 * ci.low:.1f}, {100 * ci.high:.1f}] | {mm:.1f} | {px:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
