"""`keygnet optimize --segments CACHE --vote TYPE --num-keypoints N --out KP.json`: the loss minimised directly."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ..optimize import INITS
    from ..vote_fields import VOTE_TYPES
    from .train import add_loss_arguments

    p = sub.add_parser("optimize", help="minimise the KeyGNet loss directly over each object's keypoints (no network)",
                       description="The baseline the paper never ran: the same loss (vote-distribution distance over "
                                   "all keypoint pairs + dispersion, the same bound and units) minimised by Adam over "
                                   "the keypoint coordinates of every object, on its segments, from FPS, box-corner "
                                   "and random starts; the best start per object is kept.")
    p.add_argument("--segments", type=Path, required=True, help="segment cache (.npz)")
    p.add_argument("--vote", choices=VOTE_TYPES, default="radial")
    p.add_argument("--num-keypoints", type=int, default=3)
    p.add_argument("--out", type=Path, required=True, help="keypoint file to write (.json)")
    p.add_argument("--dataset", type=Path, help="BOP dataset root (default: the one the cache was made from)")
    p.add_argument("--init", nargs="+", default=["fps", "bbox", "random"], metavar="START",
                   help=f"starts: {', '.join(INITS)} or a keypoint file KP.json, started from exactly as written "
                        "(default fps bbox random; bbox = bbox-min + rcvpose, bbox-min = `keygnet keypoints bbox "
                        "--select min` on the same segments)")
    p.add_argument("--keep-start-separation", type=float, default=0.0,
                   help="> 0: each start's closest keypoint pair is kept at least this x its distance at the start "
                        "(e.g. 1.02 with --init rcvpose: never closer than RCVPose's corners)")
    p.add_argument("--random-starts", type=int, default=4)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--max-segments", type=int, default=128, help="segments per object used (seeded subset)")
    p.add_argument("--points", type=int, default=256, help="points per segment used (seeded subset)")
    p.add_argument("--bound", choices=("sphere", "box", "none"), default="sphere")
    p.add_argument("--bound-radius", type=float, default=2.0, help="in model-box half-diagonals")
    p.add_argument("--objects", type=int, nargs="+", help="only these object ids")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    add_loss_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..bop.dataset import BopDataset
    from ..errors import ConfigError
    from ..keypoints.io import save_keypoints
    from ..optimize import INITS, OptimizeConfig, optimize_keypoints, optimized_keypoint_set
    from ..segments import SegmentSet, dataset_root_of
    from ..train.loss import LossConfig
    from ..devices import resolve_device
    from ..fileio import check_writable
    from .train import apply_loss_arguments

    resolve_device(args.device)  # a bad --device: one line, before any work
    check_writable(args.out)

    seg = SegmentSet.load(args.segments)
    root = dataset_root_of(seg, args.dataset, args.segments)
    ds = BopDataset(root)
    loss = LossConfig(vote_type=args.vote)
    apply_loss_arguments(loss, args)
    try:
        loss.__post_init__()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    names = tuple(i for i in args.init if i in INITS)
    files = [Path(i) for i in args.init if i not in INITS]
    bad = [str(f) for f in files if f.suffix != ".json"]
    if bad:
        raise ConfigError(f"--init {' '.join(bad)}: expected one of {', '.join(INITS)} or a keypoint file (.json)")
    cfg = OptimizeConfig(num_keypoints=args.num_keypoints, loss=loss, inits=names,
                         random_starts=args.random_starts, steps=args.steps, lr=args.lr,
                         max_segments=args.max_segments, points=args.points, bound=args.bound,
                         bound_radius=args.bound_radius, seed=args.seed,
                         keep_start_separation=args.keep_start_separation)
    res = optimize_keypoints(ds, seg, cfg, args.objects, device=args.device, progress=True, start_files=files)
    path = save_keypoints(args.out, optimized_keypoint_set(ds, res, cfg))
    for o in res.keypoints:
        print(f"object {o}: best start {res.chosen[o]}, loss {res.losses[o][res.chosen[o]]:.5f}")
    print(f"wrote {path}")
    return 0
