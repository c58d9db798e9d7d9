"""Benchmark: the keypoint selection's search on a benchmark folder's bank, batched PnP against one PnP per segment.

    .venv/bin/python benchmarks/select_search.py --bench DIR --preset select --scheme vector \\
        [--objects 2] [--out bench_out/select_search.json]

DIR is a `keygnet bench --preset select` (or `select-guarded`) run whose bank network for the scheme is trained
(DIR/nets/bank__<scheme>__mimo__t<seed>). Both arms run `keygnet.bench.selected.select_keypoints` on the folder's
data, reading and writing nothing there: the bank is voted on the validation split, then searched. The
baseline arm replaces the search's batched PnP (keygnet.pose.pnp_batch.solve_pnp_batch) by the scheme's
per-segment fit (`Scheme.fit_pose`: OpenCV's EPnP + LM, one segment at a time), which is what the search did
before. Printed and written: each arm's voting and search seconds, the search ratio, and whether the two arms and
the folder's own selected set (DIR/keypoints/<scheme>_selected.json) chose the same subsets. `--objects N` limits
the run to the first N objects (and their validation segments) to keep the baseline arm short. Not in `make
bench` (it needs a benchmark folder).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from keygnet.bench.data import split_data  # noqa: E402
from keygnet.bench.keypoints import set_name  # noqa: E402
from keygnet.bench.layout import RunLayout  # noqa: E402
from keygnet.bench.presets import get_preset  # noqa: E402
from keygnet.bench.selected import KIND, select_keypoints  # noqa: E402
from keygnet.fileio import write_json  # noqa: E402
from keygnet.keypoints.io import load_keypoints  # noqa: E402
from keygnet.pose import pnp_batch  # noqa: E402
from keygnet.pose.pnp_batch import PoseFits  # noqa: E402
from keygnet.pose.schemes import get_scheme  # noqa: E402


def per_segment_pnp(object_points, image_points, K, valid=None, iterations=20):
    """The baseline: Scheme.fit_pose (OpenCV EPnP + LM) on each segment in turn; solve_pnp_batch's signature."""
    sch = get_scheme("vector")
    u = np.asarray(image_points, np.float64)
    S, N = u.shape[:2]
    X = np.broadcast_to(np.asarray(object_points, np.float64), (S, N, 3))
    Kb = np.broadcast_to(np.asarray(K, np.float64), (S, 3, 3))
    fits = [sch.fit_pose(u[s], X[s], Kb[s]) for s in range(S)]
    return PoseFits(np.stack([f.R for f in fits]), np.stack([f.t for f in fits]), np.array([f.ok for f in fits]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True)
    ap.add_argument("--preset", default="select")
    ap.add_argument("--scheme", default="vector")
    ap.add_argument("--objects", type=int, default=None, help="the first N objects only")
    ap.add_argument("--out", type=Path, default=Path("bench_out/select_search.json"))
    args = ap.parse_args()
    preset = get_preset(args.preset, schemes=(args.scheme,))
    _, ds, obj_ids, trn, val, scale = split_data(args.bench, preset.data, preset.val_fraction, progress=False)
    if args.objects:
        obj_ids = obj_ids[: args.objects]
        val = val.subset(np.flatnonzero(np.isin(val.obj_ids, obj_ids)))
    layout = RunLayout(args.bench)
    baselines = {k: load_keypoints(layout.keypoint_file(args.scheme, set_name(args.scheme, k))).keypoints
                 for k in preset.select_baselines}
    pnp_batch.solve_pnp_batch(np.zeros((1, 4, 3)) + np.eye(4, 3), np.zeros((1, 4, 2)), np.eye(3))  # compile first
    arms = {}
    for arm in ("batched", "per_segment"):
        original = pnp_batch.solve_pnp_batch
        if arm == "per_segment":
            pnp_batch.solve_pnp_batch = per_segment_pnp
        try:
            kp = select_keypoints(args.bench, ds, trn, val, preset, args.scheme, obj_ids, scale, progress=False,
                                  baselines=baselines)
        finally:
            pnp_batch.solve_pnp_batch = original
        arms[arm] = {"vote_s": kp.params["vote_s"], "select_s": kp.params["select_s"],
                     "indices": {str(o): list(v) for o, v in kp.params["indices"].items()}}
    folder = load_keypoints(layout.keypoint_file(args.scheme, KIND)).params["indices"]
    same = arms["batched"]["indices"] == arms["per_segment"]["indices"]
    same_folder = all(list(folder[o]) == arms["batched"]["indices"][o] for o in arms["batched"]["indices"])
    ratio = arms["per_segment"]["select_s"] / arms["batched"]["select_s"]
    print("| arm | objects | validation segments | vote s | search s |")
    print("|---|---:|---:|---:|---:|")
    for arm, r in arms.items():
        print(f"| {arm} | {len(obj_ids)} | {len(val)} | {r['vote_s']:.1f} | {r['select_s']:.1f} |")
    print(f"search ratio per_segment / batched: {ratio:.2f}x; same subsets: {same}; "
          f"same as the folder's: {same_folder}")
    write_json(args.out, {"bench": str(args.bench), "preset": args.preset, "scheme": args.scheme,
                          "objects": obj_ids, "validation_segments": len(val), "arms": arms, "search_ratio": ratio,
                          "same_subsets": same, "same_as_folder": same_folder})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
