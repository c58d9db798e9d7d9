"""Choose keypoints by what they do to the pose: subsets of a voted keypoint bank scored by validation pose error.

Each keypoint is voted on its own (its accumulator, MeanShift or RANSAC sees only its own votes), so the bank's
keypoints are voted once per validation segment (`vote_bank`), and any subset's pose is then a fit to those voted
keypoints: Kabsch for the 3D schemes, PnP for the 2D one (keygnet.pose.pnp_batch: OpenCV's EPnP start, a compiled
LM refinement), both batched over segments. The search (`select_subsets`) runs per object: the best start among the
triples of the `init_pool` candidates with the smallest voted-keypoint error, then a beam search that adds one
candidate at a time up to `num_keypoints`, then swap passes that replace one member while the objective improves.
Ties are broken by a seeded order, so the same seed gives the same subsets.
(Radial's mirror tie-break sees the whole bank when it votes, so radial subsets are scored slightly optimistically.)

Baselines (named whole subsets of the bank, e.g. the heuristic and learned sets appended to it) compete with the
beam's best as the start of the swap passes. With `holdout` > 0, a seeded share of each object's segments is kept
out of the search, and the subset returned is the best on those held-out segments among the search's result and the
baselines (a baseline on ties): a selection that does not carry over to unseen segments falls back to the best
known set instead of overfitting the search's segments.

Objectives (lower is better; `objective_value`):
- add_s: the ADD(S) recall at 0.1 diameter (ADI for symmetric objects), negated; ties broken by the mean ADD(S)
  error in diameters, clipped at 1.
- add_s_auc: the area under the ADD(S) recall curve up to 0.5 diameter, negated (smoother than add_s).
- kp_err: the mean voted-keypoint error of the subset (mm; px for vector), no pose fit.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from ..errors import ConfigError
from ..segments import SegmentSet

OBJECTIVES: tuple[str, ...] = ("add_s", "add_s_auc", "kp_err")


@dataclass(frozen=True)
class SelectConfig:
    """The search: subset size (the fixed columns, e.g. the centre, come on top), objective, beam width, swap passes,
    the size of the pool whose triples are tried as starts, the ADD(S) threshold (diameters), the share of each
    object's segments held out to confirm the choice against the baselines (0: none; see the module docstring) and
    the seed."""

    num_keypoints: int = 8
    objective: str = "add_s"
    beam: int = 4
    swap_passes: int = 2
    init_pool: int = 12
    threshold: float = 0.1
    holdout: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        from ..validation import check_choice, check_number

        check_number("SelectConfig", "num_keypoints", self.num_keypoints, 1, 1024, integer=True)
        check_choice("SelectConfig", "objective", self.objective, OBJECTIVES)
        check_number("SelectConfig", "beam", self.beam, 1, 1024, integer=True)
        check_number("SelectConfig", "swap_passes", self.swap_passes, 0, 100, integer=True)
        check_number("SelectConfig", "init_pool", self.init_pool, 3, 1024, integer=True)
        check_number("SelectConfig", "threshold", self.threshold, 0.0, 10.0, lo_open=True)
        check_number("SelectConfig", "holdout", self.holdout, 0.0, 1.0, hi_open=True)
        check_number("SelectConfig", "seed", self.seed, 0, integer=True)


class BankVoted(NamedTuple):
    """A bank's keypoints voted on validation segments.

    scheme: the voting scheme
    obj_ids: (S,) object of each segment
    voted: (S, M, D) voted keypoints, camera frame (D 3: mm; vector D 2: px), NaN where a keypoint was not found
    errors: (S, M) each voted keypoint's error (the scheme's `keypoint_errors`: mm; px for vector), NaN where none
    model_keypoints: {obj_id: (M, 3) mm} the voted keypoints in the model frame (the bank, then fixed columns)
    R, t: (S, 3, 3), (S, 3) mm GT poses
    K: (S, 3, 3) intrinsics
    fixed: columns every subset includes (the centre where the scheme votes for it)
    """

    scheme: str
    obj_ids: np.ndarray
    voted: np.ndarray
    errors: np.ndarray
    model_keypoints: dict[int, np.ndarray]
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    fixed: tuple[int, ...]


class Selection(NamedTuple):
    """One object's chosen subset: candidate indices (ascending, fixed columns excluded), its objective value on the
    search's segments, the objective of the best start, the number of subsets scored, which contender was kept
    ("search", or a baseline's name), with a holdout the objective on the held-out segments of the chosen
    subset and of every contender ({"search": v, baseline: v, ...}; NaN / empty without one), and the search's own
    subset (candidate indices, ascending; the same as `indices` unless a baseline was kept)."""

    indices: np.ndarray
    value: float
    start_value: float
    evaluated: int
    kept: str = "search"
    holdout_value: float = float("nan")
    holdout_values: Mapping[str, float] | None = None
    search_indices: np.ndarray | None = None


def vote_bank(segments: SegmentSet, keypoints: Mapping[int, np.ndarray], source: Any, config: Any = None,
              model_points: Mapping[int, np.ndarray] | None = None, fixed: Sequence[int] = (),
              progress: bool = False) -> BankVoted:
    """Vote every keypoint of the bank on every segment (keygnet.pose.pipeline.estimate_poses, the votes of `source`
    for `keypoints` {obj_id: (M, 3) mm}, which must be what the source votes for); fixed: columns every subset keeps."""
    from .pipeline import PipelineConfig, estimate_poses
    from .schemes import get_scheme

    M = len(next(iter(keypoints.values())))
    bad = [c for c in fixed if not 0 <= int(c) < M]
    if bad:  # before the voting, the costly part
        raise ConfigError(f"vote_bank: fixed columns {bad} outside the {M} keypoints")
    cfg = config or PipelineConfig(scheme=source.scheme)
    res = estimate_poses(segments, keypoints, source, cfg, model_points=model_points, progress=progress)
    model_kp = {int(o): np.asarray(v, np.float64) for o, v in keypoints.items()}
    return BankVoted(cfg.scheme, segments.obj_ids.copy(), np.asarray(res.keypoints_voted, np.float64),
                     np.asarray(res.kp_err_px if get_scheme(cfg.scheme).voted_dim == 2 else res.kp_err_mm,
                                np.float64), model_kp,
                     np.asarray(segments.R_m2c, np.float64), np.asarray(segments.t_m2c, np.float64),
                     np.asarray(segments.K, np.float64), tuple(int(c) for c in fixed))


class _ObjectData(NamedTuple):
    voted: np.ndarray  # (S, M, D)
    errors: np.ndarray  # (S, M) mm (px for vector)
    model_kp: np.ndarray  # (M, 3)
    K: np.ndarray  # (S, 3, 3)
    R: np.ndarray  # (S, 3, 3) GT
    t: np.ndarray  # (S, 3) GT, mm
    points: Any  # keygnet.metrics.errors.ModelPoints (its KD-tree built once, reused by every ADI)
    symmetric: bool
    diameter: float


def _object_data(bank: BankVoted, obj_id: int, model_points: np.ndarray, diameter: float,
                 symmetric: bool) -> _ObjectData:
    from ..metrics.errors import ModelPoints

    sel = np.flatnonzero(bank.obj_ids == obj_id)
    return _ObjectData(bank.voted[sel], bank.errors[sel], bank.model_keypoints[int(obj_id)], bank.K[sel], bank.R[sel],
                       bank.t[sel], ModelPoints(np.asarray(model_points, np.float64)), bool(symmetric),
                       float(diameter))


def _rows(d: _ObjectData, rows: np.ndarray) -> _ObjectData:
    """The same object's data on a subset of its segments (rows into the object's own segment order)."""
    return d._replace(voted=d.voted[rows], errors=d.errors[rows], K=d.K[rows], R=d.R[rows], t=d.t[rows])


def holdout_rows(n_segments: int, holdout: float, seed: int, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(search rows, held-out rows) of one object's n_segments segments: round(holdout * n) of them, at least one,
    held out by a permutation seeded with (seed, obj_id); both ascending. holdout 0: all rows searched, none held
    out. A holdout that leaves either part empty is an error naming the object."""
    if holdout <= 0.0:
        return np.arange(n_segments), np.zeros(0, np.int64)
    n_hold = max(1, int(round(holdout * n_segments)))
    if n_hold >= n_segments:
        raise ConfigError(f"SelectConfig.holdout = {holdout}: object {obj_id} has {n_segments} validation "
                          f"segment(s), too few to hold any out and search the rest")
    perm = np.random.default_rng([int(seed), int(obj_id), 1]).permutation(n_segments)
    return np.sort(perm[n_hold:]), np.sort(perm[:n_hold])


def _fit(scheme: str, d: _ObjectData, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (S, 3, 3), (S, 3) and found (S,) of every segment from the voted keypoints in `cols`."""
    from .fitting import kabsch
    from .schemes import get_scheme

    sch = get_scheme(scheme)
    v = d.voted[:, cols]
    if sch.voted_dim == 3:
        good = np.all(np.isfinite(v), axis=-1)  # (S, k)
        ok = good.sum(1) >= 3
        src = np.broadcast_to(d.model_kp[cols], v.shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            R, t = kabsch(src, np.where(good[..., None], v, 0.0), good.astype(np.float64))
        return np.asarray(R), np.asarray(t), ok
    from .pnp_batch import solve_pnp_batch

    f = solve_pnp_batch(d.model_kp[cols], v, d.K)  # the scheme's PnP (EPnP, then LM on all points), batched
    return f.R, f.t, f.ok


def add_s_errors(d: _ObjectData, R: np.ndarray, t: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """ADD (ADI for a symmetric object; keygnet.metrics.errors) of each segment's pose, in diameters; inf where no
    pose was found."""
    from ..metrics.errors import add, adi

    if not len(R):
        return np.zeros(0)
    ok = ok & np.all(np.isfinite(R), axis=(1, 2)) & np.all(np.isfinite(t), axis=1)
    R = np.where(ok[:, None, None], R, np.eye(3))
    t = np.where(ok[:, None], t, 0.0)
    e = (adi if d.symmetric else add)(R, t, d.R, d.t, d.points) / d.diameter
    return np.where(ok & np.isfinite(e), e, np.inf)


def subset_errors(bank: BankVoted, columns: Mapping[int, Sequence[int]], model_points: Mapping[int, np.ndarray],
                  diameters: Mapping[int, float], symmetric: Mapping[int, bool]) -> np.ndarray:
    """(S,) per segment of the bank, the ADD(S) error (diameters; inf where no pose) of the pose fitted to the voted
    keypoints of its object's `columns` {obj_id: candidate indices} plus the fixed columns; NaN for segments of
    objects not in `columns`."""
    out = np.full(len(bank.obj_ids), np.nan)
    fixed = np.asarray(bank.fixed, np.int64)
    for o, cols in columns.items():
        m = np.flatnonzero(bank.obj_ids == int(o))
        if not len(m):
            continue
        d = _object_data(bank, int(o), model_points[int(o)], float(diameters[int(o)]),
                         bool(symmetric.get(int(o), False)))
        out[m] = add_s_errors(d, *_fit(bank.scheme, d, np.concatenate([np.asarray(cols, np.int64), fixed])))
    return out


def objective_value(scheme: str, d: _ObjectData, cols: np.ndarray, config: SelectConfig) -> float:
    """The objective of the subset `cols` on one object's segments (lower is better; see the module docstring)."""
    if config.objective == "kp_err":
        err = d.errors[:, cols]
        err = np.where(np.isfinite(err), err, np.nanmax(np.where(np.isfinite(err), err, 0.0)) * 10 + 1e3)
        return float(err.mean())
    e = add_s_errors(d, *_fit(scheme, d, cols))
    if config.objective == "add_s":
        return float(-np.mean(e < config.threshold) + 1e-3 * np.mean(np.minimum(e, 1.0)))
    grid = np.linspace(0.0, 0.5, 51)[1:]
    return float(-np.mean(e[:, None] < grid[None, :]))


def select_subsets(bank: BankVoted, model_points: Mapping[int, np.ndarray], diameters: Mapping[int, float],
                   symmetric: Mapping[int, bool], config: SelectConfig = SelectConfig(),
                   obj_ids: Sequence[int] | None = None, progress: bool = False,
                   baselines: Mapping[str, Sequence[int]] | None = None) -> dict[int, Selection]:
    """Per object, the `config.num_keypoints` candidates (the non-fixed columns) whose subset with the fixed columns
    minimises the objective on that object's voted segments. model_points {obj_id: (V, 3) mm} (eval-model samples),
    diameters {obj_id: mm}, symmetric {obj_id: ADI is used}; baselines {name: num_keypoints candidate indices}, the
    same for every object (the bank's family order is), offered as swap starts and, with config.holdout, kept where
    the search's subset is not better on the held-out segments."""
    from tqdm import tqdm

    objs = sorted({int(o) for o in bank.obj_ids} if obj_ids is None else {int(o) for o in obj_ids})
    M = bank.voted.shape[1]
    fixed = np.asarray(bank.fixed, np.int64)
    free = np.setdiff1d(np.arange(M), fixed)
    n = int(config.num_keypoints)
    if n > len(free):
        raise ConfigError(f"SelectConfig.num_keypoints = {n}: the bank has {len(free)} candidates")
    base: dict[str, tuple[int, ...]] = {}
    for name, cols in (baselines or {}).items():
        key = tuple(sorted(int(c) for c in cols))
        if len(set(key)) != n or not set(key) <= {int(c) for c in free}:
            raise ConfigError(f"select_subsets: baseline {name!r} must be {n} distinct candidates of the bank (not "
                              f"its fixed columns); got {list(cols)}")
        base[str(name)] = key
    out: dict[int, Selection] = {}
    for o in tqdm(objs, desc="selecting keypoints", unit="obj", disable=not progress):
        if not np.any(bank.obj_ids == o):
            raise ConfigError(f"select_subsets: object {o} has no voted segments")
        d_all = _object_data(bank, o, model_points[o], diameters[o], bool(symmetric.get(o, False)))
        search_rows, held_rows = holdout_rows(len(d_all.R), config.holdout, config.seed, o)
        d = _rows(d_all, search_rows)
        rng = np.random.default_rng([config.seed, o])
        order = free[rng.permutation(len(free))]  # the seeded order in which equal candidates are met
        cache: dict[tuple[int, ...], float] = {}

        def score(members: Sequence[int], data: _ObjectData = d, memo: dict = cache) -> float:
            key = tuple(sorted(int(m) for m in members))
            if key not in memo:
                memo[key] = objective_value(bank.scheme, data, np.concatenate([np.asarray(key, np.int64), fixed]),
                                            config)
            return memo[key]

        kp_cfg = SelectConfig(num_keypoints=1, objective="kp_err", seed=config.seed)
        singles = sorted(order, key=lambda c: objective_value(bank.scheme, d, np.array([c]), kp_cfg))
        pool = singles[:max(min(n, 3), min(config.init_pool, len(singles)))]
        starts = [tuple(sorted(int(x) for x in c)) for c in itertools.combinations(pool, min(n, 3))]
        beam = sorted(starts, key=lambda k: (score(k), k))[:config.beam]
        start_value = score(beam[0])
        while len(beam[0]) < n:
            nxt: dict[tuple[int, ...], float] = {}
            for b in beam:
                for c in order:
                    if c in b:
                        continue
                    key = tuple(sorted((*b, int(c))))
                    if key not in nxt:
                        nxt[key] = score(key)
            beam = sorted(nxt, key=lambda k: (nxt[k], k))[:config.beam]
        best = tuple(beam[0])
        for key in base.values():  # a baseline better on the search's segments starts the swaps instead
            if score(key) < score(best) - 1e-12:
                best = key
        for _ in range(config.swap_passes):
            improved = False
            for i in range(len(best)):
                for c in order:
                    if c in best:
                        continue
                    cand = tuple(sorted((*best[:i], *best[i + 1:], int(c))))
                    if score(cand) < score(best) - 1e-12:
                        best, improved = cand, True
                        break
            if not improved:
                break
        found = np.asarray(sorted(best), np.int64)
        kept, held_value, held_values = "search", float("nan"), None
        if len(held_rows):
            d_held, memo_held = _rows(d_all, held_rows), {}
            held_values = {"search": score(best, d_held, memo_held)}
            held_values.update({name: score(key, d_held, memo_held) for name, key in base.items()})
            contenders = [*base, "search"]  # on equal held-out values a baseline is kept: no change without evidence
            kept = min(contenders, key=lambda k: (held_values[k], contenders.index(k)))
            best, held_value = base.get(kept, best), held_values[kept]
        out[o] = Selection(np.asarray(sorted(best), np.int64), score(best), start_value, len(cache), kept,
                           held_value, held_values, found)
    return out


def selection_params(families: Sequence[str], chosen: Mapping[int, Selection], config: SelectConfig
                     ) -> dict[str, Any]:
    """The record of a selection for a keypoint file's params: the search settings and, per object, the chosen bank
    indices, their families, the objective's value, the best start's value, which contender was kept ("search" or a
    baseline's name) and, with a holdout, every contender's objective on the held-out segments and the search's own
    subset (`search_indices`, where a baseline was kept instead)."""
    objs = sorted(int(o) for o in chosen)
    out: dict[str, Any] = {
        "objective": config.objective, "num_keypoints": config.num_keypoints, "beam": config.beam,
        "swap_passes": config.swap_passes, "init_pool": config.init_pool, "threshold": config.threshold,
        "holdout": config.holdout,
        "indices": {str(o): chosen[o].indices.tolist() for o in objs},
        "families": {str(o): [families[i] for i in chosen[o].indices] for o in objs},
        "value": {str(o): chosen[o].value for o in objs},
        "start_value": {str(o): chosen[o].start_value for o in objs},
        "kept": {str(o): chosen[o].kept for o in objs}}
    if config.holdout > 0:
        out["holdout_values"] = {str(o): dict(chosen[o].holdout_values or {}) for o in objs}
        out["search_indices"] = {str(o): (chosen[o].indices if chosen[o].search_indices is None
                                          else chosen[o].search_indices).tolist() for o in objs}
    return out
