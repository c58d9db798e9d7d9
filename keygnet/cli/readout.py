"""`keygnet readout RUN --mode segments --segments CACHE --out KP.json`: a trained run's keypoints, read out again."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ..train.readout import READOUTS

    p = sub.add_parser("readout", help="read a trained KeyGNet run's keypoints out again, by another read-out",
                       description="The network of RUN/best.pt (or --checkpoint) applied again: 'model' (the full "
                                   "model cloud, the training default), 'segments' (the mean over the object's "
                                   "segments, with their spread in the file's readout_info) or 'shared'. Writes a "
                                   "keypoint file that `keygnet compare --keygnet`, `analyze` and `export` take.")
    p.add_argument("run", type=Path, help="a `keygnet train` output directory")
    p.add_argument("--mode", choices=READOUTS, default="segments")
    p.add_argument("--segments", type=Path, help="segment cache (.npz), needed by --mode segments")
    p.add_argument("--dataset", type=Path, help="BOP dataset root (default: the one the run was trained on)")
    p.add_argument("--checkpoint", default="best.pt", help="checkpoint file in RUN (default best.pt)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", type=Path, required=True, help="keypoint file to write (.json)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..keypoints.io import save_keypoints
    from ..train.readout import read_out_run
    from ..devices import resolve_device
    from ..fileio import check_writable

    resolve_device(args.device)  # a bad --device: one line, before any work
    check_writable(args.out)
    kp = read_out_run(args.run, args.mode, args.segments, args.dataset, args.checkpoint, args.device)
    path = save_keypoints(args.out, kp)
    spreads = {o: round(v["spread_mm"], 1) for o, v in kp.params["readout_info"].items() if "spread_mm" in v}
    print(f"wrote {path} ({kp.params['readout']} read-out" + (f"; per-segment spread mm {spreads}" if spreads else "")
          + ")")
    return 0
