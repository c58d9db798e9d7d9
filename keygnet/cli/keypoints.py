"""`keygnet keypoints METHOD DATASET --num N --out KP.json`: heuristic keypoints (fps, bbox, random)."""

from __future__ import annotations

import argparse
from pathlib import Path

METHODS = ("fps", "bbox", "random")


def register(sub: argparse._SubParsersAction) -> None:
    from ..vote_fields import VOTE_TYPES

    p = sub.add_parser("keypoints", help="heuristic keypoints: PVNet FPS, box corners, random search",
                       description="Compute keypoints (mm, BOP model frame) for every object of a BOP dataset and "
                                   "write one keypoint JSON file. fps: PVNet's farthest point sampling on the model "
                                   "surface; bbox: box corners (optionally the corners of minimum/maximum vote "
                                   "distance on segments, or RCVPose's layout); random: the paper's random-search "
                                   "baseline scored on segments.")
    p.add_argument("method", choices=METHODS)
    p.add_argument("dataset", type=Path, help="BOP dataset root")
    p.add_argument("--num", type=int, default=8, help="keypoints per object (centre not counted)")
    p.add_argument("--out", type=Path, required=True, help="output keypoint file (.json)")
    p.add_argument("--center", action="store_true", help="append the box centre as the last keypoint (PVNet/PVN3D)")
    p.add_argument("--objects", type=int, nargs="*", help="only these object ids")
    p.add_argument("--seed", type=int, default=0)
    g = p.add_argument_group("scoring on segments (bbox --select, random)")
    g.add_argument("--segments", type=Path, help="segment cache (.npz) from `keygnet segments`")
    g.add_argument("--model-surface", type=int, metavar="N", help="score on N model-surface samples per object "
                                                                   "instead of segments (the paper's Fig. 2 setting)")
    g.add_argument("--vote", choices=VOTE_TYPES, default="radial", help="vote type scored (default radial)")
    g.add_argument("--metric", choices=("w1", "kl", "js", "ce"), default="w1", help="distribution distance")
    g.add_argument("--max-segments", type=int, help="score on at most this many segments per object (seeded)")
    g.add_argument("--points", type=int, help="score on at most this many points per segment (seeded)")
    g.add_argument("--subset", choices=("all", "train", "val"), default="all",
                   help="use only one side of the seeded, per-object split of the segments "
                        "(SegmentSet.split(--val-fraction, --seed)): select on train, evaluate on val")
    g.add_argument("--val-fraction", type=float, default=0.5, help="validation share for --subset")
    g = p.add_argument_group("fps")
    g.add_argument("--samples", type=int, default=100_000, help="area-uniform surface samples (fps, oriented boxes)")
    g = p.add_argument_group("bbox")
    g.add_argument("--oriented", choices=("none", "pca", "min_volume"), default="none",
                   help="axis-aligned box (models_info) or an oriented box")
    g.add_argument("--scale", type=float, default=1.0, help="corner scale factor")
    g.add_argument("--scale-about", choices=("center", "origin"), default="center")
    g.add_argument("--layout", choices=("rcvpose",), help="RCVPose's Outside9 corners (oriented, x2 about origin)")
    g.add_argument("--select", choices=("min", "max"), help="the --num corners of minimum/maximum vote distance")
    g = p.add_argument_group("random")
    g.add_argument("--region", choices=("sphere", "bbox"), default="sphere")
    g.add_argument("--candidates", type=int, default=1000, help="random candidate sets per object")
    g.add_argument("--jitter", type=float, default=0.15, help="bbox region: ball radius around corners / diameter")
    g.add_argument("--radius", type=float, default=1.0, help="sphere region: radius / diameter")
    g.add_argument("--corner-scale", type=float, default=1.0, help="bbox region: corner scale about the centre")
    g.add_argument("--combine", choices=("ratio", "weighted"), default="ratio",
                   help="ratio: min W/D; weighted: min W/w_scale - weight*D/diameter")
    g.add_argument("--weight", type=float, default=1.0, help="dispersion weight for --combine weighted")
    g.add_argument("--min-dispersion", type=float, default=0.1,
                   help="reject sets with a pair closer than this x diameter")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..bop.dataset import BopDataset
    from ..errors import ConfigError
    from ..keypoints import heuristics as h
    from ..keypoints.io import save_keypoints
    from ..keypoints.scoring import model_surface_segments
    from ..segments import SegmentSet
    from ..fileio import check_writable
    from ..validation import check_number

    check_number("", "--seed", args.seed, 0, integer=True)
    check_number("", "--model-surface", args.model_surface, 1, integer=True, allow_none=True)
    check_writable(args.out)
    ds = BopDataset(args.dataset)
    segments = None
    if args.segments is not None and args.model_surface is not None:
        raise ConfigError("give --segments or --model-surface, not both")
    if args.segments is not None:
        segments = SegmentSet.load(args.segments)
        if args.subset != "all":
            segments = segments.split(args.val_fraction, args.seed)[0 if args.subset == "train" else 1]
    elif args.model_surface is not None:
        ids = args.objects or ds.obj_ids
        segments = model_surface_segments({o: ds.model(o) for o in ids}, args.model_surface, 1, args.seed)
    seg_source = str(args.segments) if args.segments else (f"model_surface:{args.model_surface}" if segments else None)
    if args.segments is not None and args.subset != "all":
        seg_source += f" ({args.subset} side of split({args.val_fraction}, seed {args.seed}))"
    if args.method == "fps":
        kpset = h.make_fps_set(ds, args.num, args.objects, args.samples, args.seed, args.center)
    elif args.method == "bbox":
        kpset = h.make_bbox_set(ds, args.num, args.objects, None if args.oriented == "none" else args.oriented,
                                args.scale, args.scale_about, args.layout, args.select, segments, args.vote,
                                args.metric, args.max_segments, args.points, args.seed, args.samples, args.center)
    else:
        if segments is None:
            raise ConfigError("the random search scores candidates on segments: give --segments CACHE "
                              "(or --model-surface N)")
        cfg = h.RandomSearchConfig(region=args.region, candidates=args.candidates, jitter=args.jitter,
                                   radius=args.radius, corner_scale=args.corner_scale, combine=args.combine,
                                   weight=args.weight, min_dispersion=args.min_dispersion,
                                   max_segments=64 if args.max_segments is None else args.max_segments,
                                   points=256 if args.points is None else args.points)
        kpset = h.make_random_set(ds, args.num, segments, args.objects, args.vote, args.metric, cfg, args.seed,
                                  args.center, progress=True)
    if seg_source:
        kpset.params["segments"] = seg_source
    save_keypoints(args.out, kpset)
    print("| object | keypoints | min pair / diameter | mean pair / diameter |")
    print("|---|---:|---:|---:|")
    for obj_id, k in kpset.keypoints.items():
        d = np.linalg.norm(k[:, None] - k[None], axis=-1)[np.triu_indices(len(k), 1)]
        diam = ds.models_info[obj_id].diameter
        print(f"| {obj_id} | {len(k)} | {d.min() / diam:.3f} | {d.mean() / diam:.3f} |")
    skipped = [o for o in (args.objects or ds.obj_ids) if o not in kpset.keypoints]
    if skipped:
        print(f"objects without segments, skipped: {skipped}")
    print(f"wrote {kpset.method} keypoints of {len(kpset.keypoints)} objects to {args.out}")
    return 0
