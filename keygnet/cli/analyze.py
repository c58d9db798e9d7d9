"""`keygnet analyze KP.json [KP2.json ...] --segments CACHE --vote TYPE --out DIR`: compare keypoint sets."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ..vote_fields import VOTE_TYPES

    p = sub.add_parser("analyze", help="vote-distribution distances, dispersion and vote magnitudes of keypoint sets",
                       description="Analyse one or more keypoint files on the same segments: per object and "
                                   "overall, the mean pairwise distance between the keypoints' vote distributions, "
                                   "the keypoints' dispersion and the spread of the vote magnitudes; one markdown "
                                   "table and one JSON, the paper's motivation figure per object and a 3D view.")
    p.add_argument("keypoints", type=Path, nargs="+", help="keypoint files (.json)")
    p.add_argument("--segments", type=Path, help="segment cache (.npz) from `keygnet segments`")
    p.add_argument("--model-surface", type=int, metavar="N",
                   help="instead of segments: N area-uniform samples of each whole model surface (the paper's Fig. 2 "
                        "setting; needs the dataset)")
    p.add_argument("--vote", choices=VOTE_TYPES, default="radial")
    p.add_argument("--metric", choices=("w1", "kl", "js", "ce"), default="w1")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--names", nargs="+", help="one display name per keypoint file (default: file stems)")
    p.add_argument("--dataset", type=Path, help="BOP dataset root for models_info and the 3D views "
                                                "(default: the keypoint file's or the segments' dataset)")
    p.add_argument("--max-segments", type=int, help="at most this many segments per object (seeded)")
    p.add_argument("--points", type=int, help="at most this many points per segment (seeded)")
    p.add_argument("--subset", choices=("all", "train", "val"), default="all",
                   help="use only one side of the seeded, per-object split of the segments "
                        "(SegmentSet.split(--val-fraction, --seed)): select on train, evaluate on val")
    p.add_argument("--val-fraction", type=float, default=0.5, help="validation share for --subset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fig2", nargs=3, metavar=("FPS", "BBOX_MIN", "BBOX_MAX"),
                   help="names of the three sets of the paper's Fig. 2: adds its per-object verdict table")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..analysis_report import analysis_report
    from ..fileio import check_writable
    from ..validation import check_number

    check_number("", "--seed", args.seed, 0, integer=True)
    check_number("", "--model-surface", args.model_surface, 1, integer=True, allow_none=True)
    check_writable(args.out, directory=True)

    rep = analysis_report(args.keypoints, args.out, segments=args.segments, model_surface=args.model_surface,
                          vote_type=args.vote, metric=args.metric, names=args.names, dataset=args.dataset,
                          max_segments=args.max_segments, points=args.points, subset=args.subset,
                          val_fraction=args.val_fraction, seed=args.seed, fig2=args.fig2, plots=not args.no_plots)
    print(rep.text, end="")
    if not args.no_plots:
        print(f"figures: {args.out}/votes_obj*.png, {args.out}/keypoints_obj*.png")
    print(f"wrote {rep.markdown} and {rep.json}")
    return 0
