"""Synthetic BOP generation speed: images/s with 6 objects per 640x480 image, 1 worker vs 2 workers.

Rows: the steady-state rate of one process (models loaded, ray-casting scenes built), and the end-to-end rate
of `generate_dataset` (models written, workers started, every file written) with 1 and with 2 workers. Ratios
are against the 1-worker end-to-end run of the same invocation (the machine is shared: compare within a run);
CPU seconds per image (this process plus its finished workers) show the cost where other jobs share the cores.

    python benchmarks/bench_synth.py [--quick] [--out bench_synth.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from keygnet.bop.synth import Generator, SynthConfig, generate_dataset


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the worker processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few images only (seconds)")
    ap.add_argument("--images", type=int, default=None, help="images per scene (2 scenes); default 20, quick 3")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    per_scene = args.images or (3 if args.quick else 20)
    cfg = SynthConfig(scenes=2, images=per_scene, seed=0, objects=("all",), splits=("train_pbr",),
                      min_objects=6, max_objects=6)
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    rows = []
    try:
        n = cfg.scenes * cfg.images
        for workers in (1, 2):
            out = tmp / f"w{workers}"
            c0, t0 = _cpu(), time.perf_counter()
            generate_dataset(out, cfg, workers=workers, progress=False)
            dt, cpu = time.perf_counter() - t0, _cpu() - c0
            rows.append({"mode": f"end-to-end, {workers} worker{'s' if workers > 1 else ''}", "images": n,
                         "seconds": dt, "cpu_seconds": cpu, "images_per_s": n / dt})
        gen = Generator(tmp / "w1", cfg)
        gen.write_image("train_pbr", 0, 0)  # warm: scenes built
        m = min(n, 10 if args.quick else 30)
        c0, t0 = _cpu(), time.perf_counter()
        for i in range(m):
            gen.write_image("train_pbr", i // cfg.images, i % cfg.images)
        dt, cpu = time.perf_counter() - t0, _cpu() - c0
        rows.insert(0, {"mode": "steady state, 1 process", "images": m, "seconds": dt, "cpu_seconds": cpu,
                        "images_per_s": m / dt})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = next(r for r in rows if r["mode"].startswith("end-to-end, 1"))["images_per_s"]
    for r in rows:
        r["ratio_vs_1_worker_end_to_end"] = r["images_per_s"] / base
    print(f"synthetic BOP generation, 6 objects per 640x480 image, {os.cpu_count()} CPUs")
    print(f"{'mode':34s} {'images':>6s} {'seconds':>8s} {'cpu s/im':>9s} {'images/s':>9s} {'ratio':>6s}")
    for r in rows:
        print(f"{r['mode']:34s} {r['images']:6d} {r['seconds']:8.2f} {r['cpu_seconds'] / r['images']:9.3f} "
              f"{r['images_per_s']:9.2f} {r['ratio_vs_1_worker_end_to_end']:6.2f}")
    result = {"benchmark": "synth", "objects_per_image": 6, "width": cfg.width, "height": cfg.height,
              "cpus": os.cpu_count(), "quick": args.quick, "rows": rows}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
