"""`keygnet compare --segments TRAIN --test-segments TEST --vote TYPE --num-keypoints N --out DIR`."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ..vote_fields import VOTE_TYPES

    p = sub.add_parser("compare", help="score heuristic, searched, optimised and KeyGNet keypoints on held-out segments",
                       description="FPS, box corners (RCVPose's and the minimum-vote-distance ones), random search, "
                                   "direct optimisation at every --dispersion-weight, and KeyGNet read-outs "
                                   "(--keygnet files, or --train to train them here), all scored on the held-out "
                                   "segments; writes DIR/compare.md, compare.json, tradeoff.png, analysis.*, sets/.")
    p.add_argument("--segments", type=Path, required=True, help="training segments (fit, select, optimise)")
    p.add_argument("--test-segments", type=Path, help="held-out segments (default: --val-fraction of --segments)")
    p.add_argument("--val-fraction", type=float, default=0.3, help="held-out share when --test-segments is absent")
    p.add_argument("--vote", choices=VOTE_TYPES, default="radial")
    p.add_argument("--num-keypoints", type=int, default=3)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--dataset", type=Path, help="BOP dataset root (default: the one the cache was made from)")
    p.add_argument("--dispersion-weight", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.6],
                   help="the sweep of dispersion weights (optimize, and --train)")
    p.add_argument("--keygnet", type=Path, nargs="*", default=[], help="KeyGNet keypoint files (RUN/keypoints.json)")
    p.add_argument("--train", action="store_true", help="train KeyGNet here at every --dispersion-weight")
    p.add_argument("--train-preset", choices=("paper", "cpu"), default="cpu")
    p.add_argument("--train-config", type=Path, help="YAML config for --train")
    p.add_argument("--train-epochs", type=int)
    p.add_argument("--steps", type=int, default=400, help="direct-optimisation steps")
    p.add_argument("--max-segments", type=int, default=48, help="training segments per object for optimise/select")
    p.add_argument("--points", type=int, default=256, help="points per training segment for optimise/select")
    p.add_argument("--candidates", type=int, default=1000, help="random-search candidates per object")
    p.add_argument("--analysis-segments", type=int, default=200, help="held-out segments per object scored")
    p.add_argument("--min-separation", type=float, default=0.25, help="separation floor in the loss, x diameter (0 = off)")
    p.add_argument("--dispersion-frame", choices=("box", "euclidean"), default="box")
    p.add_argument("--anchored", action="store_true",
                   help="also optimise from each heuristic, keeping its closest-pair distance ('optimize from H')")
    p.add_argument("--anchor-weights", type=float, nargs="+", default=[0.001, 0.01, 0.1],
                   help="dispersion weights of the anchored families")
    p.add_argument("--keep-start", type=float, default=1.02,
                   help="anchored floor: this x the heuristic's closest-pair distance")
    p.add_argument("--anchor-bound-radius", type=float, default=2.5,
                   help="bound of the anchored families, x the box half-diagonal (2.5 contains RCVPose's corners)")
    p.add_argument("--anchor-segments", type=int, default=128, help="training segments per object, anchored families")
    p.add_argument("--reuse", action="store_true",
                   help="load the sets already in OUT/sets/ (same settings) instead of rebuilding them, e.g. to add "
                        "--keygnet files")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..bop.dataset import BopDataset
    from ..compare import CompareConfig, load_keygnet_sets, run_comparison
    from ..keypoints.io import load_keypoints
    from ..segments import SegmentSet, dataset_root_of
    from ..devices import resolve_device
    from ..fileio import check_writable

    resolve_device(args.device)  # a bad --device: one line, before any work
    check_writable(args.out, directory=True)
    seg = SegmentSet.load(args.segments)
    if args.test_segments:
        train, test = seg, SegmentSet.load(args.test_segments)
    else:
        train, test = seg.split(args.val_fraction, args.seed)
    root = dataset_root_of(seg, args.dataset, args.segments)
    ds = BopDataset(root)
    cfg = CompareConfig(vote_type=args.vote, num_keypoints=args.num_keypoints,
                        weights=tuple(args.dispersion_weight), seed=args.seed, optimize_steps=args.steps,
                        optimize_segments=args.max_segments, optimize_points=args.points,
                        random_candidates=args.candidates, analysis_segments=args.analysis_segments,
                        min_separation=args.min_separation, dispersion_frame=args.dispersion_frame,
                        anchored=args.anchored, anchor_weights=tuple(args.anchor_weights), keep_start=args.keep_start,
                        anchor_bound_radius=args.anchor_bound_radius, anchor_segments=args.anchor_segments,
                        reuse=args.reuse)
    kg = load_keygnet_sets(args.keygnet, ds.obj_ids) if args.keygnet else {}
    if args.train:
        from ..train.config import load_config, preset
        from ..train.trainer import train as train_run

        for w in cfg.weights:
            tc = load_config(args.train_config, preset(args.train_preset)) if args.train_config \
                else preset(args.train_preset)
            tc.loss.vote_type, tc.num_keypoints, tc.loss.dispersion_weight = args.vote, args.num_keypoints, w
            tc.loss.min_separation = args.min_separation
            tc.loss.dispersion_frame = args.dispersion_frame
            tc.seed = args.seed
            if args.train_epochs is not None:
                tc.epochs = args.train_epochs
            run_dir = args.out / "keygnet" / f"w{w:g}"
            done = (run_dir / "keypoints.json").is_file()
            if not done:
                train_run(tc, train, run_dir, dataset_root=root, resume=(run_dir / "checkpoint.pt").is_file(),
                          device=args.device)
            kg.setdefault("keygnet", {})[float(w)] = load_keypoints(run_dir / "keypoints.json", ds.obj_ids)
    res = run_comparison(ds, train, test, cfg, args.out, kg)
    print(open(res.files["markdown"]).read(), end="")
    print(f"wrote {args.out / 'compare.md'}, {res.files['plot']}")
    return 0
