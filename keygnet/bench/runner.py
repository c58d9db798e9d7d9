"""Run the benchmark: data, keypoint sets, oracle and trained vote networks per scheme x keypoint set x mode,
poses, BOP CSVs, scores; every finished unit is checkpointed in DIR/units/ so a killed run resumes.

A *unit* is one (test data, scheme, keypoint set, mode) evaluation; mode is "oracle" (GT votes + noise, no
network), "siso" (one vote network per object) or "mimo" (one for all objects). The networks of a unit train in
DIR/nets/<unit>/ (checkpoint per epoch, resumed); the unit's rows, training history and timings are written to
DIR/units/<unit>.json once it is scored, and a later run reads them instead of recomputing.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, NamedTuple

import numpy as np

from ..errors import ConfigError
from ..fileio import read_json, write_json
from ..segments import SegmentSet
from .data import split_data
from .keypoints import keypoint_sets, set_name
from .layout import RunLayout, unit_name
from .presets import BenchPreset
from .selected import selected_sets, uses_selected, write_cost_table

if TYPE_CHECKING:
    from ..bop.dataset import BopDataset

ROW_KEYS = ("scheme", "keypoints", "mode", "obj_id", "add_s", "add_s_auc", "ar", "kp_err_mm", "train_s")


@dataclass
class BenchResult:
    """The rows of results.json and where the outputs are."""

    out: Path
    rows: list[dict[str, Any]]
    paths: dict[str, Path] = field(default_factory=dict)
    computed: list[str] = field(default_factory=list)  # units computed in this call (the rest were read back)
    trained: list[str] = field(default_factory=list)  # units whose networks trained in this call
    missing: list[str] = field(default_factory=list)  # units not done yet (report_only: left out of the report)


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def score_rows(scores: Mapping[str, Any], poses, base: Mapping[str, Any], obj_ids: list[int],
               per_object_extra: Mapping[int, Mapping[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Rows (pooled "all" + one per object) from evaluate_bop19 scores and the PoseResults of the same estimates."""
    rows = []
    add = scores.get("add_s", {})
    kp = np.asarray(poses.kp_err_mm, float)
    px = np.asarray(poses.kp_err_px, float)
    oid = np.asarray(poses.obj_ids)

    def kp_mean(mask: np.ndarray, a: np.ndarray) -> float | None:
        v = a[mask]
        return _finite(np.nanmean(v)) if v.size and np.isfinite(v).any() else None

    allm = np.ones(len(oid), bool)
    rows.append({**base, "obj_id": "all", "add_s": _finite(add.get("recall_0.1d")),
                 "add_s_mean_over_objects": _finite(add.get("recall_0.1d_mean_over_objects")),
                 "add_s_auc": _finite(add.get("add_s_auc", {}).get("mean_over_objects")),
                 "ar": _finite(scores.get("ar")), "ar_vsd": _finite(scores.get("ar_vsd")),
                 "ar_mssd": _finite(scores.get("ar_mssd")), "ar_mspd": _finite(scores.get("ar_mspd")),
                 "kp_err_mm": kp_mean(allm, kp), "kp_err_px": kp_mean(allm, px),
                 "pose_found": _finite(np.mean(poses.ok)) if len(oid) else None, "segments": int(len(oid)),
                 "targets": int(scores.get("n_targets", 0))})
    per = scores.get("per_object", {})
    for o in obj_ids:
        v = per.get(str(o), per.get(o, {})) if isinstance(per, Mapping) else {}
        m = oid == o
        row = {**base, "obj_id": int(o), "add_s": _finite(v.get("add_s_recall_0.1d")),
               "add_s_auc": _finite(v.get("add_s_auc")), "ar": _finite(v.get("ar")),
               "ar_vsd": _finite(v.get("ar_vsd")), "ar_mssd": _finite(v.get("ar_mssd")),
               "ar_mspd": _finite(v.get("ar_mspd")), "kp_err_mm": kp_mean(m, kp), "kp_err_px": kp_mean(m, px),
               "pose_found": _finite(np.mean(poses.ok[m])) if m.any() else None, "segments": int(m.sum()),
               "targets": int(v.get("targets", 0))}
        if per_object_extra and o in per_object_extra:
            row.update(per_object_extra[o])
        rows.append(row)
    return rows


class Evaluation(NamedTuple):
    """A unit's poses (PoseResults), its BOP 19 + ADD(S) scores, (with a refiner) the first network's pooled ADD(S)
    recall before the refiner passes, and the test vote error of the votes the poses came from with its part shared
    by each segment's voters (`Scheme.vote_error_parts`; None for the oracle)."""

    poses: Any
    scores: dict[str, Any]
    add_s_stage1: float | None = None
    vote_error: Any = None


class _Recorded:
    """A VoteSource that keeps the last votes it predicted."""

    def __init__(self, source: Any):
        self.source, self.scheme, self.votes = source, source.scheme, None

    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray]) -> np.ndarray:
        self.votes = self.source.predict(segments, keypoints)
        return self.votes


def _score(ds, split: str, test: SegmentSet, poses, preset: BenchPreset, errors: tuple[str, ...]) -> dict[str, Any]:
    from ..metrics.bop_score import Bop19Config, evaluate_bop19

    objs = set(int(o) for o in test.object_ids)
    images = {(int(s), int(i)) for s, i in zip(test.scene_ids, test.im_ids)}
    targets = [t for t in ds.test_targets() if t.obj_id in objs and (t.scene_id, t.im_id) in images]
    return evaluate_bop19(ds, poses.estimates(), split=split, targets=targets, config=Bop19Config(errors=errors),
                          progress=False)


def _evaluate(ds, split: str, test: SegmentSet, kps: Mapping[int, np.ndarray], source, scheme: str,
              csv: Path, preset: BenchPreset, model_points, progress: bool, refine=None) -> Evaluation:
    """Poses of the test segments, their BOP CSV and the BOP 19 + ADD(S) scores (targets of the test objects).

    refine: a refiner (its `_RefinerVotes`); its `preset.refiner_iterations_of(scheme)` passes
    (keygnet.pose.iterative.refine_poses, with the flip search when `preset.refiner_flips`) start from the first
    poses."""
    from ..pose.pipeline import PipelineConfig, estimate_poses
    from ..pose.schemes import get_scheme
    from ..pose.vote_targets import gt_keypoints_camera, segment_points_camera

    pcfg = PipelineConfig(scheme=scheme)
    rec = _Recorded(source)
    poses = estimate_poses(test, kps, rec, pcfg, model_points=model_points, progress=progress)
    stage1 = None
    if refine is not None:
        from ..pose.iterative import refine_poses

        stage1 = _finite(_score(ds, split, test, poses, preset, ("mssd",)).get("add_s", {}).get("recall_0.1d"))
        rec = refine  # records the votes of each pass; the last pass' remain
        poses = refine_poses(test, kps, refine, poses, pcfg, model_points, preset.refiner_iterations_of(scheme),
                             flips=preset.refiner_flips)
    poses.write_bop_csv(csv)
    sch = get_scheme(scheme)
    parts = None if not len(test) else \
        sch.vote_error_parts(rec.votes, sch.gt_votes(segment_points_camera(test), gt_keypoints_camera(test, kps), test.K))
    return Evaluation(poses, _score(ds, split, test, poses, preset, tuple(preset.eval_errors)), stage1, parts)


def _icp_evaluate(ds, split: str, test: SegmentSet, poses, models: Mapping[int, np.ndarray], csv: Path,
                  preset: BenchPreset):
    """The poses refined by point-to-plane ICP (keygnet.pose.pipeline.icp_refined, default RefineConfig), their BOP
    CSV and scores."""
    from ..pose.pipeline import icp_refined

    out = icp_refined(test, poses, models)
    out.write_bop_csv(csv)
    return out, _score(ds, split, test, out, preset, tuple(preset.eval_errors))


def _history_times(history: Mapping[str, list[dict]], target: float) -> dict[str, Any]:
    """Training seconds (final elapsed), and seconds to the target validation error, per network."""
    from ..pose.regressor import time_to_error

    out = {}
    for name, h in history.items():
        hit = time_to_error(h, target)
        out[name] = {"train_s": float(h[-1]["elapsed_s"]) if h else 0.0,
                     "steps": int(h[-1]["step"]) if h else 0,
                     "val_err": _finite(h[-1].get("val_err")) if h else None,
                     "time_to_error_s": None if hit is None else float(hit["elapsed_s"]),
                     "steps_to_error": None if hit is None else int(hit["step"])}
    return out


@dataclass(frozen=True)
class BenchUnit:
    """One evaluation: scheme, keypoint-set kind, mode (oracle / siso / mimo); for networks the design (paired: the
    set's slice of a network that votes for every set of net_sets; dedicated: its own network; confirm: its own
    network with the preset's confirm_regressor) and the training seed."""

    scheme: str
    kind: str
    mode: str
    design: str | None = None
    seed: int | None = None

    @property
    def keypoints_name(self) -> str:
        """The set's name in the rows (bbox, fps, keygnet, ...; "<name>/dedicated" for the confirming networks)."""
        name = set_name(self.scheme, self.kind)
        return f"{name}/dedicated" if self.design == "confirm" else name

    def name(self, test: str) -> str:
        """File-safe unit id: synth__offset__fps__mimo (oracle), synth__offset__fps__mimo__paired__t0 (networks)."""
        base = unit_name(test, self.scheme, set_name(self.scheme, self.kind), self.mode)
        return base if self.mode == "oracle" else f"{base}__{self.design}__t{self.seed}"


class _SetVotes:
    """The votes of one keypoint set: a slice of a (paired) regressor's keypoints, predicted once per test set."""

    def __init__(self, net: "_Network", keypoints: slice, test: str):
        self.net, self.keypoints, self.test = net, keypoints, test
        self.scheme = net.regressor.scheme

    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray] | None = None) -> np.ndarray:
        if self.test not in self.net.votes:
            self.net.votes[self.test] = self.net.regressor.predict(segments)
        return self.net.votes[self.test][:, self.keypoints]


@dataclass
class _Network:
    """A trained (or loaded) regressor, its history, where each keypoint set's votes are in its outputs, and its votes
    per test set (predicted once, sliced per set)."""

    regressor: Any
    history: dict[str, list]
    slices: dict[str, slice]
    run_dir: Path
    trained_now: bool
    votes: dict[str, np.ndarray] = field(default_factory=dict)
    refiner: Any = None  # a refiner VoteRegressor (frame "pose") for the same keypoints, or None

    def source(self, unit: BenchUnit, test: str) -> _SetVotes:
        return _SetVotes(self, self.slices[unit.kind], test)

    def refiner_source(self, unit: BenchUnit) -> _RefinerVotes:
        """The refiner's votes of the unit's set (a refiner for keygnet.pose.iterative.refine_poses)."""
        return _RefinerVotes(self.refiner, self.slices[unit.kind])


class _RefinerVotes:
    """A refiner's votes of one keypoint set (a slice of its keypoints) in given pose hypotheses (S, 3, 3); keeps the
    votes of its last call."""

    def __init__(self, refiner: Any, keypoints: slice):
        self.refiner, self.keypoints = refiner, keypoints
        self.scheme, self.config, self.votes = refiner.scheme, refiner.config, None

    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray] | None = None,
                frames: np.ndarray | None = None) -> np.ndarray:
        self.votes = self.refiner.predict(segments, frames=frames)[:, self.keypoints]
        return self.votes


class _Networks:
    """The vote networks of a run, trained (or read back from DIR/nets/) on first use and kept for the next units."""

    def __init__(self, preset: BenchPreset, trn: SegmentSet, val: SegmentSet, sets, centres, scale: float,
                 obj_ids: list[int], layout: RunLayout, progress: bool):
        self.preset, self.trn, self.val, self.sets, self.centres = preset, trn, val, sets, centres
        self.scale, self.obj_ids, self.layout, self.progress = scale, obj_ids, layout, progress
        self.cache: dict[tuple, _Network] = {}

    def get(self, u: BenchUnit) -> _Network:
        from ..pose.vote_targets import scheme_keypoints

        kinds = tuple(self.preset.net_sets) if u.design == "paired" else (u.kind,)
        key = (u.scheme, u.mode, u.design, u.seed, kinds)
        if key in self.cache:
            return self.cache[key]
        parts = [scheme_keypoints(self.sets[(u.scheme, kind)], self.centres, u.scheme) for kind in kinds]
        kps = {o: np.concatenate([p[o] for p in parts], 0) for o in parts[0]}
        slices, start = {}, 0
        for kind, p in zip(kinds, parts):
            n = len(next(iter(p.values())))
            slices[kind] = slice(start, start + n)
            start += n
        label = "paired" if u.design == "paired" else set_name(u.scheme, u.kind)
        run_dir = self.layout.network_dir(u.scheme, label, u.mode, u.design, u.seed)
        over = self.preset.confirm_regressor if u.design == "confirm" else None
        cfg = self.preset.regressor_config(u.scheme, u.mode, start, self.scale, u.seed, over)
        # a set's own networks: another set's network of the same design, mode and seed is the same network where
        # the two sets' keypoints agree (a SISO object whose selected keypoints are the heuristic's): copied, not
        # retrained (train_regressor checks settings, data and keypoints before it copies)
        others = [] if u.design == "paired" else \
            [self.layout.network_dir(u.scheme, set_name(u.scheme, k), u.mode, u.design, u.seed)
             for k in self.preset.net_sets if k != u.kind]
        reg, history, now = self._trained(run_dir, kps, cfg, others)
        net = _Network(reg, history, slices, run_dir, now)
        if self.preset.refiner is not None:
            rcfg = self.preset.regressor_config(u.scheme, u.mode, start, self.scale, u.seed,
                                                {**(over or {}), **self.preset.refiner, "frame": "pose"})
            net.refiner, _, rnow = self._trained(RunLayout.refiner_dir(run_dir), kps, rcfg,
                                                 [RunLayout.refiner_dir(d) for d in others])
            net.trained_now = net.trained_now or rnow
        self.cache = {key: net}  # one network in memory at a time: units of a network are consecutive
        return net

    def _trained(self, run_dir: Path, kps: Mapping[int, np.ndarray], cfg, reuse: list[Path]
                 ) -> tuple[Any, dict[str, list], bool]:
        """The regressor of run_dir: read back when finished, else trained (resumed; networks that a folder of
        `reuse` holds finished are copied); and whether it trained now."""
        from ..pose.regressor import VoteRegressor, train_regressor

        if (run_dir / "regressor.pt").is_file() and (run_dir / "history.json").is_file():
            return VoteRegressor.load(run_dir / "regressor.pt", device=cfg.device), \
                read_json(run_dir / "history.json"), False
        res = train_regressor(self.trn, kps, cfg, out_dir=run_dir, val=self.val, resume=True, progress=self.progress,
                              obj_ids=self.obj_ids, reuse=reuse)
        write_json(run_dir / "history.json", res.history)
        return res.regressor, res.history, True


def _instances(scores: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The per-target ADD(S) outcomes of a unit (keygnet.metrics.bop_score.add_s_outcomes)."""
    from ..metrics.bop_score import add_s_outcomes

    return add_s_outcomes(scores)


def pooled_rows(records: list[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """results.json rows: each (test, scheme, keypoints, mode) pooled over its training seeds (keygnet.bench.stats
    .pool_all: means over seeds, `seeds`, `add_s_ci95`, and the `all_nosym` row); a pooled row keeps no seed and no
    network name of its own."""
    from .stats import pool_all

    rows = pool_all(records)
    for r in rows:
        r.pop("network", None)
    return rows


def bench_contrasts(records: list[Mapping[str, Any]], preset: BenchPreset) -> list[dict[str, Any]]:
    """contrasts.json rows: per test and scheme, every set against the heuristic in each mode (b − a), the selected
    set (when the preset has it) against every learned set too, each set's SISO − MIMO gap, and how each learned set
    changes that gap (paired over the instances and training seeds both sides have); the confirming dedicated
    networks ("<set>/dedicated") and the ICP-refined poses ("<set>+icp") against their own heuristic."""
    from .stats import ContrastSpec, contrasts, gap_contrasts

    out: list[dict[str, Any]] = []
    kinds = list(dict.fromkeys([*preset.net_sets, *preset.oracle_sets]))
    for scheme in preset.schemes:
        recs = [r for r in records if r["rows"][0]["scheme"] == scheme]
        for suffix in ("", "/dedicated", "+icp", "/dedicated+icp"):
            names = [set_name(scheme, k) + suffix for k in kinds]
            heur, learned = names[0], names[1:]
            pairs: list = [(heur, n) for n in learned]
            if "selected" in kinds:  # the selected set is judged against every set it could replace
                sel = names[kinds.index("selected")]
                pairs += [(n, sel) for n in learned if n != sel]
            pairs += [ContrastSpec(n, n, "mimo", "siso") for n in names]
            out += contrasts(recs, pairs)
            out += gap_contrasts(recs, [(heur, n) for n in learned])
    return out


def _field_defaults() -> dict[str, Any]:
    """BenchPreset's fields that have defaults, with them (make them JSON with a json round trip)."""
    from dataclasses import MISSING, fields

    out: dict[str, Any] = {}
    for f in fields(BenchPreset):
        if f.default is not MISSING:
            out[f.name] = f.default
        elif f.default_factory is not MISSING:
            out[f.name] = f.default_factory()
    return out


def _check_preset(out: Path, preset: BenchPreset, resume: bool) -> None:
    """Record the preset in OUT/preset.json; a resumed run must use the same settings (the schemes and the training
    seeds may differ: every unit is one scheme's and one seed's, so a run grows by schemes or seeds without touching
    what it holds, and reports the units of the seeds it is given)."""
    path = out / "preset.json"
    mine = preset.to_json()
    if path.is_file():
        if not resume:
            raise ConfigError(f"{out} already holds a benchmark run: resume it (the default) or choose another --out")
        old = read_json(path)
        runtime = ("schemes", "device", "num_threads", "seeds")
        mine = json.loads(json.dumps(mine))
        # a field the recorded preset predates matches when it has its default (the run could not have used it)
        defaults = json.loads(json.dumps(_field_defaults()))
        old = {**{k: v for k, v in defaults.items() if k not in old and mine.get(k) == v}, **old}
        a = {k: v for k, v in old.items() if k not in runtime}
        b = {k: v for k, v in mine.items() if k not in runtime}
        if a != b:
            raise ConfigError(f"{path}: this run's preset differs from the one the directory was made with "
                              f"(preset {old.get('name')!r}, seed {old.get('data', {}).get('seed')}); use another --out")
    write_json(path, mine)


def run_bench(out: str | Path, preset: BenchPreset, resume: bool = True, progress: bool = True,
              workers: int = 1, group: tuple[str, str, int | None] | None = None,
              report_only: bool = False) -> BenchResult:
    """Run (or resume) the benchmark of a preset into OUT; write results.json, results.md and the plots.

    report_only: compute nothing; report the units OUT already holds (a run still going, or stopped), the report
    marked PARTIAL where some are missing (BenchResult.missing). OUT must hold the preset's run and its keypoint sets.

    workers: processes for the data generation and, after the data and the keypoint sets, for the units: each
    (scheme, mode, training seed) group of units runs in its own process (keygnet.bench.parallel; same files as one
    process). group: only this (scheme, mode, seed)'s units (seed None: the oracle's), and no results or report (a
    worker's task)."""
    from tqdm import tqdm

    from ..bop.dataset import BopDataset
    from ..pose.oracle import OracleConfig, OracleVotes
    from ..pose.pipeline import icp_model_points, tiebreak_model_points
    from ..pose.schemes import SCHEMES
    from ..pose.vote_targets import model_centres, scheme_keypoints
    from .report import write_contrasts, write_report

    out = Path(out)
    if report_only:
        _check_reportable(out, preset)
    out.mkdir(parents=True, exist_ok=True)
    _check_preset(out, preset, resume or report_only)
    if preset.num_threads > 0:
        import torch

        torch.set_num_threads(preset.num_threads)
    t_start = time.perf_counter()
    data, ds, obj_ids, trn, val, scale = split_data(out, preset.data, preset.val_fraction, workers, progress)
    timings: dict[str, float] = {}
    sets = keypoint_sets(out, ds, data.train, preset, progress=progress, timings=timings)
    centres = model_centres(ds.models_info)
    seed = preset.data.seed
    sets.update(selected_sets(out, ds, trn, val, preset, obj_ids, scale, progress=progress, timings=timings,
                              workers=workers if group is None else 1, sets=sets))
    mp = tiebreak_model_points(ds, obj_ids, preset.model_points, seed)
    tds = ds if data.test_root is None else BopDataset(data.test_dataset_root)
    tests: list[tuple[str, Any, str, SegmentSet, Any]] = [("synth", tds, "test", data.test, mp)]
    if preset.real_lmo:
        real = prepare_real_lmo(out, preset, progress=progress)
        if real is not None:
            rds, rseg = real
            rseg = rseg.subset(np.flatnonzero(np.isin(rseg.obj_ids, obj_ids)))
            if len(rseg):
                tests.append(("real", rds, "test", rseg, tiebreak_model_points(rds, sorted(rseg.object_ids),
                                                                                 preset.model_points, seed)))

    # cheap oracle units first, then the networks (offset, the scheme that learns most on a CPU, first; the others in
    # registry order), so that a run stopped early already holds the most informative rows
    units = [BenchUnit(scheme, kind, "oracle") for scheme in preset.schemes for kind in preset.oracle_sets]
    main_design = "paired" if preset.paired else "dedicated"
    for scheme in sorted(preset.schemes, key=lambda s: (s != "offset", list(SCHEMES).index(s))):
        for mode in preset.modes:
            for tseed in preset.seeds:
                units += [BenchUnit(scheme, kind, mode, main_design, tseed) for kind in preset.net_sets]
                if (scheme, mode) in preset.confirm:
                    units += [BenchUnit(scheme, kind, mode, "confirm", tseed) for kind in preset.confirm_sets]
    layout = RunLayout(out)
    layout.make_dirs()
    records: list[dict[str, Any]] = []
    computed: list[str] = []
    trained: list[str] = []
    missing: list[str] = []
    if group is not None:
        units = [u for u in units if (u.scheme, u.mode, u.seed) == tuple(group)]
    elif workers > 1 and not report_only:
        from .parallel import run_groups

        paths = [(u, layout.unit_file(u.name(t[0]))) for u in units for t in tests]
        todo = [(u, p) for u, p in paths if not p.is_file()]  # not `missing`: that is what is still absent after
        groups = list(dict.fromkeys((u.scheme, u.mode, u.seed) for u, _ in todo))
        if len(groups) > 1:
            computed, trained = run_groups(run_group, out, preset, groups, workers, [p for _, p in todo],
                                           progress)
    oracle_cfg = OracleConfig(preset.oracle_noise_mm, preset.oracle_noise_per_100mm, preset.oracle_outliers, seed,
                              preset.oracle_shared)
    networks = _Networks(preset, trn, val, sets, centres, scale, obj_ids, layout, progress)
    icp_models = {test: icp_model_points(tds, sorted(int(o) for o in tseg.object_ids), preset.model_points, seed)
                  for test, tds, _, tseg, _ in tests} if preset.icp else {}
    bar = tqdm(total=len(units) * len(tests), desc="benchmark units", unit="unit", disable=not progress)
    for u in units:
        kp_name = u.keypoints_name
        kps = scheme_keypoints(sets[(u.scheme, u.kind)], centres, u.scheme)
        k = len(next(iter(kps.values())))
        for test, tds, split, tseg, tmp in tests:
            name = u.name(test)
            path = layout.unit_file(name)
            icp_path = layout.unit_file(name, icp=True)
            with_icp = preset.icp and u.mode != "oracle"
            bar.set_postfix_str(name)
            if path.is_file() and (not with_icp or icp_path.is_file()):
                records.append(read_json(path))
                if with_icp:
                    records.append(read_json(icp_path))
                bar.update(1)
                continue
            if report_only:
                missing.append(name)
                bar.update(1)
                continue
            extra: dict[int, dict[str, Any]] = {}
            # the kind names the set's family; the confirming networks' and the ICP rows' kinds carry their suffix,
            # so that a contrast between kinds never pairs rows of different designs or refinements
            kind = f"{u.kind}/dedicated" if u.design == "confirm" else u.kind
            base: dict[str, Any] = {"scheme": u.scheme, "keypoints": kp_name, "kind": kind, "mode": u.mode,
                                    "test": test, "num_keypoints": k, "design": u.design, "seed": u.seed,
                                    "train_s": 0.0 if u.mode == "oracle" else None, "time_to_error_s": None}
            history: dict[str, list] = {}
            if u.mode == "oracle":
                source = OracleVotes(u.scheme, oracle_cfg)
            else:
                net = networks.get(u)
                if net.trained_now and net.run_dir.name not in trained:
                    trained.append(net.run_dir.name)
                history = net.history
                source = net.source(u, test)
                times = _history_times(history, preset.target_error_of(u.scheme))
                tt = [v["time_to_error_s"] for v in times.values()]
                val_errs = [v["val_err"] for v in times.values() if v["val_err"] is not None]
                base.update(train_s=float(sum(v["train_s"] for v in times.values())),
                            steps=int(sum(v["steps"] for v in times.values())),
                            # a paired network's validation error is over every set's keypoints: no time to error
                            time_to_error_s=None if u.design == "paired" or any(t is None for t in tt)
                            else float(sum(tt)),
                            target_error=preset.target_error_of(u.scheme),
                            val_err=None if u.design == "paired" or not val_errs else _finite(np.mean(val_errs)),
                            network=net.run_dir.name)
                if u.mode == "siso":
                    for o in obj_ids:
                        v = times.get(f"obj_{o:06d}")
                        if v:
                            extra[o] = {"train_s": v["train_s"], "steps": v["steps"],
                                        "time_to_error_s": None if u.design == "paired" else v["time_to_error_s"],
                                        "val_err": None if u.design == "paired" else v["val_err"]}
            t0 = time.perf_counter()
            refine = None if u.mode == "oracle" or net.refiner is None else net.refiner_source(u)
            poses, scores, stage1, parts = _evaluate(tds, split, tseg, kps, source, u.scheme,
                                                     layout.estimate_file(name), preset, tmp, progress=False,
                                                     refine=refine)
            base["eval_s"] = time.perf_counter() - t0
            if u.mode != "oracle" and parts is not None:  # the test votes' error and its part shared by a segment
                base.update(test_vote_err=parts.total, test_vote_shared=parts.shared)
            urows = score_rows(scores, poses, base, sorted(int(o) for o in tseg.object_ids), extra)
            if refine is not None:  # the pooled row: the first network's ADD(S) before the refiner's passes
                urows[0]["add_s_stage1"] = stage1
            rec = {"unit": name, "seed": u.seed, "rows": urows, "instances": _instances(scores),
                   "history": history if u.design != "paired" else {}, "scores_ar": scores.get("ar")}
            if with_icp:  # the same poses refined by point-to-plane ICP on the segment's depth: their own rows
                t0 = time.perf_counter()
                ipo, isc = _icp_evaluate(tds, split, tseg, poses, icp_models[test],
                                         layout.estimate_file(name, icp=True), preset)
                ib = {**base, "keypoints": f"{kp_name}+icp", "kind": f"{kind}+icp", "refinement": "icp",
                      "eval_s": base["eval_s"] + time.perf_counter() - t0}
                irec = {"unit": f"{name}__icp", "seed": u.seed, "instances": _instances(isc), "history": {},
                        "rows": score_rows(isc, ipo, ib, sorted(int(o) for o in tseg.object_ids), extra),
                        "scores_ar": isc.get("ar")}
                write_json(icp_path, irec)
            write_json(path, rec)  # after the ICP unit: a unit file means both are done
            records.append(rec)
            computed.append(name)
            if with_icp:
                records.append(irec)
                computed.append(f"{name}__icp")
            bar.update(1)
    bar.close()
    if group is not None:
        return BenchResult(out, [], computed=computed, trained=trained)
    timings["total_s"] = time.perf_counter() - t_start
    from .convergence import add_relative_times

    add_relative_times(records, trn, val, {(s, set_name(s, kind)): scheme_keypoints(v, centres, s)
                                           for (s, kind), v in sets.items()})
    rows = pooled_rows(records)
    result = BenchResult(out, rows, computed=computed, trained=trained, missing=missing)
    write_json(out / "results.json", rows)
    result.paths["results.json"] = out / "results.json"
    con = bench_contrasts(records, preset)
    result.paths["contrasts.json"] = write_contrasts(out, con)
    result.paths.update(write_report(out, rows, preset, units_dir=layout.units, contrasts=con,
                                     partial=bool(missing)))
    if uses_selected(preset) and not preset.paired:
        result.paths.update(write_cost_table(out, preset))
    log = out / "runs.jsonl"
    with open(log, "a") as f:
        f.write(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "computed": computed, "trained": trained,
                            "timings": timings}) + "\n")
    return result


def _check_reportable(out: Path, preset: BenchPreset) -> None:
    """A folder `report_only` can report: a run of this preset with every keypoint set made (nothing to compute)."""
    from .keypoints import set_name

    if not (out / "preset.json").is_file():
        raise ConfigError(f"{out}: no benchmark run to report (no preset.json); run `keygnet bench` into it first")
    layout = RunLayout(out)
    absent = [f"{s}_{set_name(s, k)}" for s in preset.schemes for k in preset.used_kinds
              if not layout.keypoint_file(s, set_name(s, k)).is_file()]
    if absent:
        raise ConfigError(f"{out}: the run has not made its keypoint sets {absent} yet; nothing to report")


def run_group(out: str, preset: BenchPreset, group: tuple[str, str, int | None], threads: int
              ) -> tuple[list[str], list[str]]:
    """A worker's task (keygnet.bench.parallel): the group's units, resumed like any run, no report; returns (units
    computed, networks trained)."""
    from .. import jit

    jit.set_threads(threads)
    res = run_bench(out, preset, resume=True, progress=False, group=group)
    return res.computed, res.trained


class RealLmo(NamedTuple):
    """The real LM-O sample frame as extra test data.

    dataset: a BopDataset over OUT/real_lmo, a writable copy of the sample with derived masks
    segments: its test segments (SegmentSet: object frame, mm), cached in OUT/segments_real_lmo.npz
    """

    dataset: BopDataset
    segments: SegmentSet


def prepare_real_lmo(out: Path, preset: BenchPreset, progress: bool = True) -> RealLmo:
    """The real LM-O sample frame as extra test data: a writable copy with derived masks and its segments."""
    import shutil

    from ..bop.dataset import BopDataset
    from ..bop.masks import derive_masks
    from ..bop.synth import default_lmo_root
    from ..segments import SegmentConfig, extract_segments

    src = default_lmo_root()
    if src is None:
        raise ConfigError("the real LM-O frame is not in this install (keygnet/data/lmo-sample is missing): set "
                          "KEYGNET_LMO_SAMPLE to an lmo-sample folder, or use a preset with real_lmo=False")
    root = out / "real_lmo"
    seg_path = out / "segments_real_lmo.npz"
    if not (root / "test").is_dir():
        tmp = out / "real_lmo.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        shutil.copytree(src, tmp)
        tmp.rename(root)
    ds = BopDataset(root)
    if seg_path.is_file():
        return RealLmo(ds, SegmentSet.load(seg_path))
    derive_masks(root, "test", progress=progress)
    cfg = SegmentConfig(num_points=preset.data.points, min_visible=preset.data.min_visible, seed=preset.data.seed)
    seg = extract_segments(root, "test", cfg, out=seg_path, progress=progress)
    return RealLmo(ds, seg)
