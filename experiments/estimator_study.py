"""What makes the vote regressor competent: train variants on the `bench small` data, score each on its test scenes.

For every variant (a set of RegressorConfig overrides over the benchmark's `small` regressor) this trains the
networks of one scheme and mode on the bench's synthetic training segments (FPS-8 + centre for offset / vector,
RCVPose corners for radial: the heuristic set of the scheme), then on the synthetic test segments reports

- the test vote error (mm; degrees for vector), and the part of it shared by a segment's voters: per segment and
  keypoint the norm of the mean error over the voters (offset: the mean of the 3D vote error vectors; radial: the
  mean radius error; vector: the angle of the mean unit-vector error is not a distance, so none is given);
- the voted keypoint error (mm) and the pooled ADD(S) (< 0.1 d, ADI for the symmetric objects) of the poses.

The test scenes are the bench's without its sensor model and distractors (as clean as the training scenes), so the
table isolates the estimator; `--test sensor` scores on the bench's own test scenes instead (its depth-sensor model
and 2 distractors per image: where the competence gate of docs/bench.md is set), with networks trained apart
(OUT/data_sensor, run folders ending in _sensor). `--device cuda` (or auto) trains and predicts on a GPU; the
`paper*` variants are the `paper` bench preset's regressor (widths 64/128/256, global 1024, 1024 points, 100 epochs)
for a GPU, the competence gate's check there:

    python experiments/estimator_study.py --scheme offset --mode mimo --test sensor --device cuda \
        --variants paper paper_refiner

Usage (from the repository root; the data are generated once into OUT/data, each variant trains into OUT/<name>):

    python experiments/estimator_study.py --scheme offset --mode mimo --variants base steps4x
    python experiments/estimator_study.py --list
    python experiments/estimator_study.py --scheme offset --mode mimo --diagnose base refiner45

The table is printed and written to OUT/<scheme>_<mode>.md / .json (one row per variant, appended as they finish).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from experiments.common import DEFAULT_OUT  # noqa: E402
from keygnet.bench.presets import PRESETS  # noqa: E402

#: RegressorConfig overrides over the bench preset's regressor (keygnet.bench.presets PRESETS["small"].regressor)
VARIANTS: dict[str, dict] = {
    "base": {},  # the bench small regressor as it is
    "steps4x": {"epochs": 64},
    "steps16x": {"epochs": 256},
    "points512": {"epochs": 64, "train_points": 512},
    "dgcnn": {"epochs": 64, "arch": "dgcnn", "k": 16},
    "per_object": {"epochs": 64, "head": "per_object"},
    "no_residual": {"epochs": 64, "offset_residual": False},
    "camera": {"epochs": 64, "frame": "camera", "target_norm": "keypoint"},
    "wide": {"epochs": 64, "widths": (64, 128, 256), "global_width": 512, "head_widths": (256, 128)},
    "smooth_l1": {"epochs": 64, "loss": "smooth_l1"},
    # a refiner (frame "pose"): votes predicted in the axes of the `base` network's pose, 2 passes
    "refiner": {"frame": "pose", "pose_noise_deg": 20.0, "_stage1": "base", "_iterations": 2},
    "refiner45": {"frame": "pose", "pose_noise_deg": 45.0, "_stage1": "base", "_iterations": 4},
    # the same refiner, its first pass from the first pose and its 3 flips about the model axes (best surface fit)
    "refiner45flip": {"frame": "pose", "pose_noise_deg": 45.0, "_stage1": "base", "_iterations": 4,
                      "_flips": True, "_network": "refiner45"},
    "refiner4x": {"epochs": 64, "frame": "pose", "pose_noise_deg": 20.0, "_stage1": "steps4x", "_iterations": 2},
    # the paper bench preset's regressor (for a GPU) and its refiner (45 deg, 4 passes), as `keygnet bench --preset
    # paper` trains them; paper_quarter: a quarter of its epochs
    "paper": {**PRESETS["paper"].regressor},
    "paper_refiner": {**PRESETS["paper"].regressor, **PRESETS["paper"].refiner, "frame": "pose", "_stage1": "paper",
                      "_iterations": PRESETS["paper"].refiner_iterations},
    "paper_quarter": {**PRESETS["paper"].regressor, "epochs": 25},
    "smoke": {"epochs": 1, "max_steps": 3},  # a check of the script's path (its numbers mean nothing)
}


def study_data(out: Path, scheme: str, progress: bool = True, sensor: bool = False):
    """The bench small data (test scenes without its sensor model and distractors; with `sensor`, as the bench makes
    them), its dataset, objects, the scheme and the scheme's heuristic keypoints (as the bench's,
    keygnet.bench.keypoints) with the anchor's centre."""
    from keygnet.bench.data import prepare_data
    from keygnet.bop.dataset import BopDataset
    from keygnet.keypoints.heuristics import heuristic_set
    from keygnet.pose.schemes import get_scheme
    from keygnet.pose.vote_targets import model_centres, scheme_keypoints

    preset = PRESETS["small"]
    if not sensor:
        preset = replace(preset, data=replace(preset.data, test_sensor=False, test_distractors=0))
    data = prepare_data(out / ("data_sensor" if sensor else "data"), preset.data, progress=progress,
                        workers=min(8, os.cpu_count() or 1))
    ds = BopDataset(data.root)
    obj_ids = sorted(int(o) for o in data.train.object_ids)
    sch = get_scheme(scheme)
    heur = heuristic_set("rcvpose" if sch.heuristic == "bbox" else sch.heuristic, ds, sch.num_keypoints, obj_ids,
                         seed=preset.data.seed)
    kps = scheme_keypoints(dict(heur.keypoints), model_centres(ds.models_info), scheme)
    return preset, data, ds, obj_ids, sch, kps


def shared_part(scheme: str, pred: np.ndarray, gt: np.ndarray) -> float | None:
    """Mean over segments and keypoints of the norm of the voters' mean vote error (mm); None for vector votes.

    pred, gt: (S, K, N[, D]) votes of the scheme (radial radii mm, offset vectors mm)."""
    if scheme == "radial":
        return float(np.mean(np.abs((pred - gt).mean(axis=2))))
    if scheme == "offset":
        return float(np.mean(np.linalg.norm((pred - gt).mean(axis=2), axis=-1)))
    return None


def run_variant(out: Path, name: str, scheme: str, mode: str, threads: int, seed: int, device: str = "cpu",
                sensor: bool = False) -> dict:
    """Train (or resume) one variant and score it on the bench small test segments (with `sensor`, the bench's own
    sensor-model test scenes) on a device (cpu, cuda, auto)."""
    import torch

    from keygnet.bop.dataset import BopDataset
    from keygnet.metrics.bop_score import Bop19Config, evaluate_bop19
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses, tiebreak_model_points
    from keygnet.pose.regressor import (RegressorConfig, RegressorTrainResult, VoteRegressor, dataset_scale,
                                        train_regressor)
    from keygnet.pose.vote_targets import gt_keypoints_camera, segment_points_camera

    torch.set_num_threads(threads)
    preset, data, ds, obj_ids, sch, kps = study_data(out, scheme, sensor=sensor)
    k = len(next(iter(kps.values())))
    trn, val = data.train.split(preset.val_fraction, preset.data.seed)
    scale = dataset_scale(ds.models_info, obj_ids)

    def trained(variant: str):
        over = {k: v for k, v in VARIANTS[variant].items() if not k.startswith("_")}
        cfg = RegressorConfig(**{**preset.regressor, **over, "scheme": scheme, "mode": mode, "num_keypoints": k,
                                 "scale_mm": scale, "seed": seed, "device": device})
        run = out / f"{scheme}_{mode}_{variant}_s{seed}{'_sensor' if sensor else ''}"
        if (run / "regressor.pt").is_file():  # finished: read back (its history is in the file)
            reg = VoteRegressor.load(run / "regressor.pt", device=device)
            return RegressorTrainResult(reg, reg.history)
        return train_regressor(trn, kps, cfg, out_dir=run, val=val, resume=True, progress=True, obj_ids=obj_ids)

    t0 = time.perf_counter()
    res = trained(VARIANTS[name].get("_network", name))
    train_s = sum(h[-1]["elapsed_s"] for h in res.history.values() if h)
    steps = sum(int(h[-1]["step"]) for h in res.history.values() if h)
    test = data.test
    tds = BopDataset(data.test_dataset_root)
    mp = tiebreak_model_points(tds, obj_ids, preset.model_points, preset.data.seed)
    gt = sch.gt_votes(segment_points_camera(test), gt_keypoints_camera(test, kps), test.K)
    pcfg = PipelineConfig(scheme=scheme)
    if "_stage1" in VARIANTS[name]:  # a refiner: first the stage-1 network's poses, then refiner passes
        from keygnet.pose.iterative import HypothesisVotes, refine_poses

        first = estimate_poses(test, kps, trained(VARIANTS[name]["_stage1"]).regressor, pcfg, model_points=mp)
        poses = refine_poses(test, kps, res.regressor, first, pcfg, mp, iterations=VARIANTS[name]["_iterations"],
                             flips=VARIANTS[name].get("_flips", False))
        # the votes of the last pass: the refiner's in the rotations of the pass before (recomputed for the table)
        prev = first if VARIANTS[name]["_iterations"] == 1 else \
            refine_poses(test, kps, res.regressor, first, pcfg, mp, iterations=VARIANTS[name]["_iterations"] - 1,
                         flips=VARIANTS[name].get("_flips", False))
        pred = HypothesisVotes(res.regressor, np.where(prev.ok[:, None, None], prev.R, np.eye(3)[None])).predict(
            test, kps)
    else:
        pred = res.regressor.predict(test, kps)
        poses = estimate_poses(test, kps, res.regressor, pcfg, model_points=mp)
    vote_err = sch.vote_error(pred, gt)
    images = {(int(s), int(i)) for s, i in zip(test.scene_ids, test.im_ids)}
    targets = [t for t in tds.test_targets() if t.obj_id in obj_ids and (t.scene_id, t.im_id) in images]
    scores = evaluate_bop19(tds, poses.estimates(), split="test", targets=targets,
                            config=Bop19Config(errors=("mssd",)), progress=False)
    row = {"variant": name, "scheme": scheme, "mode": mode, "seed": seed, "test": "sensor" if sensor else "clean",
           "device": device, "overrides": {k: v for k, v in VARIANTS[name].items()},
           "steps": steps, "train_s": round(train_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
           "test_vote_err": vote_err, "shared": shared_part(scheme, pred, gt),
           "kp_err_mm": float(np.nanmean(poses.kp_err_mm)), "add_s": 100 * float(scores["add_s"]["recall_0.1d"]),
           "val_err": res.history[next(iter(res.history))][-1].get("val_err")}
    return row


def diagnose(out: Path, scheme: str, mode: str, stage1: str, refiner: str, seed: int) -> dict:
    """Where a refiner's error comes from: the first network's rotation errors on the test segments, and the refiner's
    vote error with the GT rotation, the GT rotation perturbed by 20 degrees, and the first network's rotation as
    hypotheses (by bins of the first network's rotation error). Both networks must be trained (their variants run)."""
    import torch

    from keygnet.pose.augment import random_rotations
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses
    from keygnet.pose.regressor import VoteRegressor
    from keygnet.pose.vote_targets import gt_keypoints_camera, gt_rotations, segment_points_camera

    torch.set_num_threads(1)
    preset, data, ds, obj_ids, sch, kps = study_data(out, scheme, progress=False)
    test = data.test
    gt = sch.gt_votes(segment_points_camera(test), gt_keypoints_camera(test, kps), test.K)
    first_net = VoteRegressor.load(out / f"{scheme}_{mode}_{stage1}_s{seed}" / "regressor.pt")
    ref = VoteRegressor.load(out / f"{scheme}_{mode}_{refiner}_s{seed}" / "regressor.pt")
    first = estimate_poses(test, kps, first_net, PipelineConfig(scheme=scheme))
    Rg = gt_rotations(test)
    cos = (np.trace(np.transpose(first.R, (0, 2, 1)) @ Rg, axis1=1, axis2=2) - 1) / 2
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    res = {"stage1": stage1, "refiner": refiner, "segments": len(test),
           "stage1_rotation_error_deg": {"median": float(np.median(ang)), "mean": float(ang.mean()),
                                         "p25": float(np.percentile(ang, 25)), "p75": float(np.percentile(ang, 75)),
                                         "over_45": float((ang > 45).mean())}, "refiner_vote_error": {}}
    hyps = {"gt": Rg, "gt x 20 deg": Rg @ random_rotations(np.random.default_rng([seed, 1]), len(test), 20.0),
            "stage 1": first.R}
    for name, H in hyps.items():
        res["refiner_vote_error"][name] = sch.vote_error_parts(ref.predict(test, kps, frames=H), gt).total
    v = ref.predict(test, kps, frames=first.R)
    err = np.linalg.norm(v - gt, axis=-1).mean(axis=(1, 2)) if v.ndim == 4 else np.abs(v - gt).mean(axis=(1, 2))
    res["by_stage1_error"] = [{"deg": [lo, hi], "segments": int(((ang >= lo) & (ang < hi)).sum()),
                               "refiner_vote_error": float(err[(ang >= lo) & (ang < hi)].mean())
                               if ((ang >= lo) & (ang < hi)).any() else None}
                              for lo, hi in ((0, 10), (10, 20), (20, 45), (45, 180))]
    tr = data.train.subset(np.arange(0, len(data.train), 8))  # under- or overfitting: every 8th training segment
    gtr = sch.gt_votes(segment_points_camera(tr), gt_keypoints_camera(tr, kps), tr.K)
    res["stage1_vote_error"] = {"test": sch.vote_error_parts(first_net.predict(test, kps), gt).total,
                                "train_every_8th": sch.vote_error_parts(first_net.predict(tr, kps), gtr).total}
    path = out / f"{scheme}_{mode}_diagnose_{refiner}.json"
    path.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return res


def write_table(out: Path, scheme: str, mode: str, rows: list[dict]) -> Path:
    """OUT/<scheme>_<mode>.md (and .json): one row per variant."""
    unit = "deg" if scheme == "vector" else "mm"
    lines = [f"| variant | steps | train s | test vote error {unit} | shared part {unit} | voted kp error mm | ADD(S) % |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        sh = "–" if r["shared"] is None else f"{r['shared']:.1f} ({100 * r['shared'] / r['test_vote_err']:.0f} %)"
        lines.append(f"| `{r['variant']}` | {r['steps']} | {r['train_s']:.0f} | {r['test_vote_err']:.1f} | {sh} | "
                     f"{r['kp_err_mm']:.1f} | {r['add_s']:.1f} |")
    md = out / f"{scheme}_{mode}.md"
    md.write_text("\n".join(lines) + "\n")
    (out / f"{scheme}_{mode}.json").write_text(json.dumps(rows, indent=1))
    return md


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT / "estimator_study")
    ap.add_argument("--scheme", default="offset", choices=("radial", "offset", "vector"))
    ap.add_argument("--mode", default="mimo", choices=("siso", "mimo"))
    ap.add_argument("--variants", nargs="+", default=["base"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto (the networks' training and prediction)")
    ap.add_argument("--test", default="clean", choices=("clean", "sensor"),
                    help="clean: the bench's test scenes without the sensor model; sensor: as the bench scores them")
    ap.add_argument("--seed", type=int, default=0, help="training seed (the data seed is the preset's)")
    ap.add_argument("--list", action="store_true", help="print the variants and exit")
    ap.add_argument("--diagnose", nargs=2, metavar=("STAGE1", "REFINER"),
                    help="after training: the first network's rotation errors and the refiner's vote error by "
                         "hypothesis (two trained variants, e.g. base refiner45)")
    a = ap.parse_args(argv)
    if a.list:
        for k, v in VARIANTS.items():
            print(f"{k:12s} {v}")
        return 0
    bad = [v for v in a.variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variants {bad}; --list shows them")
    a.out.mkdir(parents=True, exist_ok=True)
    if a.diagnose:
        diagnose(a.out, a.scheme, a.mode, a.diagnose[0], a.diagnose[1], a.seed)
        return 0
    sensor = a.test == "sensor"
    path = a.out / f"{a.scheme}_{a.mode}{'_sensor' if sensor else ''}.json"
    rows = json.loads(path.read_text()) if path.is_file() else []
    for v in a.variants:
        rows = [r for r in rows if not (r["variant"] == v and r["seed"] == a.seed)]
        rows.append(run_variant(a.out, v, a.scheme, a.mode, a.threads, a.seed, a.device, sensor))
        md = write_table(a.out, a.scheme, a.mode + ("_sensor" if sensor else ""), rows)
        print(md.read_text(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
