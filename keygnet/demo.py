"""`keygnet demo`: the whole chain on a small synthetic dataset, in minutes, with a table and pictures.

Stages (each is the library call a user would make; results land in OUT/):
1. synthetic BOP scenes of the real LM-O models (or procedural shapes where the LM-O sample is absent);
2. visible masks derived with BOP's rule for the test split, as for a real dataset that ships none;
3. visible-surface segments of both splits, and the summary table.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .bop.dataset import BopDataset
from .fileio import atomic_path
from .segments import SegmentConfig, SegmentSet, extract_segments, summarize, write_summary_markdown


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo (kept small so it runs in minutes on 2 cores)."""

    seed: int = 0
    scenes: int = 2  # per split
    images: int = 6  # per scene
    num_points: int = 512
    workers: int = 2


def _log(msg: str) -> None:
    print(msg, flush=True)


def _timed(label: str, fn: Callable[[], Any]) -> Any:
    t0 = time.perf_counter()
    out = fn()
    _log(f"  {label} ({time.perf_counter() - t0:.1f} s)")
    return out


def make_data(out: Path, cfg: DemoConfig) -> tuple[Path, str]:
    """Generate the demo's synthetic dataset (train_pbr and test); returns its root and which objects it holds."""
    from .bop.synth import SynthConfig, default_lmo_root, generate_dataset

    objects = ("lmo",) if default_lmo_root() is not None else ("shapes",)
    sc = SynthConfig(scenes=cfg.scenes, images=cfg.images, seed=cfg.seed, objects=objects,
                     splits=("train_pbr", "test"), min_objects=4, max_objects=6)
    return generate_dataset(out / "data", sc, workers=cfg.workers, progress=False), objects[0]


def masks_picture(ds: BopDataset, split: str, out: Path) -> Path:
    """The first image of a split with its visible masks overlaid, written as PNG."""
    import cv2

    from .overlay import overlay_masks

    scene = ds.split(split).scene(ds.split(split).scene_ids[0])
    rec = scene.image(scene.im_ids[0])
    img = overlay_masks(rec.rgb(), [rec.mask_visib(i) for i in range(len(rec.gts))])
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return out


def segment_picture(ds: BopDataset, seg: SegmentSet, out: Path, index: int | None = None) -> Path:
    """One segment (object frame, its own colours) over its model's points, as a 3D scatter PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if index is None:
        index = int(np.argmax(seg.n_visible))
    oid = int(seg.obj_ids[index])
    model_pts, _ = ds.model(oid).sample_surface(3000, seed=0)
    p, c = seg.points[index], seg.colors[index]
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(111, projection="3d")
    ax.scatter(*model_pts.T, s=0.4, c="0.75", alpha=0.4, depthshade=False)
    ax.scatter(*p.T, s=3, c=c, depthshade=False)
    lo, hi = model_pts.min(0), model_pts.max(0)
    ctr, r = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    ax.set_xlim(ctr[0] - r, ctr[0] + r)
    ax.set_ylim(ctr[1] - r, ctr[1] + r)
    ax.set_zlim(ctr[2] - r, ctr[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"segment of object {oid}: {seg.num_points} points, object frame\n"
                 f"(scene {seg.scene_ids[index]}, image {seg.im_ids[index]}, visible fraction "
                 f"{seg.visib_fract[index]:.2f})", fontsize=9)
    fig.tight_layout()
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out


def run_demo(out: str | Path, cfg: DemoConfig = DemoConfig()) -> dict[str, Any]:
    """Run the demo chain into `out`; returns a summary dict (also written as out/summary.json)."""
    from .bop.masks import derive_masks
    from .fileio import write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    _log(f"keygnet demo -> {out}/")
    _log("1. synthetic BOP scenes")
    root, objects = _timed("generated train_pbr and test splits", lambda: make_data(out, cfg))
    ds = BopDataset(root)
    _log(f"  objects: {ds.obj_ids} ({'real LM-O models' if objects == 'lmo' else 'procedural shapes'})")

    _log("2. visible masks (BOP rule, delta 15 mm), re-derived for the test split")
    report = _timed("derived", lambda: derive_masks(root, "test", force=True, progress=False))
    _log(f"  {report.images} images, {report.instances} instances, {report.masks_written} mask files written")

    _log("3. visible-surface segments")
    seg_cfg = SegmentConfig(num_points=cfg.num_points, seed=cfg.seed)
    segs = {}
    for split in ("train_pbr", "test"):
        segs[split] = _timed(f"{split}", lambda s=split: extract_segments(
            root, s, seg_cfg, out=out / f"segments_{s}.npz", workers=cfg.workers, progress=False))
    rows = summarize(SegmentSet.concatenate(list(segs.values())))
    write_summary_markdown(rows, out / "segments.md")
    _log("")
    _log((out / "segments.md").read_text())
    pics = [masks_picture(ds, "test", out / "masks.png"), segment_picture(ds, segs["test"], out / "segment.png")]
    summary = {"dataset": str(root), "objects": ds.obj_ids, "segments": {k: len(v) for k, v in segs.items()},
               "table": rows, "pictures": [str(p) for p in pics], "seconds": time.perf_counter() - t_start}
    write_json(out / "summary.json", summary)
    _log(f"pictures: {', '.join(str(p) for p in pics)}")
    _log(f"done in {summary['seconds']:.0f} s")
    return summary
