"""Which SISO networks of one keypoint set in a bench folder are another set's, bit for bit, and what they cost.

Where the selected set kept a baseline's keypoints on an object (`select-guarded`), its SISO network and refiner
for that object see the same data, keypoints and seed as the baseline's. This script compares every such pair of a
bench folder tensor by tensor and sums the selected set's training seconds on those objects: the time the bench
saves by copying them (`train_regressor(reuse=...)`, docs/bench.md "selected"). Networks the bench already copied
(listed in their folder's reused.json) count as copied, not as trained.

    python experiments/shared_networks.py --bench guarded_offset --scheme offset
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    import torch

    from keygnet.bench.keypoints import set_name
    from keygnet.bench.layout import RunLayout
    from keygnet.fileio import read_json
    from keygnet.pose.regressor import VoteRegressor, reused_networks

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", required=True, type=Path, help="a bench folder with SISO units of both sets")
    ap.add_argument("--scheme", default="offset")
    ap.add_argument("--set", default="selected", help="the set whose networks may be another's (kind)")
    ap.add_argument("--baseline", default="heuristic", help="the set they may equal (kind)")
    ap.add_argument("--out", type=Path, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    layout = RunLayout(args.bench)
    a_name, b_name = set_name(args.scheme, args.set), set_name(args.scheme, args.baseline)
    rows = []
    for hist in layout.set_histories(args.scheme, a_name):
        run = hist.parent
        if "__siso__" not in run.name:
            continue
        base = run.with_name(run.name.replace(f"__{a_name}__", f"__{b_name}__", 1))
        if not (base / "regressor.pt").is_file() or not (run / "regressor.pt").is_file():
            continue
        ra, rb = VoteRegressor.load(run / "regressor.pt"), VoteRegressor.load(base / "regressor.pt")
        copied = reused_networks(run)
        for name, h in read_json(hist).items():
            o = int(name.split("_")[1])
            same_kp = o in ra.keypoints and o in rb.keypoints and ra.keypoints[o].shape == rb.keypoints[o].shape \
                and bool((ra.keypoints[o] == rb.keypoints[o]).all())
            if not same_kp or name not in rb.nets:
                continue
            sa, sb = ra.nets[name].state_dict(), rb.nets[name].state_dict()
            rows.append({"network": run.name, "object": o, "identical": all(torch.equal(sa[k], sb[k]) for k in sa),
                         "copied": name in copied, "train_s": float(h[-1]["elapsed_s"]) if h else 0.0})
    total = sum(float(h[-1]["elapsed_s"]) for hist in layout.set_histories(args.scheme, a_name)
                if "__siso__" in hist.parent.name for h in read_json(hist).values() if h)
    print(f"| network | object | identical to {b_name}'s | copied | train s |")
    print("|---|---:|---|---|---:|")
    for r in rows:
        print(f"| {r['network']} | {r['object']} | {'yes' if r['identical'] else 'NO'} | "
              f"{'yes' if r['copied'] else 'no'} | {r['train_s']:.0f} |")
    shared = sum(r["train_s"] for r in rows)
    print(f"\n{sum(r['identical'] for r in rows)} of {len(rows)} networks with {b_name}'s keypoints are identical to "
          f"{b_name}'s; their training seconds {shared:.0f} of the {a_name} set's SISO {total:.0f}")
    if args.out:
        args.out.write_text(json.dumps({"rows": rows, "shared_s": shared, "siso_total_s": total}, indent=2) + "\n")
    return 0 if all(r["identical"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
