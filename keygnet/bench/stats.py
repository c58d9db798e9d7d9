"""Intervals for the benchmark's ADD(S): a hierarchical bootstrap over training seeds and test instances, paired
contrasts between units, and the rows that pool the training seeds of a unit.

The data are ADD(S) outcomes: for each training seed s and each valid GT test instance i, ok[s, i] is 1 when the
estimate matched to i has ADD(S) < 0.1 d (keygnet.metrics.bop_score.add_s_outcomes), 0 otherwise. The statistic
is the mean over seeds and instances (the pooled ADD(S) recall, a fraction). One bootstrap replicate draws S seeds
with replacement and N instances with replacement, the same instances for every seed drawn, and takes the mean of
the (S, N) sub-table so drawn; with one seed only the instances are resampled. The interval is the percentile
interval: the (1 - level) / 2 and (1 + level) / 2 quantiles (numpy's linear interpolation) of the replicates.
A paired contrast of units a and b (same test instances, same training seeds) resamples the same seeds and
instances for both and takes the quantiles of mean(b) - mean(a).

Every function here is deterministic for its `seed`: same seed, same numbers.
"""

from __future__ import annotations

import itertools
import math
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from ..errors import ConfigError, DataError

#: the fields that name a unit (its rows carry them; test defaults to "synth")
UNIT_FIELDS = ("test", "scheme", "keypoints", "mode")
#: obj_id of the pooled row over the objects scored with ADD (not ADI)
NOSYM = "all_nosym"
#: replicates drawn per block (fixed: the draws, hence the intervals, do not depend on memory or machine)
_BLOCK = 256


class CI(NamedTuple):
    """A statistic and its bootstrap interval (fractions for ADD(S))."""

    mean: float  # the statistic on the data themselves
    low: float  # lower bound of the percentile interval
    high: float  # upper bound


class ContrastSpec(NamedTuple):
    """Which units a contrast compares: b minus a.

    a, b: a keypoint-set name (e.g. "fps") or a keypoint-set kind (e.g. "heuristic", "keygnet") of each side;
    mode_a, mode_b: the mode of each side; both None: every mode, the same mode on both sides (a keypoint
    contrast); both given: those modes (e.g. mode_a="mimo", mode_b="siso", a == b: the SISO - MIMO gap of a set).
    """

    a: str
    b: str
    mode_a: str | None = None
    mode_b: str | None = None


def _matrix(ok: Any, name: str = "ok") -> np.ndarray:
    """ok as a float (seeds, instances) array; 1-D input is one seed."""
    a = np.asarray(ok, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name}: expected a non-empty (seeds, instances) array, got shape {np.shape(ok)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: holds NaN or inf")
    return a


def _check(n_boot: int, level: float) -> None:
    if int(n_boot) != n_boot or n_boot < 1:
        raise ConfigError(f"n_boot = {n_boot!r}: must be an integer >= 1")
    if not 0.0 < float(level) < 1.0:
        raise ConfigError(f"level = {level!r}: must lie in (0, 1)")


def _replicates(tables: Sequence[np.ndarray], n_boot: int, seed: int) -> np.ndarray:
    """Hierarchical bootstrap means of tables of one shape (S, N), all under the same draws: (n_boot, len(tables)).

    Replicate r draws seed counts c_s (S,) and instance counts c_i (N,) (multinomial, from indices drawn with
    replacement) and gives c_s @ table @ c_i / (S N), the mean of the resampled sub-table."""
    S, N = tables[0].shape
    rng = np.random.default_rng(seed)
    blocks = -(-n_boot // _BLOCK)
    out = np.empty((blocks * _BLOCK, len(tables)))
    c = _BLOCK  # whole blocks are drawn, so the first replicates do not depend on n_boot
    rows = np.arange(c)[:, None]
    for start in range(0, blocks * _BLOCK, _BLOCK):
        si = rng.integers(0, S, size=(c, S))
        ii = rng.integers(0, N, size=(c, N))
        cs = np.bincount((rows * S + si).ravel(), minlength=c * S).reshape(c, S).astype(np.float64)
        ci = np.bincount((rows * N + ii).ravel(), minlength=c * N).reshape(c, N).astype(np.float64)
        for k, t in enumerate(tables):
            per_seed = ci @ t.T  # (c, S): each seed's resampled instance sum
            out[start:start + c, k] = (cs * per_seed).sum(axis=1) / (S * N)
    return out[:n_boot]


def bootstrap_means(ok: Any, n_boot: int = 2000, seed: int = 0) -> np.ndarray:
    """The bootstrap replicates of mean(ok): (n_boot,) from ok (seeds, instances) (1-D: one seed).

    Seeds and instances are resampled with replacement, the same instances for every seed drawn."""
    _check(n_boot, 0.5)
    return _replicates([_matrix(ok)], int(n_boot), seed)[:, 0]


def _interval(mean: float, reps: np.ndarray, level: float) -> CI:
    lo, hi = np.quantile(reps, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return CI(float(mean), float(lo), float(hi))


def bootstrap_ci(ok: Any, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> CI:
    """Mean of ok and its hierarchical-bootstrap percentile interval.

    ok: (seeds, instances) of 0/1 outcomes (or floats); a 1-D array is one seed, whose instances alone are
    resampled. Replicates resample seeds with replacement and instances with replacement (the same instances for
    every seed drawn); the interval is the percentile interval of their means at `level`.
    """
    _check(n_boot, level)
    a = _matrix(ok)
    return _interval(a.mean(), _replicates([a], int(n_boot), seed)[:, 0], level)


def paired_ci(ok_a: Any, ok_b: Any, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> CI:
    """mean(ok_b) - mean(ok_a) and its paired hierarchical-bootstrap percentile interval.

    ok_a, ok_b: (seeds, instances), the same seeds and instances in the same order (a paired design); each
    replicate resamples the same seeds and instances for both and takes the difference of the means.
    """
    _check(n_boot, level)
    a, b = _matrix(ok_a, "ok_a"), _matrix(ok_b, "ok_b")
    if a.shape != b.shape:
        raise ValueError(f"paired_ci: ok_a has shape {a.shape}, ok_b {b.shape}; a paired contrast needs the same "
                         "seeds and instances")
    reps = _replicates([a, b], int(n_boot), seed)
    return _interval(b.mean() - a.mean(), reps[:, 1] - reps[:, 0], level)


# ------------------------------------------------------------------ unit records


def unit_key(record: Mapping[str, Any]) -> tuple[str, str, str, str]:
    """(test, scheme, keypoints, mode) of a unit record, read from its pooled row ("all", else the first)."""
    rows = record.get("rows") or []
    if not rows:
        raise DataError(None, f"unit {record.get('unit', '?')}: no rows")
    row = next((r for r in rows if r.get("obj_id") == "all"), rows[0])
    return (str(row.get("test", "synth")), str(row["scheme"]), str(row["keypoints"]), str(row["mode"]))


def _name(record: Mapping[str, Any]) -> str:
    return str(record.get("unit") or "__".join(unit_key(record)))


class Outcomes(NamedTuple):
    """The ADD(S) outcomes of one or more seeds of a unit, as a table.

    seeds: (S,) the training seeds; keys: (N,) (scene_id, im_id, obj_id, gt_id) of each instance, sorted;
    ok: (S, N) float 0/1; obj_ids: (N,) int; symmetric: (N,) bool (ADI used)."""

    seeds: list[Any]
    keys: list[tuple[int, int, int, int]]
    ok: np.ndarray
    obj_ids: np.ndarray
    symmetric: np.ndarray


def _instances(record: Mapping[str, Any]) -> dict[tuple[int, int, int, int], tuple[float, int, bool]]:
    inst = record.get("instances")
    if inst is None:
        raise DataError(None, f"unit {_name(record)} (seed {record.get('seed')}): no ADD(S) instances "
                              "(the record's `instances`, from keygnet.metrics.bop_score.add_s_outcomes)")
    out = {}
    for r in inst:
        k = (int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), int(r["gt_id"]))
        if k in out:
            raise DataError(None, f"unit {_name(record)} (seed {record.get('seed')}): instance {k} twice")
        out[k] = (1.0 if r["ok"] else 0.0, int(r["obj_id"]), bool(r["symmetric"]))
    return out


def _by_seed(records: Sequence[Mapping[str, Any]]) -> dict[Any, Mapping[str, Any]]:
    out: dict[Any, Mapping[str, Any]] = {}
    for r in records:
        s = r.get("seed")
        if s in out:
            raise DataError(None, f"unit {_name(r)}: seed {s} given twice")
        out[s] = r
    return out


def _table(by_seed: Mapping[Any, Mapping[str, Any]], seeds: Sequence[Any],
           keys: Sequence[tuple[int, int, int, int]]) -> Outcomes:
    inst = {s: _instances(by_seed[s]) for s in seeds}
    ok = np.array([[inst[s][k][0] for k in keys] for s in seeds], np.float64).reshape(len(seeds), len(keys))
    first = inst[seeds[0]]
    return Outcomes(list(seeds), list(keys), ok, np.array([first[k][1] for k in keys], np.int64),
                    np.array([first[k][2] for k in keys], bool))


def outcome_table(unit_records: Sequence[Mapping[str, Any]]) -> Outcomes:
    """The outcomes of the seeds of one unit; every seed must hold the same instances (same test data)."""
    by_seed = _by_seed(unit_records)
    seeds = sorted(by_seed, key=lambda s: (s is None, s))
    sets = {s: set(_instances(by_seed[s])) for s in seeds}
    keys = sorted(sets[seeds[0]])
    for s in seeds[1:]:
        if sets[s] != sets[seeds[0]]:
            raise DataError(None, f"unit {_name(by_seed[s])}: seed {s} holds {len(sets[s])} instances, seed "
                                  f"{seeds[0]} {len(sets[seeds[0]])}, not the same ones (the test data must not "
                                  "change with the training seed)")
    return _table(by_seed, seeds, keys)


def _numeric(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _mean_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One row from the same row of several seeds: numbers averaged (None ignored; equal values kept as they are),
    other values kept where all seeds agree, else None."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    out: dict[str, Any] = {}
    for k in keys:
        vals = [r.get(k) for r in rows]
        known = [v for v in vals if v is not None]
        if known and all(v == known[0] for v in known):
            out[k] = known[0]
        elif known and all(_numeric(v) for v in known):
            f = [float(v) for v in known]
            out[k] = float(np.mean(f)) if all(math.isfinite(x) for x in f) else None
        else:
            out[k] = None
    return out


def _weighted(rows: Sequence[Mapping[str, Any]], key: str, weight: str) -> float | None:
    pairs = [(float(r[key]), float(r.get(weight) or 0)) for r in rows if r.get(key) is not None]
    w = sum(p[1] for p in pairs)
    return sum(v * x for v, x in pairs) / w if pairs and w > 0 else None


def _ci_list(ok: np.ndarray, n_boot: int, seed: int, level: float) -> list[float] | None:
    if ok.shape[1] == 0:
        return None
    c = bootstrap_ci(ok, n_boot, seed, level)
    return [c.low, c.high]


def pool_seeds(unit_records: Sequence[Mapping[str, Any]], n_boot: int = 2000, seed: int = 0,
               level: float = 0.95) -> list[dict[str, Any]]:
    """The rows of one unit pooled over its training seeds, with ADD(S) intervals.

    unit_records: one record per training seed of the same (test, scheme, keypoints, mode), each a mapping with
    `rows` (its rows as in results.json: "all" + one per object), `instances` (its ADD(S) outcomes,
    keygnet.metrics.bop_score.add_s_outcomes) and `seed` (the training seed; None for a unit that trains nothing).
    Returns the rows "all", "all_nosym" (when any instance is scored with ADD) and one per object, each with
    the keys of the per-seed rows (numbers averaged over seeds, equal values kept; other values that differ
    between seeds: None; a row's own `seed` key dropped), `seeds` (sorted seeds pooled),
    `add_s` = mean ok over seeds x instances (fraction, as results.json) and `add_s_ci95` ([low, high] fractions,
    bootstrap_ci at `level` with `n_boot` and `seed`; None where the row has no instances).
    The "all_nosym" row pools the objects scored with ADD (not ADI): `objects` lists them; add_s and its interval
    come from their instances; add_s_mean_over_objects and add_s_auc are their means over those objects; ar,
    ar_vsd, ar_mssd, ar_mspd their means weighted by targets (= the pooled recall's AR); kp_err_mm, kp_err_px and
    pose_found their means weighted by segments; targets and segments their sums; the other keys are the "all"
    row's (unit-level: training time, ...).
    """
    if not unit_records:
        raise ValueError("pool_seeds: no unit records")
    keys = {unit_key(r) for r in unit_records}
    if len(keys) > 1:
        raise DataError(None, f"pool_seeds: records of different units {sorted(keys)}")
    tab = outcome_table(unit_records)
    by_seed = _by_seed(unit_records)
    per: dict[str, list[Mapping[str, Any]]] = {}
    order: list[str] = []
    for s in tab.seeds:
        for r in by_seed[s]["rows"]:
            k = str(r["obj_id"])
            if k not in per:
                order.append(k)
            per.setdefault(k, []).append(r)
    order = sorted(order, key=lambda k: (k != "all", k == NOSYM, int(k) if k.isdigit() else 0))
    seeds = list(tab.seeds)
    pooled: dict[str, dict[str, Any]] = {}
    for k in order:
        if k == NOSYM:
            continue
        row = _mean_rows(per[k])
        row.pop("seed", None)  # a row's own training seed, if it carries one: `seeds` lists them
        cols = np.ones(len(tab.keys), bool) if k == "all" else tab.obj_ids == int(k)
        ok = tab.ok[:, cols]
        row["add_s"] = float(ok.mean()) if ok.size else row.get("add_s")
        row["add_s_ci95"] = _ci_list(ok, n_boot, seed, level)
        row["seeds"] = seeds
        pooled[k] = row
    out = [pooled[k] for k in order if k in pooled and k == "all"]
    nosym = ~tab.symmetric
    if "all" in pooled and nosym.any():
        objs = sorted({int(o) for o in tab.obj_ids[nosym]})
        orow = [pooled[str(o)] for o in objs if str(o) in pooled]
        ok = tab.ok[:, nosym]
        row = dict(pooled["all"])
        row.update(obj_id=NOSYM, objects=objs, add_s=float(ok.mean()), add_s_ci95=_ci_list(ok, n_boot, seed, level),
                   add_s_mean_over_objects=_mean_of(orow, "add_s"), add_s_auc=_mean_of(orow, "add_s_auc"),
                   targets=int(sum(int(r.get("targets") or 0) for r in orow)),
                   segments=int(sum(int(r.get("segments") or 0) for r in orow)))
        for m in ("ar", "ar_vsd", "ar_mssd", "ar_mspd"):
            row[m] = _weighted(orow, m, "targets")
        for m in ("kp_err_mm", "kp_err_px", "pose_found"):
            row[m] = _weighted(orow, m, "segments")
        out.append(row)
    out += [pooled[k] for k in order if k in pooled and k != "all"]
    return out


def _mean_of(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    v = [float(r[key]) for r in rows if r.get(key) is not None]
    return float(np.mean(v)) if v else None


def group_units(unit_records: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str, str, str], list[Mapping[str, Any]]]:
    """Unit records grouped by (test, scheme, keypoints, mode), in first-seen order."""
    out: dict[tuple[str, str, str, str], list[Mapping[str, Any]]] = {}
    for r in unit_records:
        out.setdefault(unit_key(r), []).append(r)
    return out


def pool_all(unit_records: Sequence[Mapping[str, Any]], n_boot: int = 2000, seed: int = 0,
             level: float = 0.95) -> list[dict[str, Any]]:
    """pool_seeds over every unit among the records (grouped by group_units): all their pooled rows."""
    rows: list[dict[str, Any]] = []
    for recs in group_units(unit_records).values():
        rows += pool_seeds(recs, n_boot, seed, level)
    return rows


def _kind(records: Sequence[Mapping[str, Any]]) -> str:
    row = next((r for r in records[0]["rows"] if r.get("obj_id") == "all"), records[0]["rows"][0])
    return str(row.get("kind", row["keypoints"]))


def _paired_tables(*units: Sequence[Mapping[str, Any]], what: str) -> list[Outcomes]:
    """Outcome tables of units over the seeds all have and the instances every one of those seeds has in all."""
    by = [_by_seed(r) for r in units]
    seeds = sorted(set.intersection(*(set(b) for b in by)), key=lambda s: (s is None, s))
    if not seeds:
        raise DataError(None, f"contrast {what}: the units share no training seed ("
                              + "; ".join(str(sorted(b, key=str)) for b in by) + ")")
    common: set | None = None
    for s in seeds:
        for b in by:
            inst = set(_instances(b[s]))
            common = inst if common is None else common & inst
    keys = sorted(common or ())
    if not keys:
        raise DataError(None, f"contrast {what}: the units share no test instance")
    return [_table(b, seeds, keys) for b in by]


def _selections(t: Outcomes) -> list[tuple[Any, np.ndarray]]:
    """The instance columns of the rows "all", "all_nosym" (when any instance is scored with ADD), each object."""
    sel: list[tuple[Any, np.ndarray]] = [("all", np.ones(len(t.keys), bool))]
    if (~t.symmetric).any():
        sel.append((NOSYM, ~t.symmetric))
    return sel + [(int(o), t.obj_ids == o) for o in sorted(set(t.obj_ids.tolist()))]


def contrasts(unit_records: Sequence[Mapping[str, Any]], pairs: Sequence[ContrastSpec | tuple], n_boot: int = 2000,
              seed: int = 0, level: float = 0.95) -> list[dict[str, Any]]:
    """Paired ADD(S) contrasts b - a between units of the same test and scheme.

    unit_records: records as for pool_seeds (rows, instances, seed), of any units; pairs: ContrastSpec (or plain
    (a, b) / (a, b, mode_a, mode_b) tuples). For every test and scheme where both sides exist (a side missing: no
    row), the rows for obj_id "all", "all_nosym" (instances scored with ADD; when any) and each object:
    {test, scheme, mode ("siso", or "siso-mimo" when the modes differ: b's minus a's), mode_a, mode_b, a, b
    (keypoint-set names), a_kind, b_kind, obj_id, a_add_s, b_add_s (fractions), diff (b_add_s - a_add_s),
    ci95 ([low, high], paired_ci), statistic ("add_s"), seeds (the training seeds both units have), n_instances
    (the instances every one of those seeds has in both units, the population of the "all" row; per object: that
    object's)}.
    Raises DataError when two units to compare share no seed or no instance.
    """
    specs = [p if isinstance(p, ContrastSpec) else ContrastSpec(*p) for p in pairs]
    groups = group_units(unit_records)
    out: list[dict[str, Any]] = []
    for spec in specs:
        if (spec.mode_a is None) != (spec.mode_b is None):
            raise ConfigError(f"ContrastSpec {tuple(spec)}: give both modes or neither")
        for (test, scheme, kp_a, mode_a), ra in groups.items():
            if spec.a not in (kp_a, _kind(ra)) or (spec.mode_a is not None and mode_a != spec.mode_a):
                continue
            for (test_b, scheme_b, kp_b, mode_b), rb in groups.items():
                if (test_b, scheme_b) != (test, scheme) or spec.b not in (kp_b, _kind(rb)):
                    continue
                if (spec.mode_b is None and mode_b != mode_a) or (spec.mode_b is not None and mode_b != spec.mode_b):
                    continue
                if (kp_a, mode_a) == (kp_b, mode_b):
                    continue
                what = f"{test} {scheme}: {kp_a} {mode_a} -> {kp_b} {mode_b}"
                ta, tb = _paired_tables(ra, rb, what=what)
                mode = mode_a if mode_a == mode_b else f"{mode_b}-{mode_a}"
                base = {"test": test, "scheme": scheme, "statistic": "add_s", "mode": mode, "mode_a": mode_a,
                        "mode_b": mode_b, "a": kp_a, "b": kp_b, "a_kind": _kind(ra), "b_kind": _kind(rb)}
                for obj, cols in _selections(ta):
                    a, b = ta.ok[:, cols], tb.ok[:, cols]
                    c = paired_ci(a, b, n_boot, seed, level)
                    out.append({**base, "obj_id": obj, "a_add_s": float(a.mean()), "b_add_s": float(b.mean()),
                                "diff": c.mean, "ci95": [c.low, c.high], "seeds": list(ta.seeds),
                                "n_instances": int(cols.sum())})
    return out


def gap_contrasts(unit_records: Sequence[Mapping[str, Any]], pairs: Sequence[tuple[str, str]],
                  mode_lo: str = "mimo", mode_hi: str = "siso", n_boot: int = 2000, seed: int = 0,
                  level: float = 0.95) -> list[dict[str, Any]]:
    """How much b changes the mode gap against a: (b[hi] - b[lo]) - (a[hi] - a[lo]) in ADD(S), paired.

    pairs: (a, b) keypoint-set names or kinds, e.g. ("heuristic", "keygnet"): with the default modes, the change of
    the SISO - MIMO gap that the learned keypoints bring (the paper: it narrows). The four units of a test and
    scheme share seeds and instances (intersected as in `contrasts`); the statistic is linear in the four means,
    so the bootstrap of the per-(seed, instance) combination is the paired bootstrap of the four units.
    Rows as `contrasts` (statistic "gap", mode "siso-mimo", mode_a = mode_lo, mode_b = mode_hi) with a_gap and
    b_gap (fractions) in place of a_add_s and b_add_s; diff = b_gap - a_gap; ci95 its percentile interval.
    """
    groups = group_units(unit_records)
    by_sel: dict[tuple[str, str, str, str], list[tuple[str, list[Mapping[str, Any]]]]] = {}
    for (test, scheme, kp, mode), recs in groups.items():
        for name in {kp, _kind(recs)}:
            by_sel.setdefault((test, scheme, name, mode), []).append((kp, recs))
    out: list[dict[str, Any]] = []
    tests_schemes = list(dict.fromkeys((k[0], k[1]) for k in groups))
    for a, b in pairs:
        for test, scheme in tests_schemes:
            sides = [by_sel.get((test, scheme, name, m), []) for name in (a, b) for m in (mode_lo, mode_hi)]
            if not all(sides):
                continue
            for (ka, alo), (ka2, ahi), (kb, blo), (kb2, bhi) in itertools.product(*sides):
                if ka != ka2 or kb != kb2 or ka == kb:
                    continue
                what = f"{test} {scheme}: the {mode_hi}-{mode_lo} gap of {ka} -> {kb}"
                t_alo, t_ahi, t_blo, t_bhi = _paired_tables(alo, ahi, blo, bhi, what=what)
                ga, gb = t_ahi.ok - t_alo.ok, t_bhi.ok - t_blo.ok
                base = {"test": test, "scheme": scheme, "statistic": "gap", "mode": f"{mode_hi}-{mode_lo}",
                        "mode_a": mode_lo, "mode_b": mode_hi, "a": ka, "b": kb, "a_kind": _kind(alo),
                        "b_kind": _kind(blo)}
                for obj, cols in _selections(t_alo):
                    c = bootstrap_ci(gb[:, cols] - ga[:, cols], n_boot, seed, level)
                    out.append({**base, "obj_id": obj, "a_gap": float(ga[:, cols].mean()),
                                "b_gap": float(gb[:, cols].mean()), "diff": c.mean, "ci95": [c.low, c.high],
                                "seeds": list(t_alo.seeds), "n_instances": int(cols.sum())})
    return out
