"""Segment extraction speed: images/s for 640x480 RGB-D with 6 instances per image.

Rows, all in the same run on the same synthetic dataset (the machine is shared: compare within a run):
- baseline: a straightforward single-process extractor (every visible point goes through the neighbour test,
  then resampling; RGB always decoded), written here beside the library for comparison;
- keygnet, 1 worker and 2 workers (`keygnet.segments.extract_segments`).
CPU seconds per image (this process plus finished workers) show the cost where other jobs share the cores.

    python benchmarks/bench_segments.py [--quick] [--out bench_segments.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from keygnet.bop.dataset import BopDataset
from keygnet.bop.synth import SynthConfig, generate_dataset
from keygnet.geometry import backproject, inverse_transform_points
from keygnet.segments import SegmentConfig, extract_segments, instance_rng, remove_outliers, resample_indices


def _cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def straightforward(root: Path, split: str, cfg: SegmentConfig) -> int:
    """The obvious single-process extractor; returns the number of segments."""
    ds = BopDataset(root)
    n = 0
    for rec in ds.split(split).images():
        depth, rgb = rec.depth(), rec.rgb()
        for gi, gt in enumerate(rec.gts):
            vs, us = np.nonzero(rec.mask_visib(gi) & (depth > 0))
            if len(vs) < cfg.min_visible:
                continue
            info = ds.models_info[gt.obj_id]
            po = inverse_transform_points(backproject(depth[vs, us], rec.K, us, vs), gt.R, gt.t)
            keep = remove_outliers(po, info.min_xyz, info.max_xyz, cfg.bbox_margin_mm, cfg.radius_mm, cfg.min_neighbors)
            if keep.sum() < cfg.min_visible:
                continue
            sel = resample_indices(int(keep.sum()), cfg.num_points, instance_rng(cfg.seed, rec.scene_id, rec.im_id, gi))
            _ = po[keep][sel], rgb[vs[keep], us[keep]][sel] / 255.0
            n += 1
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few images (seconds)")
    ap.add_argument("--dataset", type=Path, help="use this BOP dataset instead of generating one")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_segments_"))
    try:
        root = args.dataset
        if root is None:
            per_scene = 4 if args.quick else 30
            root = generate_dataset(tmp / "synth", SynthConfig(scenes=2, images=per_scene, seed=0, objects=("lmo",),
                                                               splits=(args.split,), min_objects=6, max_objects=6),
                                    workers=2, progress=False)
        n_images = BopDataset(root).split(args.split).num_images()
        cfg = SegmentConfig()
        rows = []
        c0, t0 = _cpu(), time.perf_counter()
        n_seg = straightforward(root, args.split, cfg)
        rows.append({"mode": "baseline: straightforward, 1 process", "seconds": time.perf_counter() - t0,
                     "cpu_seconds": _cpu() - c0, "segments": n_seg})
        for workers in (1, 2):
            c0, t0 = _cpu(), time.perf_counter()
            seg = extract_segments(root, args.split, cfg, workers=workers, progress=False)
            rows.append({"mode": f"keygnet, {workers} worker{'s' if workers > 1 else ''}",
                         "seconds": time.perf_counter() - t0, "cpu_seconds": _cpu() - c0, "segments": len(seg)})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]["seconds"]
    print(f"segment extraction, {n_images} images of 640x480 with ~6 instances (load average {os.getloadavg()[0]:.1f})")
    print(f"{'mode':40s} {'images/s':>9s} {'CPU s/img':>10s} {'x baseline':>11s} {'segments':>9s}")
    for r in rows:
        r["images"] = n_images
        r["images_per_s"] = n_images / r["seconds"]
        r["cpu_s_per_image"] = r["cpu_seconds"] / n_images
        r["speedup_vs_baseline"] = base / r["seconds"]
        print(f"{r['mode']:40s} {r['images_per_s']:9.1f} {r['cpu_s_per_image']:10.3f} {r['speedup_vs_baseline']:11.2f} "
              f"{r['segments']:9d}")
    if args.out:
        Path(args.out).write_text(json.dumps({"benchmark": "segments", "rows": rows,
                                              "load_average": os.getloadavg()[0]}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
