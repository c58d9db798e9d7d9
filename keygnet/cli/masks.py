"""`keygnet masks DATASET --split SPLIT`: derive BOP's mask/, mask_visib/ and scene_gt_info.json."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `masks` verb."""
    p = subparsers.add_parser(
        "masks", help="derive mask/, mask_visib/ and scene_gt_info.json of a split (BOP's calc_gt_masks/info)",
        description="Render every GT-posed model by ray casting and write BOP's full and visible masks and "
                    "scene_gt_info.json where they are missing. Existing files are kept unless --force.")
    p.add_argument("dataset", help="BOP dataset root (holds models/ and the split folders)")
    p.add_argument("--split", required=True, help="split folder, e.g. test or train_pbr")
    p.add_argument("--force", action="store_true", help="overwrite existing masks and scene_gt_info.json")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--delta", type=float, default=None,
                   help="visibility tolerance in mm (default: the dataset's, 15; 5 for ITODD)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run `keygnet masks`."""
    from ..bop.masks import derive_masks

    rep = derive_masks(args.dataset, args.split, delta=args.delta, force=args.force, workers=args.workers,
                       progress=not args.quiet)
    print(f"{args.split}: {rep.images} images, {rep.instances} instances processed; "
          f"masks written {rep.masks_written}, kept {rep.masks_kept}; "
          f"scene_gt_info.json written {len(rep.gt_info_written)}, kept {len(rep.gt_info_kept)}")
    return 0
