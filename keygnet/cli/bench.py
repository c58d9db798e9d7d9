"""`keygnet bench --preset tiny|small|verdict|select|select-guarded|paper --out DIR`: heuristic vs learned keypoints
for keypoint-voting pose."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the bench verb."""
    from ..bench.presets import PRESETS
    from ..pose.schemes import scheme_names

    p = subparsers.add_parser(
        "bench", help="the downstream benchmark: heuristic vs KeyGNet keypoints, 3 voting schemes, SISO and MIMO",
        description="Generate a synthetic BOP dataset of the 8 real LM-O models, compute the keypoint sets "
                    "(heuristic, KeyGNet, its shared set, direct optimisation, a bank's subset chosen by validation pose "
                    "error; cached in DIR/keypoints/), train the "
                    "vote regressors (SISO and MIMO) and score oracle and network poses (ADD(S), ADD(S) AUC, BOP AR, "
                    "keypoint error, training time to a fixed validation error). Writes DIR/results.json, "
                    "DIR/results.md and plots. A killed run resumes from its finished units (the default).")
    p.add_argument("--preset", default="small", choices=tuple(PRESETS),
                   help="sizes and budgets: tiny (CI, < 3 min), small (this 2-core CPU, < 90 min), verdict (small "
                        "with 3 training seeds and dedicated confirming networks, < 150 min), select (the keypoints "
                        "chosen from a bank by validation pose error against the heuristic and KeyGNet, each with "
                        "its own networks, 3 seeds), select-guarded (the same with the heuristic and KeyGNet sets "
                        "as the search's baselines and 30 %% of the validation segments held out), paper (a GPU)")
    p.add_argument("--out", type=Path, required=True, help="output folder (resumed when it holds a run)")
    p.add_argument("--device", default=None, help="cpu | cuda | cuda:N | auto (default: the preset's)")
    p.add_argument("--seed", type=int, default=0,
                   help="data seed: the synthetic data, the keypoint sets, the oracle (default 0)")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="train every vote network with the training seeds 0..N-1 and pool them (intervals over "
                        "test instances and seeds; default: the preset's, small 1, verdict 3)")
    p.add_argument("--schemes", nargs="+", default=None, choices=scheme_names(),
                   help="voting schemes to run (default: all registered)")
    p.add_argument("--no-resume", dest="resume", action="store_false",
                   help="refuse to reuse a folder that already holds a run (default: resume it)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes for the data generation and then for the units, one (scheme, mode, training "
                        "seed) group per process with the threads shared out (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--report-only", action="store_true",
                   help="compute nothing: write results.json, results.md and contrasts.json from the units DIR "
                        "already holds (a run still going or stopped; the report is marked PARTIAL where units are "
                        "missing)")
    p.set_defaults(func=run, resume=True)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the pooled table."""
    from ..bench import get_preset, run_bench
    from ..bench.report import summary_table
    from ..fileio import check_writable

    from ..validation import check_number

    check_number("", "--seed", args.seed, 0, integer=True)
    if args.seeds is not None:
        check_number("", "--seeds", args.seeds, 1, 100, integer=True)
    check_writable(args.out, directory=True)
    preset = get_preset(args.preset, seed=args.seed, schemes=tuple(args.schemes) if args.schemes else None,
                        device=args.device, train_seeds=None if args.seeds is None else tuple(range(args.seeds)))
    res = run_bench(args.out, preset, resume=args.resume, progress=not args.quiet, workers=args.workers,
                    report_only=args.report_only)
    for test in ("synth", "real"):
        t = summary_table(res.rows, test)
        if t:
            print(f"\n{test}:\n{t}")
    print(f"\n{len(res.computed)} units computed, {len(res.rows)} rows"
          + (f"; PARTIAL: {len(res.missing)} units not done yet" if res.missing else ""))
    for name, path in res.paths.items():
        print(f"wrote {path}")
    return 0
