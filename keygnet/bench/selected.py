"""The benchmark's `selected` keypoint set per scheme: the subset of a keypoint bank chosen by validation pose error.

Per scheme, once per run (before any unit, so that every (scheme, mode, seed) group sees the same set):

1. the bank (keygnet.keypoints.bank, `BenchPreset.bank` over the default BankConfig, the data seed): FPS on the
   surface, shells about the box centre, the box corners x1 and x2, the sets of `BenchPreset.select_baselines`
   (families "set:<kind>", e.g. set:heuristic), and the anchor's centre where it votes for one;
2. one MIMO vote network on the bank: the preset's regressor, the data seed as training seed, the run's training
   split (DIR/nets/bank__<scheme>__mimo__t<seed>/, checkpointed and resumed like every network of the run);
3. the bank voted once on the validation split (the first network, no refiner), and per object the
   `num_keypoints`-subset chosen by keygnet.pose.selection (`BenchPreset.select`; objective add_s by default), with
   the baseline sets as its baselines (with `select["holdout"]`, one of them is kept per object unless the search's
   subset beats it on the held-out validation segments).

The chosen set is written to DIR/keypoints/<scheme>_selected.json (params: the bank's families, the chosen indices,
the objective's values, the bank network, the seconds of its training, of the voting and of the search) and is then
a keypoint set like the others: the units retrain networks on it (paired or dedicated), scored on the test data it
never saw. The bank network is not used for any unit's votes.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..fileio import read_json, write_json, write_text_atomic
from ..keypoints.io import KeypointSet, load_keypoints, save_keypoints
from ..segments import SegmentSet
from .layout import RunLayout
from .presets import BenchPreset

#: the kind's name (keygnet.bench.presets.SET_KINDS)
KIND = "selected"


def uses_selected(preset: BenchPreset) -> bool:
    """Whether the preset scores the selected set (oracle, networks or confirming networks)."""
    return KIND in preset.used_kinds


def baseline_family(kind: str) -> str:
    """The bank family name of a `BenchPreset.select_baselines` kind's set ("set:heuristic", ...)."""
    return f"set:{kind}"


def select_keypoints(out: str | Path, ds: Any, trn: SegmentSet, val: SegmentSet, preset: BenchPreset, scheme: str,
                     obj_ids: list[int], scale: float, progress: bool = True,
                     baselines: Mapping[str, Mapping[int, np.ndarray]] | None = None) -> KeypointSet:
    """Train (or resume) the scheme's bank network on `trn`, vote the bank on `val` and choose each object's subset;
    returns the chosen set as a KeypointSet (the anchor's centre not included; params record how it was chosen).
    baselines: {kind: {obj_id: (N, 3) mm}}, the scheme's sets of `preset.select_baselines` (appended to the bank)."""
    from ..keypoints.bank import BankConfig, build_bank, untrained_object
    from ..pose.pipeline import PipelineConfig, tiebreak_model_points
    from ..pose.regressor import VoteRegressor, train_regressor
    from ..pose.schemes import get_scheme
    from ..pose.selection import SelectConfig, holdout_rows, select_subsets, selection_params, vote_bank
    from ..pose.vote_targets import model_centres, scheme_keypoints

    seed = preset.data.seed
    sch = get_scheme(scheme)
    bank_cfg = BankConfig(**{**preset.bank, "seed": seed})
    sel_cfg = SelectConfig(**{"num_keypoints": sch.num_keypoints, **preset.select, "seed": seed})
    objs = sorted(int(o) for o in val.object_ids)
    missing = sorted(set(obj_ids) - set(objs))
    if missing:  # an object without validation segments cannot be chosen for
        raise ConfigError(f"the selected set of {scheme!r}: objects {missing} have no validation segments; use more "
                          f"data or a larger val_fraction")
    for o in objs:  # a holdout too large for an object's validation segments, before the costly part
        holdout_rows(int(np.sum(val.obj_ids == o)), sel_cfg.holdout, seed, o)
    baselines = dict(baselines or {})
    missing = sorted(set(preset.select_baselines) - set(baselines))
    if missing:
        raise ConfigError(f"the selected set of {scheme!r}: the baseline sets {missing} were not given")
    extra = {baseline_family(k): baselines[k] for k in preset.select_baselines}
    bank = build_bank(ds, obj_ids, bank_cfg, extra)
    M = len(bank.families)
    kps = scheme_keypoints(bank.keypoints, model_centres(ds.models_info), scheme)
    K = len(kps[obj_ids[0]])
    run_dir = RunLayout(Path(out)).bank_dir(scheme, seed)
    if (run_dir / "regressor.pt").is_file() and (run_dir / "history.json").is_file():
        reg = VoteRegressor.load(run_dir / "regressor.pt", device=preset.device)
        history = read_json(run_dir / "history.json")
        o = untrained_object(reg.keypoints, kps, obj_ids, exact=True)  # it must be the network of this bank
        if o is not None:
            raise ConfigError(f"{run_dir}: this bank network was trained on another bank (object {o}); remove "
                              f"the folder or use another --out")
    else:
        cfg = preset.regressor_config(scheme, "mimo", K, scale, seed)
        res = train_regressor(trn, kps, cfg, out_dir=run_dir, val=val, resume=True, progress=progress,
                              obj_ids=obj_ids)
        reg, history = res.regressor, res.history
        write_json(run_dir / "history.json", history)
    train_s = float(sum(h[-1]["elapsed_s"] for h in history.values() if h))
    t1 = time.perf_counter()
    mp = tiebreak_model_points(ds, obj_ids, preset.model_points, seed) if sch.uses_model_points else None
    voted = vote_bank(val, kps, reg, PipelineConfig(scheme=scheme), mp, fixed=tuple(range(M, K)), progress=progress)
    t2 = time.perf_counter()
    info = ds.models_info
    pts = tiebreak_model_points(ds, obj_ids, preset.model_points, seed)
    chosen = select_subsets(voted, pts, {o: float(info[o].diameter) for o in objs},
                            {o: bool(info[o].is_symmetric) for o in objs}, sel_cfg, obj_ids=objs, progress=progress,
                            baselines={f: bank.indices(f).tolist() for f in extra})
    t3 = time.perf_counter()
    return KeypointSet({o: bank.keypoints[o][chosen[o].indices] for o in obj_ids}, KIND, sch.vote_type, seed,
                       str(ds.root),
                       {"scheme": scheme, "bank": bank_cfg.to_json(), "bank_size": M, "fixed_columns": K - M,
                        "network": str(run_dir), "validation_segments": len(val), "baselines": list(extra),
                        "bank_train_s": train_s, "vote_s": t2 - t1, "select_s": t3 - t2,
                        **selection_params(bank.families, chosen, sel_cfg)})


def selected_sets(out: str | Path, ds: Any, trn: SegmentSet, val: SegmentSet, preset: BenchPreset,
                  obj_ids: list[int], scale: float, progress: bool = True,
                  timings: dict[str, float] | None = None, workers: int = 1,
                  sets: Mapping[tuple[str, str], Mapping[int, np.ndarray]] | None = None
                  ) -> dict[tuple[str, str], dict[int, np.ndarray]]:
    """{(scheme, "selected"): {obj_id: (K, 3) mm}} for every scheme of the preset when it uses the selected set
    (else {}); each cached in DIR/keypoints/<scheme>_selected.json and read back from there. workers > 1: the
    schemes still to select run in that many spawned processes (keygnet.bench.parallel's thread share each). sets:
    the run's other sets {(scheme, kind): {obj_id: (N, 3) mm}} (keygnet.bench.keypoints.keypoint_sets), where the
    preset's `select_baselines` are taken from."""
    if not uses_selected(preset):
        return {}
    layout = RunLayout(Path(out))
    layout.keypoints.mkdir(parents=True, exist_ok=True)
    todo = [s for s in preset.schemes if not layout.keypoint_file(s, KIND).is_file()]
    if workers > 1 and len(todo) > 1:
        import concurrent.futures as cf
        import multiprocessing as mp

        from ..procs import die_with_parent
        from .parallel import worker_threads

        threads = worker_threads(preset, workers)
        with cf.ProcessPoolExecutor(max_workers=min(int(workers), len(todo)), mp_context=mp.get_context("spawn"),
                                    initializer=die_with_parent) as pool:
            done = {s: pool.submit(_select_task, str(out), preset, s, threads, _baselines(preset, s, sets))
                    for s in todo}
            for s, f in done.items():
                seconds = f.result()  # raises the first failing scheme's error
                if timings is not None:
                    timings[f"{s}_{KIND}"] = seconds
        todo = []
    for scheme in todo:
        t0 = time.perf_counter()
        save_keypoints(layout.keypoint_file(scheme, KIND),
                       select_keypoints(out, ds, trn, val, preset, scheme, obj_ids, scale, progress,
                                        _baselines(preset, scheme, sets)))
        if timings is not None:
            timings[f"{scheme}_{KIND}"] = time.perf_counter() - t0
    return {(s, KIND): dict(load_keypoints(layout.keypoint_file(s, KIND), known_obj_ids=None).keypoints)
            for s in preset.schemes}


def _baselines(preset: BenchPreset, scheme: str, sets: Mapping[tuple[str, str], Mapping[int, np.ndarray]] | None
               ) -> dict[str, dict[int, np.ndarray]]:
    """{kind: {obj_id: (N, 3) mm}}: the scheme's sets of the preset's select_baselines, from the run's sets."""
    sets = sets or {}
    return {k: {int(o): np.asarray(v) for o, v in sets[(scheme, k)].items()} for k in preset.select_baselines
            if (scheme, k) in sets}


def _select_task(out: str, preset: BenchPreset, scheme: str, threads: int,
                 baselines: Mapping[str, Mapping[int, np.ndarray]] | None = None) -> float:
    """A worker's task: one scheme's selected set from the run's data on disk, written to DIR/keypoints/; its
    seconds."""
    from .. import jit
    from .data import split_data

    jit.set_threads(threads)
    t0 = time.perf_counter()
    _, ds, obj_ids, trn, val, scale = split_data(Path(out), preset.data, preset.val_fraction, progress=False)
    kp = select_keypoints(out, ds, trn, val, preset, scheme, obj_ids, scale, progress=False, baselines=baselines)
    save_keypoints(RunLayout(Path(out)).keypoint_file(scheme, KIND), kp)
    return time.perf_counter() - t0


def selection_costs(out: str | Path, schemes: Mapping[str, Any] | list[str]) -> dict[str, dict[str, float]]:
    """{scheme: {bank_train_s, vote_s, select_s}} of the selected sets a run wrote: the seconds of the bank network's
    training (its history, over resumes), of voting the bank on the validation split and of the search."""
    out_d: dict[str, dict[str, float]] = {}
    for scheme in schemes:
        path = RunLayout(Path(out)).keypoint_file(scheme, KIND)
        if path.is_file():
            p = load_keypoints(path, known_obj_ids=None).params
            out_d[scheme] = {k: float(p[k]) for k in ("bank_train_s", "vote_s", "select_s") if k in p}
    return out_d


def _keygnet_seconds(run: Path) -> float:
    """The training seconds of a KeyGNet run folder (the `seconds` column of its log.csv), 0 when absent."""
    import csv

    log = run / "log.csv"
    if not log.is_file():
        return 0.0
    with open(log, newline="") as f:
        return float(sum(float(r.get("seconds") or 0.0) for r in csv.DictReader(f)))


def cost_table(out: str | Path, preset: BenchPreset) -> list[dict[str, Any]]:
    """What each set of a run without a paired network cost, per scheme: {scheme, keypoints (the set's name),
    keypoints_s (making the set: KeyGNet's training, or the bank network + voting + search for the selected one),
    train_s (its networks and refiners, every mode and seed, less those copied from another set's folder: a SISO
    object whose keypoints another set shares), eval_s (voting, fitting, ICP and scoring of its units), total_s},
    and for the selected set `share_of` {set: its keypoints_s / that set's total_s}: what the bank and the selection
    add, against the bench time of each set it could replace."""
    from ..pose.regressor.storage import reused_networks
    from .keypoints import set_name

    out = Path(out)
    layout = RunLayout(out)
    rows: list[dict[str, Any]] = []
    costs = selection_costs(out, list(preset.schemes))
    for scheme in preset.schemes:
        srows = []
        for kind in preset.net_sets:
            name = set_name(scheme, kind)
            if kind == KIND:
                keypoints_s = float(sum(costs.get(scheme, {}).values()))
            elif kind in ("keygnet", "keygnet-tight"):
                keypoints_s = _keygnet_seconds(layout.keygnet_run(scheme, tight=kind == "keygnet-tight"))
            else:
                keypoints_s = 0.0
            train_s = 0.0
            for hist in layout.set_histories(scheme, name):  # networks copied from another set cost nothing here
                copied = reused_networks(hist.parent)
                train_s += float(sum(h[-1]["elapsed_s"] for n, h in read_json(hist).items() if h and n not in copied))
            eval_s = 0.0
            for unit in layout.set_units(scheme, name):
                icp = layout.unit_file(unit.stem, icp=True)
                rec = read_json(icp if icp.is_file() else unit)  # the ICP unit's time includes its base's
                eval_s += float(rec["rows"][0].get("eval_s") or 0.0)
            srows.append({"scheme": scheme, "keypoints": name, "keypoints_s": keypoints_s, "train_s": train_s,
                          "eval_s": eval_s, "total_s": keypoints_s + train_s + eval_s})
        sel = [r for r in srows if r["keypoints"] == KIND]
        for r in sel:
            r["share_of"] = {o["keypoints"]: r["keypoints_s"] / o["total_s"] for o in srows
                             if o is not r and o["total_s"] > 0}
        rows += srows
    return rows


def write_cost_table(out: str | Path, preset: BenchPreset) -> dict[str, Path]:
    """DIR/selection_cost.json and .md: `cost_table` as JSON and as a markdown table."""
    out = Path(out)
    rows = cost_table(out, preset)
    lines = ["# What each keypoint set cost (seconds)", "",
             "keypoints: making the set (KeyGNet's training; for `selected` the bank network, the voting of the "
             "bank on the validation split and the search); networks: its vote networks and refiners, every mode "
             "and seed; units: voting, fitting, ICP and scoring.", "",
             "| scheme | set | keypoints | networks | units | total | selection / set's total |",
             "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        share = ", ".join(f"{k} {100 * v:.0f} %" for k, v in r.get("share_of", {}).items()) or ""
        lines.append(f"| {r['scheme']} | {r['keypoints']} | {r['keypoints_s']:.0f} | {r['train_s']:.0f} | "
                     f"{r['eval_s']:.0f} | {r['total_s']:.0f} | {share} |")
    md = write_text_atomic(out / "selection_cost.md", "\n".join(lines) + "\n")
    return {"selection_cost.json": write_json(out / "selection_cost.json", rows), "selection_cost.md": md}
