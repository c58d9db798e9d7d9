"""`keygnet synth OUT`: generate a synthetic BOP dataset (LM-O models and procedural shapes)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `synth` verb."""
    p = subparsers.add_parser(
        "synth", help="generate a synthetic BOP dataset (train_pbr and test splits, masks, GT info)",
        description="Render BOP-format scenes of the real LM-O models and procedural shapes on a table by ray "
                    "casting: rgb, 16-bit depth, masks, scene_camera/gt/gt_info JSON, models and models_info. "
                    "Same seed, same bytes. An interrupted run resumes when started again with the same options.")
    p.add_argument("out", help="output dataset folder (created)")
    p.add_argument("--scenes", type=int, default=2, help="scenes per split (default 2)")
    p.add_argument("--images", type=int, default=10, help="images per scene (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--objects", nargs="+", default=["all"], metavar="OBJ",
                   help="lmo, shapes, all (default), object ids or shape names (can box mug l_bracket duck cone)")
    p.add_argument("--split-names", nargs="+", default=["train_pbr", "test"], metavar="SPLIT",
                   help="splits to write (default: train_pbr test); train_pbr images are .jpg, others .png")
    p.add_argument("--min-objects", type=int, default=3, help="fewest objects per image (default 3)")
    p.add_argument("--max-objects", type=int, default=6, help="most objects per image (default 6)")
    p.add_argument("--depth-noise", type=float, default=0.0, metavar="MM", help="Gaussian depth noise std in mm")
    p.add_argument("--depth-scale", type=float, default=0.1, help="mm per raw depth unit (default 0.1)")
    p.add_argument("--views-per-layout", type=int, default=1,
                   help="consecutive images of a scene that share one object arrangement (default 1)")
    p.add_argument("--sensor", action="store_true",
                   help="store the depth a Kinect-v1-like sensor would measure (keygnet.bop.sensor.SensorConfig "
                        "defaults: noise growing with depth, disparity quantisation, missing depth at edges, grazing "
                        "and dark surfaces); masks stay those of the exact depth")
    p.add_argument("--distractors", type=int, default=0, metavar="N",
                   help="N procedural shapes per image that are not GT objects, placed to occlude them (default 0; "
                        "the shapes among --objects are not used)")
    p.add_argument("--plane", action="store_true", help="a textured wall behind the objects")
    p.add_argument("--lmo-root", default=None, help="the LM-O sample with the real models (default: found)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--force", action="store_true", help="overwrite a folder made with other options")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run `keygnet synth`."""
    from ..bop.dataset import BopDataset
    from ..bop.sensor import SensorConfig
    from ..bop.synth import SynthConfig, generate_dataset
    from ..fileio import check_writable

    check_writable(args.out, directory=True)
    cfg = SynthConfig(scenes=args.scenes, images=args.images, seed=args.seed, objects=tuple(args.objects),
                      splits=tuple(args.split_names), min_objects=args.min_objects, max_objects=args.max_objects,
                      depth_noise=args.depth_noise, depth_scale=args.depth_scale,
                      views_per_layout=args.views_per_layout, lmo_root=args.lmo_root,
                      sensor=SensorConfig() if args.sensor else None, distractors=args.distractors, plane=args.plane)
    out = generate_dataset(args.out, cfg, workers=args.workers, progress=not args.quiet, force=args.force)
    ds = BopDataset(out)
    print(f"wrote {out}: objects {', '.join(map(str, ds.obj_ids))}")
    for name in ds.splits():
        sp = ds.split(name)
        n_inst = sum(len(g) for s in sp.scenes() for g in s.gt.values())
        print(f"  {name}: {len(sp.scene_ids)} scenes, {sp.num_images()} images, {n_inst} instances")
    return 0
