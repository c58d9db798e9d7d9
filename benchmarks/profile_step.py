"""Where a KeyGNet training step spends its time and its memory: the paper-preset step (synthetic segments, as
bench_train.py builds them) under torch.profiler, and the bytes autograd keeps for the backward, by module.

    python benchmarks/profile_step.py [--b 8] [--threads 1] [--steps 2] [--recompute] [--out profile_step.json]

Two parts, each one fresh step after a warm-up step:
1. time: the operators' self CPU time over `--steps` steps (torch.profiler), grouped as matrix products (mm, bmm,
   addmm), the fused EdgeConv gathers (_GatherMaxSum*), and elementwise kernels (everything else);
2. memory: every tensor autograd saves for the backward during one forward of the whole batch
   (torch.autograd.graph.saved_tensors_hooks), counted once per storage and attributed to the innermost module that
   was running, largest first. With --recompute the recomputed layers keep their inputs only (what their
   checkpoints hold is not seen by the outer hook: the run's peak RSS, in bench_train.py, is the whole figure).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_train import synthetic_data  # noqa: E402
from keygnet import jit  # noqa: E402
from keygnet.train.config import preset  # noqa: E402
from keygnet.train.trainer import StepSums, _build, _optimizer, batch_noise, train_step  # noqa: E402

MATRIX = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::matmul")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--b", type=int, default=8, help="segments per step (one micro-batch)")
    ap.add_argument("--n", type=int, default=1024, help="points per segment")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=2, help="profiled steps")
    ap.add_argument("--recompute", action="store_true", help="DGCNNConfig.recompute")
    ap.add_argument("--out", type=Path, default=Path("profile_step.json"))
    args = ap.parse_args()
    jit.set_threads(args.threads)
    dev = torch.device("cpu")
    cfg = preset("paper")
    cfg.num_keypoints, cfg.loss.vote_type, cfg.loss.gp_form = 3, "radial", "votes"
    cfg.points, cfg.micro_batch, cfg.model.recompute = args.n, 0, args.recompute
    b = args.b
    data, frames = synthetic_data(b, args.n, dev)
    core = _build(cfg, frames, dev)
    opt, _ = _optimizer(cfg, core.parameters())
    ids = torch.arange(b)

    def step(r: int) -> None:
        noise = batch_noise(0, 0, r, b, args.n, args.n, core.dropout_width, cfg.num_keypoints)
        train_step(core, core, opt, cfg, data, ids, noise, 0.7, 0.3, micro=0, sums=StepSums())

    step(0)
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for r in range(args.steps):
            step(1 + r)
    ops = [(e.key, e.self_cpu_time_total / 1e3, e.count) for e in prof.key_averages()]
    total = sum(t for _, t, _ in ops)
    groups = collections.Counter()
    for key, t, _ in ops:
        groups["matrix products" if key in MATRIX else "fused EdgeConv gathers" if key.startswith("_GatherMaxSum")
               else "autograd engine / other" if key.startswith(("autograd::", "Optimizer")) else "elementwise and "
               "reductions"] += t
    print(f"time: {args.steps} steps, B {b}, N {args.n}, {args.threads} thread(s), {total / args.steps:.0f} ms/step "
          f"(self CPU)")
    for g, t in groups.most_common():
        print(f"  {g:28s} {100 * t / total:5.1f} %")
    print("  top operators:")
    for key, t, c in sorted(ops, key=lambda x: -x[1])[:12]:
        print(f"    {key[:48]:48s} {100 * t / total:5.1f} %  {c:5d} calls")

    stack = ["(outside modules)"]
    kept: collections.Counter = collections.Counter()
    seen: set[int] = set()

    def pack(t: torch.Tensor) -> torch.Tensor:
        st = t.untyped_storage()
        if st.data_ptr() not in seen:
            seen.add(st.data_ptr())
            kept[stack[-1]] += st.nbytes()
        return t

    def pre(m, _inp):
        stack.append(m._profile_name)

    def post(m, _inp, _out):
        stack.pop()

    for name, m in core.named_modules():
        m._profile_name = f"{type(m).__name__} {name}"
        m.register_forward_pre_hook(pre)
        m.register_forward_hook(post)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        step(9)
    saved = sum(kept.values())
    print(f"memory: {saved / 1e9:.3f} GB kept for the backward (recompute {args.recompute}), by module:")
    for k, v in kept.most_common(12):
        print(f"    {k[:60]:60s} {v / 1e6:8.1f} MB")
    out = {"b": b, "n": args.n, "threads": args.threads, "steps": args.steps, "recompute": args.recompute,
           "ms_per_step": total / args.steps, "time_share": {g: t / total for g, t in groups.items()},
           "operators": [{"op": k, "self_ms": t, "calls": c} for k, t, c in sorted(ops, key=lambda x: -x[1])[:30]],
           "saved_gb": saved / 1e9, "saved_by_module_mb": {k: v / 1e6 for k, v in kept.most_common()}}
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
