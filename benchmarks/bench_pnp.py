"""Benchmark: batched PnP (keygnet.pose.pnp_batch.solve_pnp_batch) against one OpenCV EPnP + LM call per problem.

    .venv/bin/python benchmarks/bench_pnp.py [--quick] [--rounds 3] [--out bench_out/bench_pnp.json]

The baseline is what the keypoint selection did for vector voting before (and what the pipeline does per
segment): `Scheme.fit_pose` -> `keygnet.pose.fitting.solve_pnp` (cv2.solvePnP EPnP, then cv2.solvePnPRefineLM),
one problem at a time. Problems: S segments of N keypoints (Gaussian model points, 50 mm; random rotations; 0.5 to
1.2 m away; LM-O's intrinsics), pixels with Gaussian noise. Rows per (S, N, noise): ms per problem of each (median
over interleaved rounds), their ratio, and the agreement: the share of problems whose final reprojection cost is
within 1e-6 relative of the baseline's, the share where ours is lower, and the largest rotation difference (deg)
among the agreeing ones. One process; the compiled kernel runs on torch's thread count (keygnet.jit).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from keygnet.fileio import write_json  # noqa: E402
from keygnet.geometry import project, random_rotations, rotation_angle_deg  # noqa: E402
from keygnet.pose.pnp_batch import solve_pnp_batch  # noqa: E402
from keygnet.pose.schemes import get_scheme  # noqa: E402

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def problems(S: int, N: int, noise: float, seed: int):
    rng = np.random.default_rng([seed, S, N])
    X = rng.normal(size=(S, N, 3)) * 50.0
    R = random_rotations(S, rng)
    t = np.c_[rng.normal(size=(S, 2)) * 60.0, rng.uniform(500.0, 1200.0, S)]
    cam = np.einsum("sij,snj->sni", R, X) + t[:, None]
    u = project(cam.reshape(-1, 3), K).reshape(S, N, 2) + rng.normal(size=(S, N, 2)) * noise
    return X, u


def cost(X, u, R, t):
    cam = np.einsum("sij,snj->sni", R, X) + t[:, None]
    return ((project(cam.reshape(-1, 3), K).reshape(u.shape) - u) ** 2).sum((1, 2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="S 30 only, 1 round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("bench_out/bench_pnp.json"))
    args = ap.parse_args()
    sizes = [30] if args.quick else [30, 240]
    rounds = 1 if args.quick else max(1, args.rounds)
    sch = get_scheme("vector")
    solve_pnp_batch(*problems(4, 5, 1.0, 1), K)  # compile the LM kernel (numba, cached on disk) before timing
    rows = []
    for S in sizes:
        for N in (5, 9):
            for noise in (1.0, 10.0):
                X, u = problems(S, N, noise, 0)
                t_loop, t_batch = [], []
                for _ in range(rounds):  # interleaved
                    t0 = time.perf_counter()
                    fits = [sch.fit_pose(u[s], X[s], K) for s in range(S)]
                    t1 = time.perf_counter()
                    fb = solve_pnp_batch(X, u, K)
                    t2 = time.perf_counter()
                    t_loop.append((t1 - t0) / S)
                    t_batch.append((t2 - t1) / S)
                Rr, tr = np.stack([f.R for f in fits]), np.stack([f.t for f in fits])
                ok = fb.ok & np.array([f.ok for f in fits])
                cr, cb = cost(X, u, Rr, tr)[ok], cost(X, u, fb.R, fb.t)[ok]
                same = np.abs(cb - cr) <= 1e-6 * np.maximum(cr, 1e-12)
                ang = rotation_angle_deg(fb.R[ok], Rr[ok])
                loop_ms, batch_ms = 1e3 * float(np.median(t_loop)), 1e3 * float(np.median(t_batch))
                rows.append({"S": S, "N": N, "noise_px": noise, "loop_ms_per_problem": loop_ms,
                             "batch_ms_per_problem": batch_ms, "ratio": loop_ms / batch_ms,
                             "ok_loop": int(sum(f.ok for f in fits)), "ok_batch": int(fb.ok.sum()),
                             "same_cost_share": float(same.mean()),
                             "lower_cost_share": float(np.mean(cb < cr * (1 - 1e-6))),
                             "max_rot_diff_deg_same": float(ang[same].max()) if same.any() else float("nan"),
                             "rounds_loop_ms": [1e3 * x for x in t_loop],
                             "rounds_batch_ms": [1e3 * x for x in t_batch]})
    print("| S | N | noise px | loop ms/problem | batched ms/problem | ratio | same cost | ours lower | "
          "max rot diff (same) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['S']} | {r['N']} | {r['noise_px']:g} | {r['loop_ms_per_problem']:.3f} | "
              f"{r['batch_ms_per_problem']:.3f} | {r['ratio']:.2f}x | {100 * r['same_cost_share']:.1f} % | "
              f"{100 * r['lower_cost_share']:.1f} % | {r['max_rot_diff_deg_same']:.2e} deg |")
    import cv2

    write_json(args.out, {"rows": rows, "rounds": rounds, "python": platform.python_version(),
                          "numpy": np.__version__, "opencv": cv2.__version__, "machine": platform.machine()})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
