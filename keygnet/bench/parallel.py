"""The benchmark's units in parallel processes: one task per (scheme, mode, training seed) group.

The units of one (scheme, mode, seed) share their networks (the paired design trains one network per scheme, mode
and training seed, the confirming ones one per set and seed) and nothing else, so the groups are independent once
the data and the keypoint sets are on disk:
`run_groups` runs them in `workers` spawned processes, each with its share of the threads, and each writes its units
to DIR/units/ exactly as a sequential run would (same seeds, same files; the parent then reads them back and writes
the report). On this 2-core machine two workers with one thread each take about half the wall time of one.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from pathlib import Path
from typing import Callable, Sequence

from .presets import BenchPreset

#: a task: the units of one scheme in one mode ("oracle", "siso" or "mimo") and one training seed (None: oracle)
Group = tuple[str, str, "int | None"]


def group_order(preset: BenchPreset, groups: Sequence[Group]) -> list[Group]:
    """The groups costliest first (longest-processing-time order balances the workers): network modes before the
    oracle, MIMO (one network on all objects' data, the confirming networks) before SISO, offset first."""
    scheme_rank = {s: (s != "offset", i) for i, s in enumerate(preset.schemes)}

    def key(g: Group) -> tuple:
        scheme, mode, seed = g
        return (mode == "oracle", (scheme, mode) not in preset.confirm, mode != "mimo",
                scheme_rank.get(scheme, (1, 99)), -1 if seed is None else int(seed))

    return sorted(dict.fromkeys(groups), key=key)


def worker_threads(preset: BenchPreset, workers: int) -> int:
    """Threads per worker process: the preset's `num_threads` when set, else the cores shared out."""
    if preset.num_threads > 0:
        return int(preset.num_threads)
    return max(1, (os.cpu_count() or 1) // max(1, int(workers)))


def run_groups(task: Callable[[str, BenchPreset, Group, int], tuple[list[str], list[str]]], out: Path,
               preset: BenchPreset, groups: Sequence[Group], workers: int, expected: Sequence[Path] = (),
               progress: bool = True) -> tuple[list[str], list[str]]:
    """Run task(out, preset, group, threads) for every group in `workers` spawned processes (costliest first; task: a
    module-level function, e.g. keygnet.bench.runner.run_group, which runs and checkpoints the group's units); the
    progress bar counts the unit files of `expected` as they appear. Returns the units computed and the networks
    trained, in group order. A failing group stops the run with its error once the running groups have finished
    (their units are kept)."""
    from tqdm import tqdm

    order = group_order(preset, groups)
    threads = worker_threads(preset, workers)
    computed: list[str] = []
    trained: list[str] = []
    bar = tqdm(total=len(expected), desc=f"benchmark units ({workers} processes)", unit="unit",
               disable=not progress)
    from ..procs import die_with_parent

    with cf.ProcessPoolExecutor(max_workers=max(1, int(workers)), mp_context=mp.get_context("spawn"),
                                initializer=die_with_parent) as pool:
        futures = {pool.submit(task, str(out), preset, g, threads): g for g in order}
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=5.0, return_when=cf.FIRST_EXCEPTION)
            bar.n = sum(p.is_file() for p in expected)
            bar.refresh()
            if any(f.exception() is not None for f in done):
                for f in pending:
                    f.cancel()
                break
        bar.close()
    for f, g in futures.items():
        if f.done() and not f.cancelled():
            c, t = f.result()  # raises the first failing group's error
            computed += c
            trained += t
    return computed, trained
