"""The keypoint bank on the benchmark's data: one network votes for every candidate; its error model; the subsets
`keygnet select` would choose; and how they score on the test scenes against the compared sets, with no retraining.

Reads a finished (or at least prepared) `keygnet bench --preset small` folder: its data (training segments with the
bench's validation split, the sensor-model test scenes) and its keypoint sets (DIR/keypoints/). Then, for one scheme:

1. the bank: keygnet.keypoints.bank's families (FPS 16, shells at 0.25 / 0.5 / 1 / 1.5 diameters x 8, box
   corners x1 and x2) plus the bench's sets (the heuristic, KeyGNet, KeyGNet bound 0.6, direct optimisation);
2. one MIMO vote network on all of it, the bench's `small` regressor (first network only, no refiner);
3. the error model on the validation segments (keygnet.pose.error_model: the fitted oracle noise, tables by
   distance, surface distance, visibility and family, the W1-beyond-distance test);
4. per object the N-subset chosen on the validation segments (keygnet.pose.selection; objective add_s, and
   add_s_auc and kp_err for comparison);
5. on the test segments, every set's pooled ADD(S) (< 0.1 d, ADI for the symmetric objects; over segments, not BOP
   targets) from the same network's votes, with a 95 % bootstrap interval and the paired difference to the
   heuristic; and the same for the oracle with the fitted noise: does the calibrated oracle rank the sets as the
   network does?

    python experiments/bank_study.py --bench bench_small --scheme offset --out experiments_out/bank_study

Writes OUT/<scheme>/bank_study.md and .json, the error model in OUT/<scheme>/error_model/.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from experiments.common import DEFAULT_OUT  # noqa: E402


def _outcomes(bv, cols, pts, info, objs) -> np.ndarray:
    """Per test segment (in order): ADD(S) < 0.1 d of the pose fitted to the voted keypoints of `cols` {obj: cols}
    (+ the fixed columns)."""
    from keygnet.pose.selection import subset_errors

    e = subset_errors(bv, {o: cols[o] for o in objs}, pts, {o: float(info[o].diameter) for o in objs},
                      {o: bool(info[o].is_symmetric) for o in objs})
    return np.nan_to_num(e, nan=np.inf) < 0.1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True, help="a `keygnet bench --preset small` folder")
    ap.add_argument("--preset", default="small", help="the bench folder's preset (default small)")
    ap.add_argument("--scheme", default="offset", choices=("radial", "offset", "vector"))
    ap.add_argument("--num-keypoints", type=int, default=None, help="default: the scheme's anchor's count")
    ap.add_argument("--epochs", type=int, default=None, help="regressor epochs (default: the bench small preset's)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT / "bank_study")
    args = ap.parse_args()

    from keygnet import jit
    from keygnet.bench.data import prepare_data
    from keygnet.bench.keypoints import set_name
    from keygnet.bench.presets import PRESETS
    from keygnet.bench.stats import bootstrap_ci, paired_ci
    from keygnet.bop.dataset import BopDataset
    from keygnet.keypoints.bank import BankConfig, bank_keypoint_set, build_bank
    from keygnet.keypoints.io import load_keypoints, save_keypoints
    from keygnet.pose.error_model import cross_view_w1, fit_noise_model, w1_beyond_distance
    from keygnet.pose.error_report import write_error_report
    from keygnet.pose.oracle import OracleVotes
    from keygnet.pose.pipeline import PipelineConfig, tiebreak_model_points
    from keygnet.pose.regressor import RegressorConfig, VoteRegressor, dataset_scale, train_regressor
    from keygnet.pose.schemes import get_scheme
    from keygnet.pose.selection import SelectConfig, select_subsets, vote_bank
    from keygnet.pose.vote_targets import gt_keypoints_camera, model_centres, scheme_keypoints, segment_points_camera

    jit.set_threads(args.threads)
    preset = PRESETS[args.preset]
    out = args.out / args.scheme
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = prepare_data(args.bench, preset.data, progress=True)
    ds = BopDataset(data.root)
    tds = ds if data.test_root is None else BopDataset(data.test_dataset_root)
    objs = sorted(int(o) for o in data.train.object_ids)
    trn, val = data.train.split(preset.val_fraction, preset.data.seed)
    sch = get_scheme(args.scheme)
    n = args.num_keypoints or sch.num_keypoints
    sets = {}  # the bench's sets, as families "set:<name>" (apart from the bank's own "fps" family)
    for kind in preset.net_sets:
        path = args.bench / "keypoints" / f"{args.scheme}_{set_name(args.scheme, kind)}.json"
        sets[f"set:{set_name(args.scheme, kind)}"] = dict(load_keypoints(path).keypoints)
    cfg = BankConfig(seed=args.seed)
    bank = build_bank(ds, objs, cfg, sets)
    save_keypoints(out / "bank.json", bank_keypoint_set(bank, cfg, str(ds.root), list(sets)))
    M = len(bank.families)
    kps = scheme_keypoints(bank.keypoints, model_centres(ds.models_info), args.scheme)
    K = len(kps[objs[0]])
    fixed = np.arange(M, K)
    reg_over = dict(preset.regressor)
    if args.epochs:
        reg_over["epochs"] = args.epochs
    rcfg = RegressorConfig(**{**reg_over, "scheme": args.scheme, "mode": "mimo", "num_keypoints": K,
                              "scale_mm": dataset_scale(ds.models_info, objs), "seed": args.seed})
    net_dir = out / "net"
    if (net_dir / "regressor.pt").is_file():
        reg = VoteRegressor.load(net_dir / "regressor.pt")
        train_s = json.loads((net_dir / "train_s.json").read_text())["train_s"]
    else:
        t1 = time.perf_counter()
        reg = train_regressor(trn, kps, rcfg, out_dir=net_dir, val=val, resume=True, obj_ids=objs).regressor
        train_s = time.perf_counter() - t1
        (net_dir / "train_s.json").write_text(json.dumps({"train_s": train_s}))
    print(f"bank network: {K} keypoints per object, {train_s:.0f} s of training")

    # the error model on the validation segments
    pred = reg.predict(val)
    pc, kc = segment_points_camera(val), gt_keypoints_camera(val, kps)
    gt = sch.gt_votes(pc, kc, val.K)
    model, samples = fit_noise_model(args.scheme, pred, gt, pc, kc, val.K, val.obj_ids, val.visib_fract,
                                     source=str(net_dir / "regressor.pt"))
    w1 = cross_view_w1(pc, kc, val.obj_ids, seed=args.seed)
    w1t = w1_beyond_distance(samples, w1)
    write_error_report(out / "error_model", model, samples, bank.families, w1t,
                       f"python experiments/bank_study.py --bench {args.bench} --scheme {args.scheme}")
    del pred, gt

    # the bank voted on validation and test segments (first network), the subsets chosen on validation
    pcfg = PipelineConfig(scheme=args.scheme)
    mp = tiebreak_model_points(ds, objs, seed=args.seed) if sch.uses_model_points else None
    bv_val = vote_bank(val, kps, reg, pcfg, mp, fixed=tuple(fixed), progress=True)
    info = ds.models_info
    pts = tiebreak_model_points(ds, objs, 1000, args.seed)
    dia = {o: float(info[o].diameter) for o in objs}
    sym = {o: bool(info[o].is_symmetric) for o in objs}
    chosen = {}
    for obj in ("add_s", "add_s_auc", "kp_err"):
        t1 = time.perf_counter()
        sel = select_subsets(bv_val, pts, dia, sym, SelectConfig(num_keypoints=n, objective=obj, seed=args.seed),
                             obj_ids=sorted(int(o) for o in val.object_ids), progress=True)
        chosen[f"selected ({obj})"] = ({o: sel[o].indices for o in objs}, time.perf_counter() - t1)
    cols = {name: {o: bank.indices(name) for o in objs} for name in sets}
    cols.update({k: v[0] for k, v in chosen.items()})
    test = data.test
    tmp = tiebreak_model_points(tds, objs, seed=args.seed) if sch.uses_model_points else None
    bv_test = vote_bank(test, kps, reg, pcfg, tmp, fixed=tuple(fixed), progress=True)
    tpts = tiebreak_model_points(tds, objs, 1000, args.seed)
    tinfo = tds.models_info
    net_ok = {name: _outcomes(bv_test, c, tpts, tinfo, objs) for name, c in cols.items()}
    # the oracle with the fitted noise, on the same test segments and sets
    oracle = OracleVotes(args.scheme, model.oracle_config(args.seed))
    bv_or = vote_bank(test, kps, oracle, pcfg, tmp, fixed=tuple(fixed), progress=True)
    or_ok = {name: _outcomes(bv_or, c, tpts, tinfo, objs) for name, c in cols.items()}
    heur = f"set:{set_name(args.scheme, 'heuristic')}"
    rows = []
    for name in cols:
        ci = bootstrap_ci(net_ok[name])
        d = paired_ci(net_ok[heur], net_ok[name])
        oc = bootstrap_ci(or_ok[name])
        fams: dict[str, int] = {}
        for o in objs:
            for i in cols[name][o]:
                fams[bank.families[i]] = fams.get(bank.families[i], 0) + 1
        rows.append({"set": name, "add_s": ci.mean, "ci95": [ci.low, ci.high], "diff": d.mean,
                     "diff_ci95": [d.low, d.high], "oracle_add_s": oc.mean, "oracle_ci95": [oc.low, oc.high],
                     "families": fams})
    from scipy.stats import spearmanr

    rank = spearmanr([r["add_s"] for r in rows], [r["oracle_add_s"] for r in rows])
    result = {"scheme": args.scheme, "num_keypoints": n, "bank_size": M, "train_s": train_s,
              "val_segments": len(val), "test_segments": len(test), "noise_model": model.to_json(),
              "w1_test": w1t, "rows": rows, "oracle_rank_spearman": float(rank.statistic),
              "select_s": {k: v[1] for k, v in chosen.items()}, "total_s": time.perf_counter() - t0}
    (out / "bank_study.json").write_text(json.dumps(result, indent=2, default=float))
    pct = lambda v: f"{100 * v:.1f}"  # noqa: E731
    lines = [f"# Keypoint bank, {args.scheme}, MIMO, first network (no refiner)", "",
             f"Command: `python experiments/bank_study.py --bench {args.bench} --scheme {args.scheme}`", "",
             f"Bank: {M} candidates per object; one network ({train_s:.0f} s); {len(val)} validation segments "
             f"(error model, selection), {len(test)} test segments (sensor model, distractors). ADD(S) over test "
             "segments, 95 % bootstrap intervals; diff: paired, set − heuristic.", "",
             f"| set | ADD(S) % | set − {heur} | oracle (fitted noise) ADD(S) % | chosen families |",
             "|---|---:|---:|---:|---|"]
    for r in rows:
        fam = ", ".join(f"{k} {v}" for k, v in sorted(r["families"].items(), key=lambda kv: -kv[1]))
        lines.append(f"| {r['set']} | {pct(r['add_s'])} [{pct(r['ci95'][0])}, {pct(r['ci95'][1])}] | "
                     f"{100 * r['diff']:+.1f} [{100 * r['diff_ci95'][0]:+.1f}, {100 * r['diff_ci95'][1]:+.1f}] | "
                     f"{pct(r['oracle_add_s'])} | {fam} |")
    lines += ["", f"Fitted noise: sigma = {model.noise_mm:.2f} + {model.noise_per_100mm:.2f} d/100 mm, shared "
              f"{model.shared:.3f}, outliers {model.outlier_fraction:.4f}. Rank agreement network vs calibrated "
              f"oracle over these sets: Spearman {rank.statistic:.2f}.",
              f"W1 beyond distance: R² {w1t.get('r2_distance')} -> {w1t.get('r2_distance_w1')} "
              f"(Spearman of W1 with the residual {w1t.get('w1_residual_spearman')}, n {w1t.get('n')}).", ""]
    (out / "bank_study.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
