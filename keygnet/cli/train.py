"""`keygnet train --segments CACHE --vote TYPE --num-keypoints N --out RUN`: train KeyGNet, write RUN/keypoints.json.

Multi-GPU / multi-node: launch the same command with torchrun, e.g.
    torchrun --nproc_per_node 4 -m keygnet train --segments C.npz --vote radial --num-keypoints 3 --out RUN
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_loss_arguments(p: argparse.ArgumentParser) -> None:
    """Loss flags shared by `train` and `optimize` (None = keep the config's value)."""
    from ..distributions import METRICS
    from ..train.loss import GP_FORMS, UNITS

    g = p.add_argument_group("loss")
    g.add_argument("--dispersion-weight", type=float, help="weight w of the dispersion term (x beta)")
    g.add_argument("--gamma", type=float, help="dispersion decay gamma (per loss unit; paper 0.5)")
    g.add_argument("--metric", choices=METRICS, help="vote-distribution distance (w1 default; kl/js/ce ablation)")
    g.add_argument("--gp-lambda", type=float, help="gradient-penalty weight lambda (paper 10; 0 disables)")
    g.add_argument("--gp-form", choices=GP_FORMS, help="penalty on the votes (paper) or on the network input (official)")
    g.add_argument("--units", choices=UNITS, help="loss unit: each object's radius (default) or the dataset scale")
    g.add_argument("--min-separation", type=float, help="separation floor, fraction of the diameter (0 = off)")
    g.add_argument("--dispersion-frame", choices=("box", "euclidean"),
                   help="dispersion distances per axis in half box sizes (default) or Euclidean in loss units")


def apply_loss_arguments(loss, args: argparse.Namespace) -> None:
    for flag, name in (("dispersion_weight", "dispersion_weight"), ("gamma", "gamma"), ("metric", "metric"),
                       ("gp_lambda", "gp_lambda"), ("gp_form", "gp_form"), ("units", "units"),
                       ("min_separation", "min_separation"), ("dispersion_frame", "dispersion_frame")):
        v = getattr(args, flag, None)
        if v is not None:
            setattr(loss, name, v)


def register(sub: argparse._SubParsersAction) -> None:
    from ..train.config import KEYPOINT_SOURCES, PRESETS, READOUTS
    from ..vote_fields import VOTE_TYPES

    p = sub.add_parser("train", help="train KeyGNet on a segment cache and write RUN/keypoints.json",
                       description="Train the KeyGNet graph network (one network for all objects of the dataset) on "
                                   "visible-surface segments; checkpoints every epoch, best checkpoint by validation "
                                   "loss, per-object keypoints read out at the end. Settings: preset, then --config "
                                   "YAML, then flags.")
    p.add_argument("--segments", type=Path, required=True, help="segment cache (.npz from `keygnet segments`)")
    p.add_argument("--vote", choices=VOTE_TYPES, help="voting scheme the keypoints are learned for")
    p.add_argument("--num-keypoints", type=int, help="keypoints per object (3 for radial, 8 for offset/vector)")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--config", type=Path, help="YAML config (see keygnet.train.config)")
    p.add_argument("--preset", choices=PRESETS, help="starting point: paper sizes or a 2-core CPU run (default paper)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--dataset", type=Path, help="BOP dataset root (default: the one the cache was made from)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--micro-batch", type=int, help="gradient-accumulation chunk (0 = whole batch)")
    p.add_argument("--points", type=int, help="points per segment fed to the network")
    p.add_argument("--optimizer", choices=("sgd", "adam"))
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--readout", choices=READOUTS, help="per-object keypoints from the model cloud (default), "
                                                       "from the object's segments, or one shared set")
    p.add_argument("--bound", choices=("sphere", "box", "none"), help="keypoint bound (default sphere)")
    p.add_argument("--bound-radius", type=float, help="bound radius in model-box half-diagonals (default 2)")
    p.add_argument("--keep-separation-of", type=Path, metavar="KP.json",
                   help="keypoint file (e.g. a heuristic's): every object's learned keypoints are held at least "
                        "--keep-separation-margin x its closest-pair distance apart (a per-object separation floor)")
    p.add_argument("--keep-separation-margin", type=float, default=1.02,
                   help="margin over that closest-pair distance (the floor is a soft penalty; default 1.02)")
    p.add_argument("--start-from", type=Path, metavar="KP.json",
                   help="keypoint file (e.g. a heuristic's, with every object): the network predicts a change of "
                        "these keypoints and starts from them (its last layer starts at zero)")
    p.add_argument("--keypoints-from", choices=KEYPOINT_SOURCES,
                   help="keypoints that score a training segment: the network's output on it (segment, default, "
                        "the paper), its object's mean output over the batch (object-mean), or the output on its "
                        "object's model cloud, the read-out's input (model)")
    p.add_argument("--anchor-name", help="name of the keypoint set of --keep-separation-of / --start-from, for "
                                         "`keygnet compare` (default: its file stem)")
    p.add_argument("--recompute", action="store_true",
                   help="recompute the backbone's layers in the backward instead of keeping their activations "
                        "(paper step at B 32: 2.8 -> 1.9 GB peak, same numbers, slower step; may be turned on or "
                        "off when resuming)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_loss_arguments(p)
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace):
    """preset -> YAML -> flags."""
    from ..train.anchoring import anchor_config
    from ..train.config import load_config, preset

    base = preset(args.preset or "paper")
    cfg = load_config(args.config, base=None if args.preset is None else base) if args.config else base
    if args.vote:
        cfg.loss.vote_type = args.vote
    if args.num_keypoints is not None:
        cfg.num_keypoints = args.num_keypoints
    for flag, name in (("epochs", "epochs"), ("batch_size", "batch_size"), ("micro_batch", "micro_batch"),
                       ("points", "points"), ("seed", "seed"), ("readout", "readout"), ("bound", "bound"),
                       ("bound_radius", "bound_radius"), ("keypoints_from", "keypoints_from")):
        v = getattr(args, flag, None)
        if v is not None:
            setattr(cfg, name, v)
    if args.optimizer:
        cfg.optim.name = args.optimizer
    if args.lr is not None:
        cfg.optim.lr = args.lr
    apply_loss_arguments(cfg.loss, args)
    cfg.loss.__post_init__()
    if getattr(args, "recompute", False):
        cfg.model.recompute = True
        cfg.model.__post_init__()
    anchor_config(cfg, getattr(args, "start_from", None), getattr(args, "keep_separation_of", None),
                  getattr(args, "keep_separation_margin", 1.02), getattr(args, "anchor_name", None))
    return cfg.validate()


def run(args: argparse.Namespace) -> int:
    from ..train.trainer import train
    from ..fileio import check_writable

    check_writable(args.out, directory=True)
    cfg = build_config(args)
    res = train(cfg, args.segments, args.out, dataset_root=args.dataset, resume=args.resume, device=args.device,
                progress=not args.no_progress)
    if res.keypoints_path is not None:
        print(f"best epoch {res.best_epoch + 1}/{res.epochs_done} (validation loss {res.best_val:.5f}); "
              f"keypoints written to {res.keypoints_path}")
    return 0
