"""`keygnet bank` and `keygnet select`: a bank of candidate keypoints, and the subset chosen by validation pose error.

    keygnet bank DATASET --out BANK.json [--extra fps8=FPS.json ...]
    keygnet pose-train --segments TRAIN.npz --keypoints BANK.json --scheme offset --out BANKRUN
    keygnet select --segments VAL.npz --bank BANKRUN/regressor.pt --keypoints BANK.json --num-keypoints 8 --out KP.json
    keygnet select --segments VAL.npz --oracle --keypoints BANK.json --scheme radial --noise-mm 2 --out KP.json
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, NamedTuple, Sequence

from .pose import add_oracle_noise_flags, oracle_config_of


def register(sub: argparse._SubParsersAction) -> None:
    from ..pose.selection import OBJECTIVES

    p = sub.add_parser("bank", help="a bank of candidate keypoints per object (surface, shells, box corners)",
                       description="Candidate keypoints for every object of a BOP dataset, written as one keypoint "
                                   "file whose params name each candidate's family: FPS points on the model surface, "
                                   "points on spheres of given radii (object diameters) about the box centre, the box "
                                   "corners at given scales, and named extra sets appended. Train a vote network on "
                                   "it (`pose-train --keypoints BANK.json`), then `keygnet select`.")
    p.add_argument("dataset", type=Path, help="BOP dataset root")
    p.add_argument("--out", type=Path, required=True, help="output keypoint file (.json)")
    p.add_argument("--fps", type=int, default=16, help="FPS points on the model surface (default 16)")
    p.add_argument("--shells", type=float, nargs="*", default=[0.25, 0.5, 1.0, 1.5],
                   help="shell radii in object diameters about the box centre (default 0.25 0.5 1 1.5)")
    p.add_argument("--per-shell", type=int, default=8, help="points per shell (default 8)")
    p.add_argument("--box-scales", type=float, nargs="*", default=[1.0, 2.0],
                   help="box corners scaled about the centre by these factors (default 1 2)")
    p.add_argument("--extra", nargs="*", default=[], metavar="NAME=KP.json",
                   help="keypoint files appended to the bank, each as its own family")
    p.add_argument("--objects", type=int, nargs="*", help="only these object ids")
    p.add_argument("--samples", type=int, default=20_000, help="surface samples for FPS (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_bank)

    q = sub.add_parser("select", help="choose keypoints from a bank by validation pose error",
                       description="Vote every keypoint of the bank on validation segments (a network trained on the "
                                   "bank, or the GT oracle with noise), then per object search the N-subset of the "
                                   "candidates whose pose (Kabsch / PnP on the voted subset, plus the centre where "
                                   "the scheme votes for it) minimises the objective: beam search from the best "
                                   "triple, then swaps. Writes the chosen keypoints as a keypoint file for `export`, "
                                   "`pose-train` and the benchmark.")
    _add_bank_source(q)
    q.add_argument("--num-keypoints", type=int, required=True, help="keypoints per object (centre not counted)")
    q.add_argument("--objective", choices=OBJECTIVES, default="add_s",
                   help="add_s: ADD(S) recall at 0.1 d (default); add_s_auc: area under its curve to 0.5 d; kp_err: "
                        "mean voted-keypoint error (no pose)")
    q.add_argument("--beam", type=int, default=4, help="beam width (1: greedy; default 4)")
    q.add_argument("--swap-passes", type=int, default=2, help="passes of single swaps after the search (default 2)")
    q.add_argument("--init-pool", type=int, default=12,
                   help="starting triples are drawn from the candidates with the smallest keypoint errors (default 12)")
    q.add_argument("--holdout", type=float, default=0.0,
                   help="share of each object's segments kept out of the search, on which the search's subset must "
                        "beat every --baseline or the best baseline is kept (0: none, default; e.g. 0.3)")
    q.add_argument("--baseline", nargs="*", default=[], metavar="FAMILY",
                   help="bank families of --num-keypoints candidates (e.g. a set appended with `keygnet bank --extra "
                        "NAME=KP.json`) offered as swap starts and, with --holdout, kept when the search does not "
                        "beat them on the held-out segments")
    q.add_argument("--model-points", type=int, default=1000, help="eval-model vertices for ADD(S) (default 1000)")
    q.add_argument("--out", type=Path, required=True, help="output keypoint file (.json)")
    q.add_argument("--no-progress", action="store_true", help="no progress bars")
    q.set_defaults(func=run_select)

    e = sub.add_parser("error-model", help="measure a bank network's vote error and fit the oracle's noise to it",
                       description="Predict the votes of every bank keypoint on validation segments and read their "
                                   "errors as keypoint displacements (the oracle's terms): the noise sigma as a + b x "
                                   "voter-keypoint distance, the part shared by a segment's voters, the outlier rate; "
                                   "tables by distance, distance from the visible surface, visible fraction and bank "
                                   "family; whether the paper's W1 criterion explains the error beyond distance. "
                                   "Writes OUT/noise_model.json (for --noise-model), error_model.md / .json / .png.")
    _add_bank_source(e)
    e.add_argument("--bins", type=int, default=12, help="distance bins of the sigma fit (default 12)")
    e.add_argument("--outlier-z", type=float, default=4.5, help="a residual beyond this many sigma is an outlier")
    e.add_argument("--out", type=Path, required=True, help="output folder")
    e.set_defaults(func=run_error_model)


def _add_bank_source(p: argparse.ArgumentParser) -> None:
    """The flags `_bank_inputs` reads: the validation segments, the bank, and its votes' source (a network trained
    on the bank, or the oracle with its noise flags)."""
    from ..pose.schemes import scheme_names

    p.add_argument("--segments", type=Path, required=True,
                   help="validation segments (.npz; not the ones the bank's network trained on)")
    p.add_argument("--dataset", type=Path, help="BOP dataset root (default: the one the cache was made from)")
    p.add_argument("--keypoints", type=Path, required=True, help="the bank (keypoint file from `keygnet bank`)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bank", type=Path, help="a vote network trained on the bank (RUN/regressor.pt)")
    src.add_argument("--oracle", action="store_true", help="GT votes + noise instead of a network")
    p.add_argument("--scheme", choices=scheme_names(), help="voting scheme (default: the network's; required with "
                                                            "--oracle)")
    add_oracle_noise_flags(p)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (the network's votes)")
    p.add_argument("--seed", type=int, default=0)


class _BankInputs(NamedTuple):
    seg: Any  # SegmentSet
    ds: Any  # BopDataset
    bank: Any  # KeypointBank
    objs: list[int]
    source: Any  # VoteRegressor or OracleVotes
    scheme: str
    keypoints: dict[int, Any]  # {obj_id: (K, 3) mm}: the bank's M candidates, then the fixed columns (the centre)
    label: str


def _bank_inputs(args: argparse.Namespace) -> _BankInputs:
    """The segments, dataset and bank of --segments / --keypoints, and the vote source: the network of --bank (it
    must have been trained on this bank) or the oracle (--oracle, --scheme, its noise flags or --noise-model)."""
    import numpy as np

    from ..bop.dataset import BopDataset
    from ..errors import ConfigError
    from ..keypoints.bank import bank_from_keypoint_set, untrained_object
    from ..keypoints.io import load_keypoints
    from ..pose.oracle import OracleVotes
    from ..pose.regressor import VoteRegressor
    from ..pose.vote_targets import model_centres, scheme_keypoints
    from ..segments import SegmentSet, dataset_root_of

    noise = oracle_config_of(args)
    seg = SegmentSet.load(args.segments)
    ds = BopDataset(dataset_root_of(seg, args.dataset, args.segments))
    bank = bank_from_keypoint_set(load_keypoints(args.keypoints, known_obj_ids=ds.obj_ids))
    objs = sorted(int(o) for o in seg.object_ids)
    missing = sorted(set(objs) - set(bank.keypoints))
    if missing:
        raise ConfigError(f"{args.keypoints}: the bank has no candidates for objects {missing} of the segments")
    if args.bank is not None:
        source = VoteRegressor.load(args.bank, device=args.device)
        scheme = source.scheme
        if args.scheme and args.scheme != scheme:
            raise ConfigError(f"--bank: the network predicts {scheme!r} votes, not {args.scheme!r}")
        kps = {int(o): np.asarray(v, np.float64) for o, v in source.keypoints.items()}
        o = untrained_object(kps, bank.keypoints, objs)
        if o is not None:
            raise ConfigError(f"--bank {args.bank}: the network was not trained on the bank {args.keypoints} "
                              f"(object {o}'s keypoints differ)")
        label = str(args.bank)
    else:
        if args.scheme is None:
            raise ConfigError("--oracle needs --scheme")
        scheme = args.scheme
        noise.check_scheme(scheme)
        source = OracleVotes(scheme, noise.config)
        kps = scheme_keypoints({o: bank.keypoints[o] for o in objs}, model_centres(ds.models_info), scheme)
        label = "oracle"
    return _BankInputs(seg, ds, bank, objs, source, scheme, {o: kps[o] for o in objs}, label)


def run_bank(args: argparse.Namespace) -> int:
    from ..bop.dataset import BopDataset
    from ..errors import ConfigError
    from ..fileio import check_writable
    from ..keypoints.bank import BankConfig, bank_keypoint_set, build_bank
    from ..keypoints.io import load_keypoints, save_keypoints
    from ..validation import check_path_component

    check_writable(args.out)
    cfg = BankConfig(fps=args.fps, shells=tuple(args.shells), per_shell=args.per_shell,
                     box_scales=tuple(args.box_scales), samples=args.samples, seed=args.seed)
    ds = BopDataset(args.dataset)
    objs = sorted(args.objects) if args.objects else list(ds.obj_ids)
    unknown = sorted(set(objs) - set(ds.obj_ids))
    if unknown:
        raise ConfigError(f"--objects: {unknown} are not objects of {args.dataset}")
    extra = {}
    for item in args.extra:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--extra {item!r}: expected NAME=KP.json")
        check_path_component(name, "--extra NAME")
        if name in extra:
            raise ConfigError(f"--extra: the name {name!r} is given twice")
        extra[name] = load_keypoints(Path(path), known_obj_ids=ds.obj_ids).keypoints
    bank = build_bank(ds, objs, cfg, extra)
    save_keypoints(args.out, bank_keypoint_set(bank, cfg, str(ds.root), list(extra)))
    print(f"{len(objs)} objects x {len(bank.families)} candidates: "
          + ", ".join(f"{k} {v}" for k, v in bank.family_counts().items()))
    print(f"wrote {args.out}")
    return 0


def run_select(args: argparse.Namespace) -> int:
    import numpy as np

    from ..fileio import check_writable
    from ..keypoints.io import KeypointSet, save_keypoints
    from ..pose.pipeline import PipelineConfig, tiebreak_model_points
    from ..pose.schemes import get_scheme
    from ..pose.selection import SelectConfig, select_subsets, selection_params, vote_bank
    from ..validation import check_number

    check_writable(args.out)
    check_number("", "--model-points", args.model_points, 3, integer=True)
    check_number("", "--holdout", args.holdout, 0.0, 1.0, hi_open=True)
    cfg = SelectConfig(num_keypoints=args.num_keypoints, objective=args.objective, beam=args.beam,
                       swap_passes=args.swap_passes, init_pool=args.init_pool, holdout=args.holdout, seed=args.seed)
    inp = _bank_inputs(args)
    seg, ds, bank, objs, source, scheme, kps = inp[:7]
    M = len(bank.families)
    K = len(kps[objs[0]])
    baselines = _baselines(bank, args.baseline, cfg.num_keypoints, args.keypoints)
    voted = vote_bank(seg, {o: kps[o] for o in objs}, source, PipelineConfig(scheme=scheme),
                      model_points=tiebreak_model_points(ds, objs, seed=args.seed)
                      if get_scheme(scheme).uses_model_points else None,
                      fixed=tuple(range(M, K)), progress=not args.no_progress)
    pts = tiebreak_model_points(ds, objs, args.model_points, args.seed)
    info = ds.models_info
    chosen = select_subsets(voted, pts, {o: float(info[o].diameter) for o in objs},
                            {o: bool(info[o].is_symmetric) for o in objs}, cfg, progress=not args.no_progress,
                            baselines=baselines)
    sch = get_scheme(scheme)
    out = KeypointSet({o: bank.keypoints[o][chosen[o].indices] for o in objs}, "select", sch.vote_type, args.seed,
                      str(ds.root),
                      {"bank": str(args.keypoints), "source": inp.label, "scheme": scheme, "fixed_columns": K - M,
                       "segments": str(args.segments), **selection_params(bank.families, chosen, cfg)})
    save_keypoints(args.out, out)
    label = {"add_s": "ADD(S) recall", "add_s_auc": "ADD(S) AUC", "kp_err": "keypoint error"}[cfg.objective]
    print(f"| object | segments | {label} | start | kept | chosen families |")
    print("|---|---:|---:|---:|---|---|")
    for o in objs:
        v, s0 = chosen[o].value, chosen[o].start_value
        show = (lambda x: f"{x:.2f}") if cfg.objective == "kp_err" else (lambda x: f"{-x:.3f}")
        fams: dict[str, int] = {}
        for i in chosen[o].indices:
            fams[bank.families[i]] = fams.get(bank.families[i], 0) + 1
        print(f"| {o} | {int(np.sum(seg.obj_ids == o))} | {show(v)} | {show(s0)} | {chosen[o].kept} | "
              + ", ".join(f"{k} {n}" for k, n in fams.items()) + " |")
    print(f"wrote {args.out}")
    return 0


def _baselines(bank: Any, names: Sequence[str], n: int, bank_path: Path) -> dict[str, list[int]]:
    """{name: candidate indices} of the --baseline families of `bank` (a KeypointBank); each must be a family of
    exactly n candidates."""
    from ..errors import ConfigError

    counts = bank.family_counts()
    fits = sorted(f for f, c in counts.items() if c == n)
    out: dict[str, list[int]] = {}
    for name in names:
        if name in out:
            raise ConfigError(f"--baseline: {name!r} is given twice")
        if counts.get(name, 0) != n:
            what = "is not a family of" if name not in counts else f"has {counts[name]} candidates in"
            raise ConfigError(f"--baseline {name!r} {what} the bank {bank_path}; families of --num-keypoints {n}: "
                              + (", ".join(fits) or "none"))
        out[name] = bank.indices(name).tolist()
    return out


def run_error_model(args: argparse.Namespace) -> int:
    import shlex
    import sys

    from ..fileio import check_writable
    from ..pose.error_model import cross_view_w1, fit_noise_model, w1_beyond_distance
    from ..pose.error_report import write_error_report
    from ..pose.schemes import get_scheme
    from ..pose.vote_targets import gt_keypoints_camera, segment_points_camera
    from ..validation import check_number

    check_writable(args.out, directory=True)
    check_number("", "--bins", args.bins, 2, 1000, integer=True)
    check_number("", "--outlier-z", args.outlier_z, 1.0, 100.0)
    inp = _bank_inputs(args)
    seg, bank, source, scheme, kps, label = inp.seg, inp.bank, inp.source, inp.scheme, inp.keypoints, inp.label
    pred = source.predict(seg, kps)
    pc, kc = segment_points_camera(seg), gt_keypoints_camera(seg, kps)
    gt = get_scheme(scheme).gt_votes(pc, kc, seg.K)
    model, samples = fit_noise_model(scheme, pred, gt, pc, kc, seg.K, seg.obj_ids, seg.visib_fract, args.bins,
                                     args.outlier_z, source=label)
    w1 = cross_view_w1(pc, kc, seg.obj_ids, seed=args.seed)
    test = w1_beyond_distance(samples, w1)
    paths = write_error_report(args.out, model, samples, bank.families, test,
                               "keygnet " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    print(f"{scheme}: sigma = {model.noise_mm:.2f} + {model.noise_per_100mm:.2f} x d / 100 mm, shared "
          f"{model.shared:.3f}, outliers {model.outlier_fraction:.4f} ({model.samples} residuals)")
    r2d, r2w = test.get("r2_distance"), test.get("r2_distance_w1")
    if r2d is not None:
        print(f"W1 beyond distance: R^2 {r2d:.3f} -> {r2w:.3f} over {test['n']} keypoints")
    for p in paths.values():
        print(f"wrote {p}")
    return 0
