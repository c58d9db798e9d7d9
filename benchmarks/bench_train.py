"""Benchmark of the KeyGNet training step and loss (CPU or CUDA), with baselines measured in the same run.

1. Full training step (forward, loss with its penalty, backward, optimiser step; keygnet.train.trainer.train_step)
   for the paper and cpu presets at B = 8 and 32, N = 1024, N_K = 3 and 8: seconds per step (median), segments/s,
   and peak resident memory. Each configuration runs in a fresh subprocess, so its peak (ru_maxrss) is its own; the
   subprocess's resident size before building anything is reported too.
2. The loss alone (forward + backward, B = 32, N = 1024, N_K = 3 and 8, radial and vector votes) against a
   straightforward loop-per-sample, loop-per-pair implementation of the same loss (same values checked).
3. The two gradient-penalty forms at B = 8 (paper preset): "votes" (the paper's) vs "input" (the official code's).
4. EdgeConv (`--only edge`): the fused EdgeConv graph ops (keygnet.model.edge_ops, "auto") against the
   materialising baseline (edge_impl("reference"): one (B, N, k, C) gather per layer and a full topk kNN), A/B
   interleaved in fresh processes over `--rounds` rounds (medians): the paper-preset step at B 8, N 1024, K 3 with
   the paper's penalty (gp_form votes) and the official one (gp_form input), the paper step at B 32 whole batch
   (peak RSS), the vote regressor's training step (dgcnn arch), and how the step grows with N (512...4096, k 20) and
   with the neighbour count k (10...40, N 1024) at B `--scale-b` (a table and `--plot`). Each row holds preset, b,
   n, k (kNN neighbours), num_keypoints, gp_form, impl, threads, step_s, gflop (the step's matrix work, counted by
   torch's FlopCounterMode on a warm-up step), matmul_gflops (a 2048^2 fp32 matmul measured in the same process,
   same threads, just before the timed steps) and floor_s = gflop / matmul_gflops.

    python benchmarks/bench_train.py [--quick] [--out bench_train.json] [--device cpu] [--threads 2]
    python benchmarks/bench_train.py --only edge --threads 2 --rounds 3 --out bench_edge.json --plot edge_scaling.png

Ratios are against numbers taken in the same run (machines here are shared and noisy). `--threads` holds for torch
and the numba kernels alike (keygnet.jit.set_threads; each child reports the count it ended with).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from keygnet import jit  # noqa: E402
from keygnet.model.edge_ops import edge_impl  # noqa: E402
from keygnet.model.keygnet import ObjectFrames  # noqa: E402
from keygnet.train.config import preset  # noqa: E402
from keygnet.train.loss import LossConfig, keygnet_loss  # noqa: E402
from keygnet.train.trainer import (SegmentTensors, StepSums, _build, _optimizer, batch_noise,  # noqa: E402
                                   train_step)

OFFICIAL_STEP_S = {8: 19.5, 32: 114.0}  # an older single measurement of the official code here; the edge part uses OFFICIAL_PAPER_STEP
OFFICIAL_PEAK_GB = {32: 16.6}
# The official aaronWool/keygnet step (its model and loss moved to the CPU, device strings only changed, anomaly
# detection off), measured once on this 2-core machine side by side with ours (fresh processes, A/B interleaved,
# 3 rounds): B 8, N 1024, K 3, 2 threads. That code is not on this machine, so these are quoted, not re-measured.
OFFICIAL_PAPER_STEP = {"step_s": 14.9, "threads": 2, "b": 8, "n": 1024, "num_keypoints": 3, "peak_rss_gb": 5.0,
                       "how": "measured once beside ours (2 threads, 3 interleaved rounds); its loss is the input-"
                              "gradient penalty form, its backbone BatchNorm, no transform, widths 32...256",
                       # our materialising step measured beside it in that session, per penalty form
                       "baseline_beside_s": {"votes": 1.23, "input": 3.35}}


def synthetic_data(b: int, n: int, device: torch.device, seed: int = 0) -> tuple[SegmentTensors, ObjectFrames]:
    """b segments of n points on the visible half of an ellipsoid ~ 100 mm, with colours and poses."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(b, n, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    view = torch.randn(b, 1, 3, generator=g)
    d = torch.where((d * view).sum(-1, keepdim=True) < 0, -d, d)
    pts = d * torch.tensor([60.0, 40.0, 30.0])
    cols = torch.rand(b, n, 3, generator=g)
    half = torch.tensor([60.0, 40.0, 30.0])
    frames = ObjectFrames([1], np.zeros((1, 3)), np.array([78.1]), np.array([120.0]), np.array([60.0]),
                          half.numpy()[None].astype(float))
    R = torch.eye(3).expand(b, 3, 3).contiguous()
    t = torch.tensor([0.0, 0.0, 800.0]).expand(b, 3).contiguous()
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]]).expand(b, 3, 3).contiguous()
    data = SegmentTensors(pts.to(device), cols.to(device), torch.zeros(b, dtype=torch.long, device=device),
                          torch.full((b,), 60.0, device=device), torch.full((b,), 120.0, device=device),
                          R.to(device), t.to(device), K.to(device), half.expand(b, 3).contiguous().to(device))
    return data, frames


def matmul_gflops(device: torch.device, size: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of a size x size fp32 matmul (median of reps), on torch's current threads."""
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    ts = []
    for _ in range(reps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        a @ b
        if device.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return 2.0 * size ** 3 / statistics.median(ts[1:]) / 1e9


def step_child(spec: dict) -> dict:
    """Run one step configuration (in a fresh process) and report its timings and peak memory."""
    if spec.get("arch") == "regressor":
        return regressor_child(spec)
    jit.set_threads(spec.get("threads", torch.get_num_threads()))
    with edge_impl(spec.get("impl", "auto")):
        return _step_child(spec)


def _step_child(spec: dict) -> dict:
    dev = torch.device(spec["device"])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    cfg = preset(spec["preset"])
    cfg.num_keypoints = spec["num_keypoints"] if "num_keypoints" in spec else spec["k"]
    if "neighbours" in spec:
        cfg.model.k = spec["neighbours"]
    cfg.loss.vote_type = spec["vote"]
    cfg.loss.gp_form = spec.get("gp_form", cfg.loss.gp_form)
    cfg.points = spec["n"]
    cfg.micro_batch = spec["micro"]
    cfg.model.recompute = bool(spec.get("recompute", False))
    b = spec["b"]
    data, frames = synthetic_data(b, spec["n"], dev)
    core = _build(cfg, frames, dev)
    opt, _ = _optimizer(cfg, core.parameters())
    ids = torch.arange(b)
    nk = cfg.num_keypoints

    def step(r: int) -> None:
        noise = batch_noise(0, 0, r, b, spec["n"], spec["n"], core.dropout_width, nk)
        train_step(core, core, opt, cfg, data, ids, noise, 0.7, 0.3, micro=spec["micro"], sums=StepSums())

    return _timed(spec, step, dev, rss0, extra={"neighbours": cfg.model.k, "gp_form": cfg.loss.gp_form})


class MatrixFlops:
    """Counts the FLOPs of every matrix product run inside it (torch's own formulas: mm, bmm, baddbmm, addmm,
    convolutions...). A bare dispatch mode: torch's FlopCounterMode adds module hooks that an autograd.grad on
    leaf inputs (the input-gradient penalty) refuses."""

    def __enter__(self):
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils.flop_counter import flop_registry

        counter = self

        class _Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                kwargs = kwargs or {}
                out = func(*args, **kwargs)
                f = flop_registry.get(func._overloadpacket)
                if f is not None:
                    counter.total += int(f(*args, **kwargs, out_val=out))
                return out

        self.total = 0
        self._mode = _Mode()
        self._mode.__enter__()
        return self

    def __exit__(self, *exc):
        return self._mode.__exit__(*exc)


def _timed(spec: dict, step, dev: torch.device, rss0: float, extra: dict) -> dict:
    """Warm-up steps (the first one counting the step's matrix work), a matmul, timed steps."""
    times, gflop = [], None
    for r in range(spec["warmup"] + spec["reps"]):
        if r == spec["warmup"]:
            mm = matmul_gflops(dev)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        if gflop is None and (r < spec["warmup"] or spec.get("count_flops", True)):
            with MatrixFlops() as counter:
                step(r)
            gflop = counter.total / 1e9
        else:
            step(r)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    times = times[spec["warmup"]:]
    med = statistics.median(times)
    out = {**spec, **extra, "step_s": med, "step_s_all": times, "segments_per_s": spec["b"] / med,
           "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "rss_before_gb": rss0,
           "gflop": gflop, "matmul_gflops": mm, "floor_s": gflop / mm if gflop else None,
           "threads_after": torch.get_num_threads()}
    if dev.type == "cuda":
        out["peak_cuda_gb"] = torch.cuda.max_memory_allocated() / 1e9
    return out


def regressor_child(spec: dict) -> dict:
    """One training step of the vote regressor's network (spec "net": dgcnn or pointnet; "precision" float32 or
    bfloat16 autocast): forward, vote loss, backward, Adam."""
    jit.set_threads(spec.get("threads", torch.get_num_threads()))
    from keygnet.pose.regressor import PointVoteNet, RegressorConfig, input_channels, vote_loss
    from keygnet.pose.regressor.network import autocast

    dev = torch.device(spec["device"])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    cfg = RegressorConfig(arch=spec.get("net", "dgcnn"), k=spec["neighbours"], num_keypoints=spec["num_keypoints"],
                          train_points=spec["n"], batch_size=spec["b"], precision=spec.get("precision", "float32"))
    net = PointVoteNet(cfg, 1).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(spec["b"], spec["n"], input_channels(cfg), generator=g).to(dev)
    target = torch.randn(spec["b"], spec["n"], net.out_dim, generator=g).to(dev)
    obj = torch.zeros(spec["b"], dtype=torch.long, device=dev)
    cen = torch.randn(spec["b"], net.glob[0].in_features - 2 * cfg.global_width, generator=g).to(dev) \
        if cfg.use_centroid else None

    def step(r: int) -> None:
        opt.zero_grad(set_to_none=True)
        with autocast(cfg, dev):
            out = net(x, obj, cen)
        vote_loss(out.float(), target, cfg).backward()
        opt.step()

    with edge_impl(spec.get("impl", "auto")):
        return _timed(spec, step, dev, rss0, extra={"preset": f"regressor-{cfg.arch}", "gp_form": None,
                                                    "widths": list(cfg.widths), "precision": cfg.precision})


def run_child(spec: dict) -> dict:
    cmd = [sys.executable, __file__, "--child", json.dumps(spec)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    if res.returncode != 0:
        raise RuntimeError(f"child failed for {spec}:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- the loop baseline of the loss

def loop_loss(kps, pts, unit, cfg: LossConfig, alpha, beta, R, t, K, eps, half, diam):
    """The same loss, written plainly: a Python loop over segments and over keypoint pairs.

    Vote term, the "votes" penalty, the dispersion (box frame: per axis in half box sizes `half` (B, 3), or Euclidean
    in loss units) and the separation floor (fraction of the diameter `diam` (B,)).
    """
    from keygnet.vote_fields import angular_spread, vector_votes

    total = 0.0
    b, k = kps.shape[:2]
    for s in range(b):
        stats = []
        for i in range(k):
            if cfg.vote_type in ("radial", "offset"):  # the radius, in plain torch (not the library's kernel)
                st = torch.sqrt(((kps[s, i][None, :] - pts[s]) ** 2).sum(-1) + 1e-9) / unit[s]
            else:  # the angular spread of PVNet's unit votes, the plain autograd composition
                st = angular_spread(vector_votes(pts[s:s + 1], kps[s:s + 1, i:i + 1], R[s:s + 1], t[s:s + 1],
                                                 K[s:s + 1]))[0, 0]
            stats.append(st)
        vote, disp, pen, sep, npairs, p = 0.0, 0.0, 0.0, 0.0, 0, 0
        for i in range(k):
            for j in range(i + 1, k):
                a, c = torch.sort(stats[i]).values, torch.sort(stats[j]).values
                vote = vote + (a - c).abs().mean()
                if cfg.dispersion_frame == "box":
                    dist = torch.sqrt((((kps[s, i] - kps[s, j]) / half[s]) ** 2).sum() + 1e-12)
                else:
                    dist = torch.sqrt(((kps[s, i] - kps[s, j]) ** 2).sum() + 1e-12) / unit[s]
                disp = disp + torch.exp(-cfg.gamma * dist)
                if cfg.min_separation > 0:
                    d_frac = torch.sqrt(((kps[s, i] - kps[s, j]) ** 2).sum() + 1e-12) / diam[s]
                    sep = sep + cfg.separation_weight * torch.relu(cfg.min_separation - d_frac) ** 2
                with torch.no_grad():
                    x = eps[s, p] * stats[i] + (1 - eps[s, p]) * stats[j]
                    fi = torch.searchsorted(a.detach().contiguous(), x.detach().contiguous(), right=True)
                    fj = torch.searchsorted(c.detach().contiguous(), x.detach().contiguous(), right=True)
                    pen = pen + (fi == fj).float().mean()
                npairs += 1
                p += 1
        total = (total + alpha * (vote / npairs + cfg.gp_lambda * pen / npairs)
                 + beta * cfg.dispersion_weight * disp / npairs + sep / npairs)
    return total / b


def bench_loss(vote: str, b: int, n: int, k: int, reps: int, device: torch.device) -> dict:
    data, _ = synthetic_data(b, n, device, seed=1)
    g = torch.Generator().manual_seed(2)
    kps = (torch.randn(b, k, 3, generator=g) * 50).to(device).requires_grad_(True)
    cfg = LossConfig(vote_type=vote)
    eps = torch.rand(b, k * (k - 1) // 2, n, generator=g).to(device)
    pose = (data.R, data.t, data.K) if vote == "vector" else (None, None, None)

    def fast():
        return keygnet_loss(kps, data.points, data.unit, data.diameter, cfg, 0.7, 0.3, *pose, eps,
                            half_sizes=data.half_sizes).total

    def slow():
        return loop_loss(kps, data.points, data.unit, cfg, 0.7, 0.3, *pose, eps, data.half_sizes, data.diameter)

    vf, vs = float(fast().detach()), float(slow().detach())
    res = {"vote": vote, "b": b, "n": n, "k": k, "value_fast": vf, "value_loop": vs}
    for name, fn in (("fast", fast), ("loop", slow)):
        ts = []
        for r in range(reps + 1):
            t0 = time.perf_counter()
            loss = fn()
            loss.backward()
            kps.grad = None
            if device.type == "cuda":
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t0)
        res[f"{name}_s"] = statistics.median(ts[1:])
    res["speedup"] = res["loop_s"] / res["fast_s"]
    return res


EDGE_IMPLS = ("auto", "reference")  # ours (fused where it applies) and the materialising baseline


def _edge_configs(args, quick: bool) -> list[dict]:
    """The step configurations of the edge part (without impl); each row a dict of step_child's spec."""
    n = 128 if quick else 1024
    b8, b32 = (2, 4) if quick else (8, 32)
    base = {"device": args.device, "n": n, "num_keypoints": 3, "vote": "radial", "neighbours": 20,
            "reps": 1 if quick else 2, "warmup": 1, **({"threads": args.threads} if args.threads else {})}
    rows = [{**base, "group": "paper", "preset": "paper", "b": b8, "micro": b8, "gp_form": "votes"},
            {**base, "group": "paper", "preset": "paper", "b": b8, "micro": b8, "gp_form": "input"},
            {**base, "group": "paper", "preset": "paper", "b": b32, "micro": 0, "gp_form": "votes",
             "reps": 1},
            # the same with the backbone recomputed in the backward (DGCNNConfig.recompute): the B 32 peak
            {**base, "group": "paper", "preset": "paper", "b": b32, "micro": 0, "gp_form": "votes",
             "reps": 1, "recompute": True},
            {**base, "group": "regressor", "arch": "regressor", "preset": "regressor-dgcnn", "b": 32,
             "n": 128 if quick else 256, "neighbours": 16, "num_keypoints": 9, "reps": 1 if quick else 3}]
    if not args.no_scaling:
        sb = 2 if quick else args.scale_b
        for nn_ in ((128, 256) if quick else (512, 1024, 2048, 4096)):
            rows.append({**base, "group": "scale_n", "preset": "paper", "b": sb, "micro": sb, "n": nn_,
                         "gp_form": "votes", "reps": 1})
        for kk in ((4, 8) if quick else (10, 20, 40)):
            rows.append({**base, "group": "scale_k", "preset": "paper", "b": sb, "micro": sb, "neighbours": kk,
                         "gp_form": "votes", "reps": 1})
    return rows


#: the fields that make two edge rows the same step configuration (ours and its baseline differ only in impl)
EDGE_CONFIG_FIELDS = ("group", "preset", "b", "n", "k", "gp_form", "recompute")


def _baseline_of(rows: list[dict], r: dict) -> dict:
    """The materialising baseline's row of the same configuration as row r."""
    return next(x for x in rows if x["impl"] == "reference" and all(x[f] == r[f] for f in EDGE_CONFIG_FIELDS))


def bench_edge(args, quick: bool) -> dict:
    """Fused EdgeConv vs the materialising baseline, A/B interleaved in fresh processes; the scaling table."""
    configs = _edge_configs(args, quick)
    rounds = 1 if quick else max(1, args.rounds)
    runs: dict[tuple[int, str], list[dict]] = {}
    for rd in range(rounds):
        for ci, cfg in enumerate(configs):
            if cfg["group"].startswith("scale") and rd > 0:
                continue  # the scaling rows: one round (their ratio is also in the paper rows)
            order = EDGE_IMPLS if (rd + ci) % 2 == 0 else EDGE_IMPLS[::-1]
            for impl in order:
                r = run_child({**cfg, "impl": impl})
                runs.setdefault((ci, impl), []).append(r)
                what = cfg["group"] + ("+rc" if cfg.get("recompute") else "")
                print(f"  round {rd} {what:9} b={cfg['b']:<3} n={cfg['n']:<5} k={cfg['neighbours']:<3} "
                      f"{str(cfg.get('gp_form')):6} {impl:9} {r['step_s']:8.3f} s  peak {r['peak_rss_gb']:.2f} GB  "
                      f"threads after {r['threads_after']}  {r['gflop'] or 0:.1f} GFLOP  "
                      f"matmul {r['matmul_gflops']:.0f} GFLOP/s",
                      flush=True)
    rows = []
    for ci, cfg in enumerate(configs):
        for impl in EDGE_IMPLS:
            rs = runs[(ci, impl)]
            step_s = statistics.median(r["step_s"] for r in rs)
            mm = statistics.median(r["matmul_gflops"] for r in rs)
            gflop = rs[0]["gflop"]
            rows.append({"group": cfg["group"], "preset": cfg["preset"], "b": cfg["b"], "n": cfg["n"],
                         "k": cfg["neighbours"], "num_keypoints": cfg["num_keypoints"], "gp_form": cfg.get("gp_form"),
                         "recompute": bool(cfg.get("recompute", False)),
                         "impl": impl, "threads": rs[0]["threads"] if "threads" in rs[0] else None,
                         "threads_after": [r["threads_after"] for r in rs], "step_s": step_s,
                         "step_s_rounds": [r["step_s"] for r in rs], "gflop": gflop, "matmul_gflops": mm,
                         "floor_s": gflop / mm if gflop else None,
                         # step / floor per process (each with its own matmul rate): the load-normalised figure
                         "x_floor_rounds": [r["step_s"] * r["matmul_gflops"] / gflop for r in rs] if gflop else None,
                         "x_floor": statistics.median(r["step_s"] * r["matmul_gflops"] / gflop for r in rs)
                         if gflop else None,
                         "peak_rss_gb": max(r["peak_rss_gb"] for r in rs), "rounds": len(rs)})
    for r in rows:  # ratios against the baseline row of the same configuration, same run
        if r["impl"] == "auto":
            base = _baseline_of(rows, r)
            r["speedup_vs_reference"] = base["step_s"] / r["step_s"]
            if r["x_floor"] and base["x_floor"]:  # the same ratio, each step first divided by its own floor
                r["speedup_vs_reference_normalised"] = base["x_floor"] / r["x_floor"]
            r["peak_ratio_vs_reference"] = base["peak_rss_gb"] / r["peak_rss_gb"]
            if (r["group"] == "paper" and r["b"] == OFFICIAL_PAPER_STEP["b"] and r["n"] == OFFICIAL_PAPER_STEP["n"]
                    and r["gp_form"] in OFFICIAL_PAPER_STEP["baseline_beside_s"]):
                # chained: (official / our baseline, side by side then) x (our baseline / ours, this run); the
                # two steps are never on one machine state here, so their direct quotient is not reported
                ours = r.get("speedup_vs_reference_normalised", r["speedup_vs_reference"])
                r["ratio_vs_official_chained"] = (OFFICIAL_PAPER_STEP["step_s"] / OFFICIAL_PAPER_STEP[
                    "baseline_beside_s"][r["gp_form"]]) * ours
    print(f"\n{'what':10} {'B':>3} {'N':>5} {'k':>3} {'penalty':7} {'ours s':>8} {'base s':>8} {'ratio':>6} "
          f"{'norm.':>6} {'GFLOP':>7} {'floor s':>7} {'x floor':>7} {'peak GB':>7} {'base GB':>7} {'vs official':>11}")
    for r in rows:
        if r["impl"] != "auto":
            continue
        base = _baseline_of(rows, r)
        off = f"{r['ratio_vs_official_chained']:.1f}x" if "ratio_vs_official_chained" in r else "-"
        fl = r["floor_s"] or float("nan")
        what = r["group"] + ("+rc" if r["recompute"] else "")
        print(f"{what:10} {r['b']:>3} {r['n']:>5} {r['k']:>3} {str(r['gp_form']):7} {r['step_s']:>8.3f} "
              f"{base['step_s']:>8.3f} {r['speedup_vs_reference']:>5.2f}x "
              f"{r.get('speedup_vs_reference_normalised', float('nan')):>5.2f}x {r['gflop'] or 0:>7.1f} {fl:>7.3f} "
              f"{r['x_floor'] or float('nan'):>6.1f}x {r['peak_rss_gb']:>7.2f} {base['peak_rss_gb']:>7.2f} {off:>11}")
    print(f"(ratio: baseline / ours, medians of {rounds} interleaved rounds; norm.: the same with each process's step "
          f"first divided by its own floor (gflop / its matmul rate), which removes most of the load's drift; "
          f"x floor: ours, median over rounds of step / own floor. 'vs official': the official step, "
          f"{OFFICIAL_PAPER_STEP['step_s']} s {OFFICIAL_PAPER_STEP['how']}, over our baseline beside it then "
          f"({OFFICIAL_PAPER_STEP['baseline_beside_s']}), times this run's ratio)")
    if args.plot is not None and not args.no_scaling:
        plot_scaling(rows, args.plot)
        print(f"wrote {args.plot}")
    return {"edge": rows, "official_quoted": OFFICIAL_PAPER_STEP}


def plot_scaling(rows: list[dict], path: Path) -> None:
    """Step seconds against N and against k (both implementations, and the matmul floor)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, group, key, label in ((axes[0], "scale_n", "n", "points N (k 20)"),
                                  (axes[1], "scale_k", "k", "neighbours k (N 1024)")):
        for impl, style in (("auto", "o-"), ("reference", "s--")):
            pts = sorted((r[key], r["step_s"]) for r in rows if r["group"] == group and r["impl"] == impl)
            if pts:
                ax.plot(*zip(*pts), style, label="fused (ours)" if impl == "auto" else "materialising baseline")
        fl = sorted((r[key], r["floor_s"]) for r in rows if r["group"] == group and r["impl"] == "auto"
                    and r["floor_s"])
        if fl:
            ax.plot(*zip(*fl), ":", color="grey", label="matmul floor")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("seconds per training step")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    b = next((r["b"] for r in rows if r["group"] == "scale_n"), None)
    fig.suptitle(f"paper-preset training step, B {b}, K 3, votes penalty")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, finishes in seconds")
    ap.add_argument("--out", type=Path, default=Path("bench_train.json"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's); 1 avoids the "
                    "oversubscription stalls of a machine shared with other jobs")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--only", choices=("steps", "loss", "penalty", "edge", "regressor"), nargs="*",
                    help="run only these parts")
    ap.add_argument("--rounds", type=int, default=3, help="edge: A/B rounds (fresh processes, order alternating)")
    ap.add_argument("--scale-b", type=int, default=8, help="edge: batch of the N and k scaling rows")
    ap.add_argument("--no-scaling", action="store_true", help="edge: skip the N and k scaling rows")
    ap.add_argument("--plot", type=Path, help="edge: write the N and k scaling plot (PNG) here")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(step_child(json.loads(args.child))))
        return 0
    if args.threads:
        jit.set_threads(args.threads)
    dev = torch.device(args.device)
    parts = set(args.only or ("steps", "loss", "penalty"))
    quick = args.quick
    n = 128 if quick else 1024
    reps = 1 if quick else args.reps
    warm = 0 if quick else 2  # the first steps of a fresh process pay for allocations (measured: 2-5x slower)
    report: dict = {"device": str(dev), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "quick": quick, "steps": [], "loss": [], "penalty": [], "edge": []}
    if "edge" in parts:
        report.update(bench_edge(args, quick))

    if "regressor" in parts:  # the benchmark's vote regressor (bench small: pointnet, B 32, 256 points, 9 keypoints)
        report["regressor"] = []
        print(f"\n{'net':9} {'precision':9} {'s/step':>8}  (vote regressor, B 32, N 256, K 9; vs float32 pointnet)")
        base = {"device": args.device, "group": "regressor", "arch": "regressor", "b": 8 if quick else 32,
                "n": 64 if quick else 256, "neighbours": 16, "num_keypoints": 9, "reps": 1 if quick else args.reps,
                "warmup": 1, **({"threads": args.threads} if args.threads else {})}
        for net, prec in (("pointnet", "float32"), ("pointnet", "bfloat16"), ("dgcnn", "float32")):
            r = run_child({**base, "net": net, "precision": prec})
            report["regressor"].append(r)
            ratio = r["step_s"] / report["regressor"][0]["step_s"]
            print(f"{net:9} {prec:9} {r['step_s']:>8.3f}  {ratio:.2f}x")

    if "steps" in parts:
        specs = []
        for p in ("paper", "cpu"):
            for b in ((2,) if quick else (8, 32)):
                for k in ((3,) if quick else (3, 8)):
                    micro = preset(p).micro_batch
                    specs.append({"preset": p, "b": b, "k": k, "n": n, "vote": "radial", "micro": micro,
                                  "device": args.device, "reps": reps, "warmup": warm,
                                  **({"threads": args.threads} if args.threads else {})})
            if not quick:  # the paper preset's B = 32 step without gradient accumulation, too
                specs.append({"preset": p, "b": 32, "k": 3, "n": n, "vote": "radial", "micro": 0,
                              "device": args.device, "reps": max(1, reps - 1), "warmup": 0,
                              **({"threads": args.threads} if args.threads else {})})
        print(f"{'preset':7} {'B':>3} {'K':>2} {'micro':>5} {'s/step':>8} {'seg/s':>7} {'peak GB':>8} "
              f"{'vs official':>11}")
        for spec in specs:
            r = run_child(spec)
            off = OFFICIAL_STEP_S.get(r["b"]) if r["preset"] == "paper" and not quick else None
            r["speedup_vs_official"] = off / r["step_s"] if off else None
            report["steps"].append(r)
            vs = f"{r['speedup_vs_official']:.1f}x" if off else "-"
            print(f"{r['preset']:7} {r['b']:>3} {r['k']:>2} {r['micro']:>5} {r['step_s']:>8.2f} "
                  f"{r['segments_per_s']:>7.2f} {r['peak_rss_gb']:>8.2f} {vs:>11}")

    if "loss" in parts:
        print(f"\n{'vote':7} {'B':>3} {'K':>2} {'fast s':>8} {'loop s':>8} {'speedup':>8}  (loss forward+backward)")
        for vote in ("radial", "vector"):
            for k in ((3,) if quick else (3, 8)):
                r = bench_loss(vote, 4 if quick else 32, n, k, reps, dev)
                assert abs(r["value_fast"] - r["value_loop"]) <= 1e-4 * max(1.0, abs(r["value_loop"])), r
                report["loss"].append(r)
                print(f"{vote:7} {r['b']:>3} {k:>2} {r['fast_s']:>8.4f} {r['loop_s']:>8.3f} {r['speedup']:>7.1f}x")

    if "penalty" in parts and not quick:
        print(f"\n{'penalty':8} {'s/step':>8} {'peak GB':>8}  (paper preset, B=8, K=3)")
        for form in ("votes", "input"):
            spec = {"preset": "paper", "b": 8, "k": 3, "n": n, "vote": "radial", "micro": 8, "gp_form": form,
                    "device": args.device, "reps": max(1, reps - 1), "warmup": 1,
                    **({"threads": args.threads} if args.threads else {})}
            r = run_child(spec)
            report["penalty"].append(r)
            print(f"{form:8} {r['step_s']:>8.2f} {r['peak_rss_gb']:>8.2f}")
        if len(report["penalty"]) == 2:
            report["penalty_ratio_input_over_votes"] = report["penalty"][1]["step_s"] / report["penalty"][0]["step_s"]
            print(f"input-gradient form / votes form: {report['penalty_ratio_input_over_votes']:.1f}x per step")

    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
