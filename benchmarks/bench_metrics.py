"""Pose-error speed: keygnet.metrics (batched) against a per-pose loop as the BOP toolkit computes it, same run.

Rows (errors per second, wall clock, best of --repeats alternating runs; CPU ms per error too, machines are shared):
- MSSD with 315 symmetries (a continuous symmetry, as `max_sym_disc_step` 0.01 gives), MSPD with 315 and with the
  eggbox's own 2 symmetries, ADD-S (ADI), ADD: the real LM-O eggbox evaluation model (7862 vertices);
- MSSD and MSPD with 315 symmetries and MSPD with its own symmetries on the glue's evaluation model (the speed-up
  depends on the model: the loop's cost grows with the vertices, ours less);
- VSD (10 taus) on the real 640x480 LM-O frame with its measured depth, ray-cast renders.
The loop is bop_toolkit_lib.pose_error's algorithm written out (per pose, per symmetry, numpy; ADI builds a KD-tree
on the estimate-posed points; VSD renders both poses at full image size and works on full images). Each row also
checks that both give the same numbers (max relative difference).

    python benchmarks/bench_metrics.py [--quick] [--out bench_metrics.json] [--lmo-root keygnet/data/lmo-sample]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from keygnet.bop.dataset import BopDataset
from keygnet.bop.render import Renderer
from keygnet.data import LMO_SAMPLE
from keygnet.metrics import ModelPoints, add, adi, mspd, mssd, symmetry_transformations, vsd
from keygnet.metrics.errors import VSD_TAUS



# ------------------------------------------------------------------ the per-pose loop (BOP's pose_error, written out)

def _tr(pts, R, t):
    return (R.dot(pts.T) + t.reshape(3, 1)).T


def _proj(pts, K, R, t):
    P = K.dot(np.hstack((R, t.reshape(3, 1))))
    h = P.dot(np.hstack((pts, np.ones((len(pts), 1)))).T)
    h /= h[2, :]
    return h[:2, :].T


def loop_mssd(Re, te, Rg, tg, pts, syms):
    out = []
    for i in range(len(Re)):
        pe = _tr(pts, Re[i], te[i])
        out.append(min(np.linalg.norm(pe - _tr(pts, Rg[i].dot(s["R"]), Rg[i].dot(s["t"]) + tg[i]), axis=1).max()
                       for s in syms))
    return np.array(out)


def loop_mspd(Re, te, Rg, tg, K, pts, syms):
    out = []
    for i in range(len(Re)):
        pe = _proj(pts, K, Re[i], te[i])
        out.append(min(np.linalg.norm(pe - _proj(pts, K, Rg[i].dot(s["R"]), Rg[i].dot(s["t"]) + tg[i]),
                                      axis=1).max() for s in syms))
    return np.array(out)


def loop_adi(Re, te, Rg, tg, pts):
    return np.array([cKDTree(_tr(pts, Re[i], te[i])).query(_tr(pts, Rg[i], tg[i]), k=1)[0].mean()
                     for i in range(len(Re))])


def loop_add(Re, te, Rg, tg, pts):
    return np.array([np.linalg.norm(_tr(pts, Re[i], te[i]) - _tr(pts, Rg[i], tg[i]), axis=1).mean()
                     for i in range(len(Re))])


def loop_vsd(Re, te, Rg, tg, depth, K, renderer, obj_id, diameter, delta=15.0, taus=VSD_TAUS):
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    pre_x, pre_y = (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]

    def dist(d):
        return np.sqrt((pre_x * d) ** 2 + (pre_y * d) ** 2 + d.astype(np.float64) ** 2)

    def visib(d_test, d_model):
        diff = d_model.astype(np.float32) - d_test.astype(np.float32)
        return np.logical_and(np.logical_or(diff <= delta, d_test == 0), d_model > 0)

    out = []
    for i in range(len(Re)):
        d_est = renderer.render(obj_id, Re[i], te[i], K, w, h).depth
        d_gt = renderer.render(obj_id, Rg[i], tg[i], K, w, h).depth
        dt, dg, de = dist(depth), dist(d_gt), dist(d_est)
        vg = visib(dt, dg)
        ve = np.logical_or(visib(dt, de), np.logical_and(vg, de > 0))
        inter, union = np.logical_and(vg, ve), np.logical_or(vg, ve)
        n_union = union.sum()
        dists = np.abs(dg[inter] - de[inter]) / diameter
        out.append([1.0] * len(taus) if n_union == 0 else
                   [(np.sum(dists >= tau) + n_union - inter.sum()) / float(n_union) for tau in taus])
    return np.array(out)


# ------------------------------------------------------------------ harness

def _poses(rng, R0, t0, n):
    """n (estimate, GT) pairs around a real GT: rotation |N(0, 15)| deg, translation N(0, (5, 5, 20)) mm.

    The GT rotation is orthonormalised first (LM-O's is off by up to 3e-6), so that the estimates are proper
    rotations as a pose estimator returns them.
    """
    u, _, vt = np.linalg.svd(R0)
    Rg = np.repeat((u @ vt)[None], n, 0)
    ang = np.radians(np.abs(rng.normal(0, 15, n)))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    Re = Rotation.from_rotvec(axis * ang[:, None]).as_matrix() @ Rg
    tg = np.repeat(t0.reshape(1, 3), n, 0)
    te = tg + rng.normal(0, [5, 5, 20], (n, 3))
    return Re, te, Rg, tg


def _timed(fn, *args):
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few poses (seconds)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--lmo-root", default=str(LMO_SAMPLE))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs per row, best kept (quick: 1)")
    args = ap.parse_args()
    ds = BopDataset(args.lmo_root)
    rec = ds.split("test").scene(2).image(3)
    K = rec.K
    depth = rec.depth()
    renderer = Renderer.from_dataset(ds, eval=True)
    rng = np.random.default_rng(args.seed)
    n_loop = {"slow": 3 if args.quick else 12, "fast": 10 if args.quick else 60, "vsd": 3 if args.quick else 20}
    n_ours = {"slow": 30 if args.quick else 400, "fast": 30 if args.quick else 200, "vsd": 6 if args.quick else 40}

    def model(obj_id: int):
        """(GT of obj_id in the frame, its eval vertices, ModelPoints built once, the 315-step continuous symmetry
        about z, its own symmetries, its diameter)."""
        gt = [g for g in rec.gts if g.obj_id == obj_id][0]
        pts = ds.model(obj_id, eval=True).vertices
        info = ds.models_info[obj_id]
        cont = symmetry_transformations({"diameter": info.diameter,
                                         "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
        mp = ModelPoints(pts)
        _ = mp.nn_index, mp.query_points, mp.delaunay, mp.walk_queries, mp.hull_features, mp.hull_subset(32), \
            mp.hull_subset(64)  # built once per model, as in an evaluation
        return gt, pts, mp, cont, symmetry_transformations(info), float(info.diameter)

    egg, glue = model(10), model(11)  # the eggbox (7862 eval vertices) and the glue, both symmetric in LM-O
    obj_id = 10
    gt, pts, mp, cont, own, diameter = egg
    renderer.caster(obj_id)._get_scene()
    _, gpts, gmp, gcont, gown, _ = glue
    cases = [
        ("MSSD, 315 symmetries", "slow", egg[0], lambda a: loop_mssd(*a, pts, cont), lambda a: mssd(*a, mp, cont)),
        ("MSPD, 315 symmetries", "slow", egg[0], lambda a: loop_mspd(*a, K, pts, cont),
         lambda a: mspd(*a, K, mp, cont)),
        ("MSPD, eggbox (2 symmetries)", "fast", egg[0], lambda a: loop_mspd(*a, K, pts, own),
         lambda a: mspd(*a, K, mp, own)),
        ("MSSD, glue, 315 symmetries", "slow", glue[0], lambda a: loop_mssd(*a, gpts, gcont),
         lambda a: mssd(*a, gmp, gcont)),
        ("MSPD, glue, 315 symmetries", "slow", glue[0], lambda a: loop_mspd(*a, K, gpts, gcont),
         lambda a: mspd(*a, K, gmp, gcont)),
        (f"MSPD, glue ({len(gown)} symmetries)", "fast", glue[0], lambda a: loop_mspd(*a, K, gpts, gown),
         lambda a: mspd(*a, K, gmp, gown)),
        ("ADD-S (ADI)", "fast", egg[0], lambda a: loop_adi(*a, pts), lambda a: adi(*a, mp)),
        ("ADD", "fast", egg[0], lambda a: loop_add(*a, pts), lambda a: add(*a, mp)),
        ("VSD 640x480, 10 taus", "vsd", egg[0], lambda a: loop_vsd(*a, depth, K, renderer, obj_id, diameter),
         lambda a: vsd(*a, depth, K, renderer, obj_id, diameter)),
    ]
    rows = []
    reps = 1 if args.quick else args.repeats
    for name, size, case_gt, loop_fn, ours_fn in cases:
        poses = _poses(rng, case_gt.R, case_gt.t, max(n_loop[size], n_ours[size]))
        sub = tuple(p[:n_loop[size]] for p in poses)
        t_loop = c_loop = t_ours = c_ours = np.inf
        for _ in range(reps):  # alternate, keep the best of each: the machine is shared
            ref, t, c = _timed(loop_fn, sub)
            t_loop, c_loop = min(t_loop, t), min(c_loop, c)
            ours, t, c = _timed(ours_fn, poses)
            t_ours, c_ours = min(t_ours, t), min(c_ours, c)
        head = np.asarray(ours)[:n_loop[size]]
        diff = float(np.max(np.abs(head - ref) / np.maximum(np.abs(ref), 1e-12)))
        r_loop, r_ours = n_loop[size] / t_loop, n_ours[size] / t_ours
        rows.append({"error": name, "loop_poses": n_loop[size], "loop_per_s": r_loop,
                     "loop_cpu_ms_per_error": 1e3 * c_loop / n_loop[size], "ours_poses": n_ours[size],
                     "ours_per_s": r_ours, "ours_cpu_ms_per_error": 1e3 * c_ours / n_ours[size],
                     "speedup": r_ours / r_loop, "max_rel_diff": diff})
    print(f"{'error':30s} {'loop /s':>10s} {'keygnet /s':>11s} {'speedup':>8s} {'loop CPU ms':>12s} "
          f"{'ours CPU ms':>12s} {'max rel diff':>13s}")
    for r in rows:
        print(f"{r['error']:30s} {r['loop_per_s']:10.1f} {r['ours_per_s']:11.1f} {r['speedup']:7.1f}x "
              f"{r['loop_cpu_ms_per_error']:12.2f} {r['ours_cpu_ms_per_error']:12.3f} {r['max_rel_diff']:13.2e}")
    meta = {"repeats": reps, "model": f"lmo obj {obj_id} models_eval ({len(pts)} vertices); glue rows: obj 11 "
                                      f"({len(gpts)} vertices)", "image": "lmo test 2/3, 640x480",
            "quick": args.quick, "seed": args.seed, "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "load_avg": os.getloadavg() if hasattr(os, "getloadavg") else None}
    if args.out:
        Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
