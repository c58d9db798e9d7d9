"""A tiny BOP-like dataset (coloured boxes/prisms) and fake visible-half segments, for the KeyGNet tests.

Not a pytest module: imported by tests/test_train_*.py, tests/test_optimize.py (tests/ is on sys.path).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from keygnet.bop.models import ObjectModel, compute_model_info
from keygnet.bop.writer import write_bop_json, write_ply
from keygnet.geometry import random_rotations
from keygnet.segments import SegmentSet

SHAPES = {1: (60.0, 40.0, 30.0), 2: (30.0, 30.0, 90.0), 3: (50.0, 70.0, 20.0)}


def make_dataset(root: Path, obj_ids=(1, 2)) -> Path:
    """models/obj_*.ply (boxes with colour gradients, subdivided) + models_info.json under root."""
    info = {}
    for oid in obj_ids:
        mesh = trimesh.creation.box(extents=SHAPES[oid])
        mesh = mesh.subdivide().subdivide()
        v = np.asarray(mesh.vertices) + np.array([3.0 * oid, -2.0, 1.0])  # origin near, not at, the box centre
        f = np.asarray(mesh.faces)
        lo, hi = v.min(0), v.max(0)
        colors = (v - lo) / (hi - lo)
        write_ply(root / "models" / f"obj_{oid:06d}.ply", v, f, colors=colors)
        info[oid] = compute_model_info(ObjectModel(oid, v, f, None, None)).to_json()
    write_bop_json(root / "models" / "models_info.json", info)
    return root


def make_segments(root: Path, per_object: int = 12, points: int = 64, seed: int = 0, obj_ids=(1, 2)) -> SegmentSet:
    """Segments: the half of a dense surface sample facing a random direction, resampled to `points`."""
    from keygnet.bop.dataset import BopDataset

    ds = BopDataset(root)
    rng = np.random.default_rng(seed)
    pts, cols, ids, Rs = [], [], [], []
    for oid in obj_ids:
        model = ds.model(oid)
        dense, dcol = model.sample_surface(4000, seed=oid)
        centre = ds.models_info[oid].bbox_center
        for _ in range(per_object):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            vis = np.flatnonzero((dense - centre) @ d > 0)
            sel = rng.choice(vis, size=points, replace=len(vis) < points)
            pts.append(dense[sel])
            cols.append(dcol[sel])
            ids.append(oid)
    n = len(ids)
    R = random_rotations(n, np.random.default_rng(seed + 1))
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    return SegmentSet(points=np.asarray(pts, np.float32), colors=np.asarray(cols, np.float32),
                      obj_ids=np.asarray(ids, np.int32), scene_ids=np.zeros(n, np.int32),
                      im_ids=np.arange(n, dtype=np.int32), gt_ids=np.zeros(n, np.int32),
                      R_m2c=np.asarray(R, np.float64), t_m2c=np.tile([0.0, 0.0, 800.0], (n, 1)),
                      K=np.repeat(K[None], n, 0), n_visible=np.full(n, points, np.int32),
                      visib_fract=np.ones(n, np.float32), meta={"dataset": str(Path(root).resolve())})

