"""`keygnet pose-train` and `keygnet pose-estimate`: the keypoint-voting pose estimator (keygnet.pose).

    keygnet pose-train --segments TRAIN.npz --keypoints KP.json --scheme offset --mode mimo --out RUN
    keygnet pose-estimate --segments TEST.npz --regressor RUN/regressor.pt --out est.csv
    keygnet pose-estimate --segments TEST.npz --keypoints KP.json --scheme radial --oracle --noise-mm 1 --out est.csv
    keygnet pose-estimate --segments TEST.npz --regressor RUN/regressor.pt --icp --out est.csv
    keygnet eval-poses est.csv --dataset ROOT --split test --out SCORES
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, NamedTuple


def _add_common(p: argparse.ArgumentParser) -> None:
    from ..pose.schemes import scheme_names

    p.add_argument("--segments", type=Path, required=True, help="segment cache (.npz from `keygnet segments`)")
    p.add_argument("--dataset", type=Path, help="BOP dataset root (default: the one the cache was made from)")
    p.add_argument("--scheme", choices=scheme_names(), help="voting scheme (default: the keypoint file's vote type)")
    p.add_argument("--centre", choices=("auto", "yes", "no"), default="auto",
                   help="add the bbox centre as a keypoint: auto = as the anchor does (PVNet, PVN3D yes; RCVPose no)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_oracle_noise_flags(p: argparse.ArgumentParser) -> None:
    """The oracle's noise flags (read by `oracle_config_of`): the four noise parameters, or a fitted noise model."""
    p.add_argument("--noise-mm", type=float, default=0.0, help="oracle: displacement sigma at distance 0 (mm)")
    p.add_argument("--noise-per-100mm", type=float, default=0.0, help="oracle: sigma growth per 100 mm of distance")
    p.add_argument("--noise-shared", type=float, default=0.0,
                   help="oracle: fraction of the noise variance shared by all voters of a keypoint (correlated)")
    p.add_argument("--outliers", type=float, default=0.0, help="oracle: fraction of random votes")
    p.add_argument("--noise-model", type=Path,
                   help="oracle: the noise fitted to a network by `keygnet error-model` (replaces the noise flags)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pose-train", help="train the per-point vote regressor (SISO or MIMO) of one voting scheme",
                       description="Train a small point network that predicts, for every point of a segment (camera "
                                   "frame, segmentation given), the votes of one scheme for every keypoint. "
                                   "Checkpoints every epoch in OUT/<net>/checkpoint.pt; final model OUT/regressor.pt.")
    _add_common(p)
    p.add_argument("--keypoints", type=Path, required=True, help="keypoint file (keygnet JSON, mm, model frame)")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--mode", choices=("siso", "mimo"), default="mimo", help="one network per object, or one for all")
    p.add_argument("--head", choices=("shared", "per_object"), default="shared", help="MIMO output head")
    p.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                   help="architecture and budget (keygnet.pose.regressor.PRESETS): tiny = seconds (CI), small = "
                        "minutes on a CPU (default), paper = GPU-sized; the options below override it")
    p.add_argument("--epochs", type=int, help="passes over the training segments (default: the preset's)")
    p.add_argument("--max-steps", type=int, help="stop each network after this many steps (default: the preset's)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--points", type=int, help="points per segment per step")
    p.add_argument("--lr", type=float)
    p.add_argument("--precision", choices=("float32", "bfloat16"),
                   help="bfloat16: autocast matmuls (about 2x faster on CPUs with AMX / AVX512-BF16)")
    p.add_argument("--threads", type=int, default=0, help="torch threads while training (0: torch's default)")
    p.add_argument("--scale-mm", type=float, help="input/vote scale (default: largest model half-extent)")
    p.add_argument("--val-fraction", type=float, default=0.1, help="held-out segments for validation")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoints in --out")
    p.set_defaults(func=run_train)

    q = sub.add_parser("pose-estimate", help="vote keypoints and estimate poses; write a BOP results CSV",
                       description="Votes from a trained regressor (--regressor) or from the GT oracle (--oracle, "
                                   "with noise growing with the voter-keypoint distance and outliers), then voting "
                                   "(radial: shell accumulator + trilateration; offset: MeanShift; vector: RANSAC) "
                                   "and Kabsch (3D) or PnP (2D); radial poses refined on all radii with "
                                   "--radial-lsq, any pose by point-to-plane ICP with --icp. Writes OUT (BOP CSV) and "
                                   "OUT.json (keypoint errors).")
    _add_common(q)
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--regressor", type=Path, help="trained regressor (RUN/regressor.pt)")
    src.add_argument("--oracle", action="store_true", help="GT votes + noise instead of a network")
    q.add_argument("--keypoints", type=Path, help="keypoint file (required with --oracle; default: the regressor's)")
    q.add_argument("--out", type=Path, required=True, help="results CSV")
    add_oracle_noise_flags(q)
    q.add_argument("--resolution-mm", type=float, default=5.0, help="radial: accumulator voxel (RCVPose: 5 mm)")
    q.add_argument("--bandwidth-mm", type=float, default=80.0, help="offset: MeanShift bandwidth (PVN3D 80, FFB6D 40)")
    q.add_argument("--hypotheses", type=int, default=128, help="vector: RANSAC hypotheses per round")
    q.add_argument("--inlier-cos", type=float, default=0.99, help="vector: inlier test cos > this")
    q.add_argument("--pnp", choices=("epnp", "ransac"), default="epnp", help="vector: PnP solver")
    q.add_argument("--radial-lsq", action="store_true",
                   help="radial: refine the Kabsch pose of the voted keypoints by a robust least squares on all radii "
                        "(default: keep it; the refinement is worse when the vote errors are correlated)")
    q.add_argument("--icp", action="store_true",
                   help="refine every pose by point-to-plane ICP of the eval model (2000 seeded surface samples) "
                        "onto the segment")
    q.add_argument("--device", default="cpu", help="regressor device")
    q.set_defaults(func=run_estimate)


def _dataset(args: argparse.Namespace, seg):
    from ..bop.dataset import BopDataset
    from ..segments import dataset_root_of

    root = dataset_root_of(seg, args.dataset, args.segments)
    return BopDataset(root)


def _scheme(args: argparse.Namespace, vote_type: str | None) -> str:
    from ..errors import ConfigError
    from ..pose.schemes import SCHEMES

    scheme = args.scheme or vote_type
    if scheme not in SCHEMES:
        raise ConfigError(f"pass --scheme (one of {', '.join(SCHEMES)}); the keypoint file says {vote_type!r}")
    return scheme


def _keypoints(args: argparse.Namespace, ds, scheme: str):
    from ..keypoints.io import load_keypoints
    from ..pose.vote_targets import model_centres, scheme_keypoints

    kpset = load_keypoints(args.keypoints, known_obj_ids=ds.obj_ids)
    add = None if args.centre == "auto" else args.centre == "yes"
    return kpset, scheme_keypoints(kpset.keypoints, model_centres(ds.models_info), scheme, add)


class OracleNoise(NamedTuple):
    """The oracle's noise from the flags: its config, and the file and scheme of the --noise-model it came from."""

    config: Any  # keygnet.pose.oracle.OracleConfig
    path: Any = None  # the --noise-model file, or None
    measured_on: str | None = None  # the scheme whose votes the noise model was fitted to

    def check_scheme(self, scheme: str) -> None:
        """A noise model measured on one scheme's network used for another's oracle would change the experiment."""
        from ..errors import ConfigError

        if self.measured_on is not None and self.measured_on != scheme:
            raise ConfigError(f"--noise-model {self.path} was measured on {self.measured_on!r} votes, not {scheme!r}")


def oracle_config_of(args: argparse.Namespace) -> OracleNoise:
    """The oracle noise of the flags, or of --noise-model (which may not be mixed with the noise flags); read once,
    checked against the scheme later (`OracleNoise.check_scheme`)."""
    from ..errors import ConfigError
    from ..pose.error_model import NoiseModel
    from ..pose.oracle import OracleConfig

    path = getattr(args, "noise_model", None)
    if path is None:
        return OracleNoise(OracleConfig(args.noise_mm, args.noise_per_100mm, args.outliers, args.seed,
                                        args.noise_shared))
    flags = [f for f, v in (("--noise-mm", args.noise_mm), ("--noise-per-100mm", args.noise_per_100mm),
                            ("--noise-shared", args.noise_shared), ("--outliers", args.outliers)) if v]
    if flags:
        raise ConfigError(f"--noise-model {path} replaces the noise flags; drop {', '.join(flags)}")
    if not getattr(args, "oracle", False):
        raise ConfigError("--noise-model sets the oracle's noise: it needs --oracle")
    model = NoiseModel.load(path)
    return OracleNoise(model.oracle_config(args.seed), path, model.scheme)


def run_train(args: argparse.Namespace) -> int:
    from ..keypoints.io import load_keypoints
    from ..fileio import check_writable
    from ..pose.regressor import PRESETS, dataset_scale, regressor_preset, train_regressor
    from ..pose.schemes import get_scheme
    from ..segments import SegmentSet
    from ..validation import check_number

    check_writable(args.out, directory=True)
    check_number("", "--val-fraction", args.val_fraction, 0, 1, hi_open=True)
    check_number("", "--threads", args.threads, 0, integer=True)
    seg = SegmentSet.load(args.segments)
    ds = _dataset(args, seg)
    scheme = _scheme(args, load_keypoints(args.keypoints).vote_type if args.scheme is None else args.scheme)
    _, kps = _keypoints(args, ds, scheme)
    train, val = seg.split(args.val_fraction, args.seed) if args.val_fraction > 0 else (seg, None)
    k = len(next(iter(kps.values())))
    over = {name: v for name, v in (("epochs", args.epochs), ("batch_size", args.batch_size),
                                    ("train_points", args.points), ("lr", args.lr), ("precision", args.precision))
            if v is not None}
    if args.max_steps is not None:
        over["max_steps"] = args.max_steps
    elif args.epochs is not None and "max_steps" in PRESETS[args.preset]:
        over["max_steps"] = None  # --epochs alone: run them all
    config = regressor_preset(args.preset, scheme=scheme, mode=args.mode, head=args.head, num_keypoints=k,
                              scale_mm=args.scale_mm if args.scale_mm is not None
                              else dataset_scale(ds.models_info, seg.object_ids),
                              seed=args.seed, device=args.device, num_threads=args.threads, **over)
    res = train_regressor(train, kps, config, out_dir=args.out, val=val, resume=args.resume,
                          progress=not args.no_progress, obj_ids=seg.object_ids)
    for name, hist in res.history.items():
        if hist:
            last = hist[-1]
            val_txt = f", val vote error {last['val_err']:.2f} {get_scheme(scheme).error_unit}" \
                if "val_err" in last else ""
            print(f"{name}: {last['epoch']} epochs, {last['step']} steps, {last['elapsed_s']:.0f} s, "
                  f"train loss {last['train_loss']:.4f}{val_txt}")
    print(f"wrote {args.out / 'regressor.pt'}")
    return 0


def run_estimate(args: argparse.Namespace) -> int:
    import numpy as np

    from ..errors import ConfigError
    from ..fileio import check_writable, write_json
    from ..pose.fitting import PnPConfig
    from ..pose.oracle import OracleVotes
    from ..pose.pipeline import PipelineConfig, estimate_poses, icp_model_points, tiebreak_model_points
    from ..pose.refine import RefineConfig
    from ..pose.regressor import VoteRegressor
    from ..pose.schemes import get_scheme
    from ..pose.vote_accumulation import OffsetConfig, RadialConfig, VectorConfig, VotingConfig
    from ..segments import SegmentSet

    check_writable(args.out)
    check_writable(args.out.with_suffix(".json"))
    voting = VotingConfig(RadialConfig(resolution_mm=args.resolution_mm, seed=args.seed),  # flags first, then data
                          OffsetConfig(bandwidth_mm=args.bandwidth_mm, seed=args.seed),
                          VectorConfig(hypotheses=args.hypotheses, inlier_cos=args.inlier_cos, seed=args.seed))
    noise = oracle_config_of(args)
    seg = SegmentSet.load(args.segments)
    ds = _dataset(args, seg)
    if args.regressor is not None:
        source = VoteRegressor.load(args.regressor, device=args.device)
        scheme = source.scheme
        if args.scheme and args.scheme != scheme:
            raise ConfigError(f"the regressor predicts {scheme!r} votes, not {args.scheme!r}")
        kps = source.keypoints
        if args.keypoints is not None:
            _, kps = _keypoints(args, ds, scheme)
    else:
        if args.keypoints is None:
            raise ConfigError("--oracle needs --keypoints")
        from ..keypoints.io import load_keypoints

        scheme = _scheme(args, load_keypoints(args.keypoints).vote_type if args.scheme is None else args.scheme)
        noise.check_scheme(scheme)
        _, kps = _keypoints(args, ds, scheme)
        source = OracleVotes(scheme, noise.config)
    missing = sorted(set(seg.object_ids) - set(kps))
    if missing:
        raise ConfigError(f"no keypoints for objects {missing} of the segments")
    config = PipelineConfig(scheme=scheme, voting=voting, pnp=PnPConfig(method=args.pnp, seed=args.seed),
                            refine=RefineConfig(radial_lsq=bool(args.radial_lsq), icp=bool(args.icp)))
    model_points = tiebreak_model_points(ds, seg.object_ids, seed=args.seed) \
        if get_scheme(scheme).uses_model_points else None
    icp_models = icp_model_points(ds, seg.object_ids, seed=args.seed) if args.icp else None
    res = estimate_poses(seg, kps, source, config, model_points=model_points, progress=not args.no_progress,
                         icp_models=icp_models)
    res.write_bop_csv(args.out)
    per_obj = {str(o): float(np.nanmean(res.kp_err_mm[res.obj_ids == o])) for o in seg.object_ids}
    summary = res.summary()
    refined = {k: int(v.sum()) for k, v in res.refined.items()}
    write_json(args.out.with_suffix(".json"), {"scheme": scheme, "summary": summary, "kp_err_mm_per_object": per_obj,
                                               "source": "regressor" if args.regressor else "oracle",
                                               "refined_segments": refined})
    print(f"{scheme}: {int(summary['segments'])} segments, {summary['ok']:.1%} with a pose, mean keypoint error "
          f"{summary['kp_err_mm']:.2f} mm, {summary['vote_s'] * 1000:.0f} ms voting per segment")
    print(f"wrote {args.out} (score it with `keygnet eval-poses {args.out} --dataset {ds.root} --split ...`)")
    return 0
