"""Does sensor noise in the training scenes help? The bench's estimator trained on clean vs sensor-model scenes,
tested on the same sensor-model test scenes.

The benchmark trains its vote networks on exact rendered depth and tests them on scenes through the depth-sensor
model with distractors (docs/bench.md). This script runs the bench's own estimator (the `small` preset's regressor
and refiner, one network per training seed, the scheme's heuristic keypoints, MIMO) twice, from the data of a
finished `keygnet bench --preset small` (or `verdict`) folder:

- clean: the folder's training scenes (exact depth), as the bench trains;
- sensor: the same scene settings rendered through the default sensor model with 2 distractors per image, as the
  test scenes are (`DataConfig(train_sensor=True, train_distractors=2)`);

and scores both on the folder's test split, with the paired difference sensor − clean over the test instances and
training seeds (keygnet.bench.stats.contrasts).

    python experiments/train_noise.py --bench bench_small --scheme offset --seeds 0 1 --workers 2

Writes OUT/train_noise.md and .json; each condition's bench folder is OUT/<condition>/ (resumed).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from experiments.common import DEFAULT_OUT  # noqa: E402

CONDITIONS = ("clean", "sensor")


def _seed_folder(bench: Path, dest: Path, scheme_set: str, clean: bool) -> None:
    """Copy what the condition shares with the bench folder: the test split (and, clean, the training split) and
    the heuristic keypoint set; nothing already there is overwritten."""
    dest.mkdir(parents=True, exist_ok=True)
    names = ["dataset_test", "segments_test.npz"] + (["dataset", "segments_train_pbr.npz"] if clean else [])
    for name in names:
        src, dst = bench / name, dest / name
        if dst.exists() or not src.exists():
            continue
        (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    (dest / "keypoints").mkdir(exist_ok=True)
    kp = bench / "keypoints" / f"{scheme_set}.json"
    if kp.is_file() and not (dest / "keypoints" / kp.name).exists():
        shutil.copy(kp, dest / "keypoints" / kp.name)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True, help="a `keygnet bench --preset small` (or verdict) folder")
    ap.add_argument("--scheme", default="offset", choices=("radial", "offset", "vector"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="training seeds (default 0 1)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT / "train_noise")
    args = ap.parse_args()

    from keygnet.bench import get_preset, run_bench
    from keygnet.bench.keypoints import set_name
    from keygnet.bench.stats import contrasts, pool_all
    from keygnet.fileio import read_json

    base = get_preset("small", schemes=(args.scheme,), train_seeds=tuple(args.seeds))
    heur = set_name(args.scheme, "heuristic")
    records = []
    seconds = {}
    for cond in CONDITIONS:
        sensor = cond == "sensor"
        data = replace(base.data, train_sensor=sensor, train_distractors=2 if sensor else 0)
        preset = base.with_overrides(name=f"train-{cond}", data=data, net_sets=("heuristic",),
                                     oracle_sets=("heuristic",), confirm=(), modes=("mimo",), real_lmo=False,
                                     icp=False)
        out = args.out / cond
        _seed_folder(args.bench, out, f"{args.scheme}_{heur}", clean=not sensor)
        t0 = time.perf_counter()
        run_bench(out, preset, workers=args.workers)
        seconds[cond] = time.perf_counter() - t0
        for path in sorted((out / "units").glob("synth__*__mimo__*.json")):
            rec = read_json(path)
            if path.name.endswith("__icp.json"):
                continue
            for r in rec["rows"]:  # the condition becomes the set's name, so the contrast pairs the conditions
                r["keypoints"] = r["kind"] = f"{heur}@{cond}"
            records.append(rec)
    pooled = {r["keypoints"]: r for r in pool_all(records) if r["obj_id"] == "all" and r["mode"] == "mimo"}
    con = [c for c in contrasts(records, [(f"{heur}@clean", f"{heur}@sensor")]) if c["obj_id"] in ("all",
                                                                                                  "all_nosym")]
    result = {"scheme": args.scheme, "seeds": args.seeds, "seconds": seconds,
              "rows": [{"condition": c, "add_s": pooled[f"{heur}@{c}"]["add_s"],
                        "add_s_ci95": pooled[f"{heur}@{c}"].get("add_s_ci95"),
                        "add_s_stage1": pooled[f"{heur}@{c}"].get("add_s_stage1"),
                        "test_vote_err": pooled[f"{heur}@{c}"].get("test_vote_err"),
                        "kp_err_mm": pooled[f"{heur}@{c}"].get("kp_err_mm")} for c in CONDITIONS],
             "contrasts": con}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "train_noise.json").write_text(json.dumps(result, indent=2, default=float))
    pct = lambda v: "–" if v is None else f"{100 * v:.1f}"  # noqa: E731
    mm = lambda v: "–" if v is None else f"{v:.1f}"  # noqa: E731
    lines = [f"# Training scenes: clean vs sensor model ({args.scheme}, {heur}, MIMO)", "",
             f"Command: `python experiments/train_noise.py --bench {args.bench} --scheme {args.scheme} --seeds "
             f"{' '.join(map(str, args.seeds))}`", "",
             "Test: the bench's sensor-model test scenes (2 distractors per image); pooled ADD(S) over the test "
             f"targets and training seeds {args.seeds}, 95 % bootstrap intervals.", "",
             "| training scenes | ADD(S) % | first network % | test vote error mm | keypoint error mm |",
             "|---|---:|---:|---:|---:|"]
    for r in result["rows"]:
        ci = r["add_s_ci95"] or [None, None]
        lines.append(f"| {r['condition']} | {pct(r['add_s'])} [{pct(ci[0])}, {pct(ci[1])}] | "
                     f"{pct(r['add_s_stage1'])} | {mm(r['test_vote_err'])} | {mm(r['kp_err_mm'])} |")
    for c in con:
        lines.append("")
        lines.append(f"sensor − clean ({c['obj_id']}): {100 * c['diff']:+.1f} [{100 * c['ci95'][0]:+.1f}, "
                     f"{100 * c['ci95'][1]:+.1f}] points ({c['n_instances']} instances, seeds {c['seeds']})")
    (args.out / "train_noise.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
