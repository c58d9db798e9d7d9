"""What the depth-sensor model and the distractors do to the GT objects' visible pixels (synthetic LM-O scenes).

The same images (2 scenes x 5 test images of the 8 LM-O models, 4-6 per image, seed 0) are generated under several
configurations; GT poses, camera and colours are the same in all of them, and so are the visible masks (from the
exact depth), so pixel by pixel comparisons hold:

- per sensor configuration (exact depth = the baseline; the default keygnet.bop.sensor.SensorConfig; and the
  default with only one of its missing-depth rules, or none of them): the fraction of the GT objects' visible
  pixels that keep a depth, the mean and 95th-percentile |depth error| on them against the exact depth (mm), and
  the GT instances left with >= 200 visible pixels with depth (the benchmark's segment threshold); the default
  also by depth band;
- per distractor count (0, 2, 4, exact depth): the mean visible fraction of the GT instances and those with >= 200
  visible pixels;
- seconds per image of each configuration, and the ratio to exact depth.

    python benchmarks/bench_sensor.py [--quick] [--out bench_sensor.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from keygnet.bop.sensor import SensorConfig
from keygnet.bop.synth import Generator, SynthConfig, generate_dataset

MIN_VISIBLE = 200
BANDS = ((400.0, 800.0), (800.0, 1200.0), (1200.0, 1500.0))


def _sensor_rows() -> list[tuple[str, SensorConfig | None]]:
    d = SensorConfig()
    return [("exact depth (baseline)", None), ("default SensorConfig", d),
            ("noise + quantisation only", replace(d, edge_px=0, grazing_deg=90.0, dark_threshold=0.0)),
            ("edges only (+noise, quant.)", replace(d, grazing_deg=90.0, dark_threshold=0.0)),
            ("grazing only (+noise, quant.)", replace(d, edge_px=0, dark_threshold=0.0)),
            ("dark only (+noise, quant.)", replace(d, edge_px=0, grazing_deg=90.0))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 images only (seconds)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    scenes, images = (1, 2) if args.quick else (2, 5)
    base = SynthConfig(scenes=scenes, images=images, seed=0, objects=("lmo",), splits=("test",), min_objects=4,
                       max_objects=6)
    tmp = Path(tempfile.mkdtemp(prefix="bench_sensor_"))
    try:
        root = generate_dataset(tmp / "ds", SynthConfig(**{**base.__dict__, "scenes": 1, "images": 1}), progress=False)
        ids = [(s, i) for s in range(scenes) for i in range(images)]
        samples, seconds = {}, {}
        configs = [(name, SynthConfig(**{**base.__dict__, "sensor": s})) for name, s in _sensor_rows()]
        configs += [(f"{k} distractors", SynthConfig(**{**base.__dict__, "distractors": k})) for k in (2, 4)]
        first = Generator(root, base)
        first.image("test", 0, 0)  # warm: ray-casting scenes built
        for name, cfg in configs:
            gen = first.with_config(cfg)
            t0 = time.perf_counter()
            samples[name] = [gen.image("test", s, i) for s, i in ids]
            seconds[name] = (time.perf_counter() - t0) / len(ids)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    exact = samples["exact depth (baseline)"]
    scale = base.depth_scale

    def sensor_stats(name: str, band: tuple[float, float] | None = None) -> dict:
        kept = total = inst = 0
        errs = []
        for ex, se in zip(exact, samples[name]):
            d_ex = ex.depth_raw.astype(np.float64) * scale
            d_se = se.depth_raw.astype(np.float64) * scale
            for m in ex.masks:
                vis = m.mask_visib & (d_ex > 0)
                if band is not None:
                    vis &= (d_ex >= band[0]) & (d_ex < band[1])
                has = vis & (d_se > 0)
                total += int(vis.sum())
                kept += int(has.sum())
                inst += int(has.sum() >= MIN_VISIBLE)
                errs.append(np.abs(d_se[has] - d_ex[has]))
        e = np.concatenate(errs) if errs else np.zeros(0)
        return {"config": name, "band_mm": list(band) if band else None, "visible_px": total,
                "kept_fraction": kept / total if total else float("nan"),
                "mean_abs_err_mm": float(e.mean()) if len(e) else float("nan"),
                "p95_abs_err_mm": float(np.percentile(e, 95)) if len(e) else float("nan"),
                "instances_ge_min_visible": inst, "seconds_per_image": seconds[name],
                "ratio_seconds_vs_exact": seconds[name] / seconds["exact depth (baseline)"]}

    rows = [sensor_stats(name) for name, _ in _sensor_rows()]
    bands = [sensor_stats("default SensorConfig", b) for b in BANDS]
    clutter = []
    for name in ("exact depth (baseline)", "2 distractors", "4 distractors"):
        infos = [m.info for s in samples[name] for m in s.masks]
        clutter.append({"config": "0 distractors" if name.startswith("exact") else name, "instances": len(infos),
                        "mean_visib_fract": float(np.mean([i.visib_fract for i in infos])),
                        "instances_ge_min_visible": sum(i.px_count_visib >= MIN_VISIBLE for i in infos),
                        "seconds_per_image": seconds[name],
                        "ratio_seconds_vs_exact": seconds[name] / seconds["exact depth (baseline)"]})

    n_inst = sum(len(s.masks) for s in exact)
    print(f"depth-sensor model on {len(exact)} synthetic LM-O test images ({n_inst} GT instances), {os.cpu_count()} CPUs")
    print(f"{'configuration':32s} {'kept':>7s} {'mean|err|':>9s} {'p95|err|':>9s} {'>=200px':>7s} {'s/im':>6s} {'ratio':>6s}")
    for r in rows:
        print(f"{r['config']:32s} {100 * r['kept_fraction']:6.1f}% {r['mean_abs_err_mm']:8.2f}  {r['p95_abs_err_mm']:8.2f} "
              f"{r['instances_ge_min_visible']:7d} {r['seconds_per_image']:6.2f} {r['ratio_seconds_vs_exact']:6.2f}")
    print("\ndefault SensorConfig by depth band")
    for r in bands:
        lo, hi = r["band_mm"]
        print(f"  {lo:4.0f}-{hi:4.0f} mm {r['visible_px']:8d} px  kept {100 * r['kept_fraction']:5.1f}%  "
              f"mean|err| {r['mean_abs_err_mm']:5.2f} mm  p95 {r['p95_abs_err_mm']:5.2f} mm")
    print("\ndistractors (exact depth)")
    for r in clutter:
        print(f"  {r['config']:16s} mean visib_fract {r['mean_visib_fract']:.3f}  >=200 px {r['instances_ge_min_visible']:3d}"
              f" / {r['instances']}  {r['seconds_per_image']:.2f} s/im (x{r['ratio_seconds_vs_exact']:.2f})")
    result = {"benchmark": "sensor", "images": len(exact), "instances": n_inst, "min_visible": MIN_VISIBLE,
              "cpus": os.cpu_count(), "quick": args.quick, "sensor": rows, "bands": bands, "distractors": clutter}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
