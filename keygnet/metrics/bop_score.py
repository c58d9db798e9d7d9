"""BOP 19 evaluation of pose estimates (eval_bop19_pose.py: eval_calc_errors + eval_calc_scores), plus ADD(S).

What BOP does, and so this module:
- targets from test_targets_bop19.json; for each target (scene, image, object) only the inst_count estimates with
  the highest score are evaluated (stable sort, so ties keep file order), each against every GT of its object
  in the image;
- GT validity (visib_gt_min = -1, BOP's current default): the inst_count most visible GTs of each target object
  (visib_fract from scene_gt_info.json) are valid, the rest ignored; visib_gt_min >= 0 instead keeps GTs of target
  objects with visib_fract >= visib_gt_min;
- errors: MSSD (inf where |t_e - t_g| >= diameter), MSPD, VSD (all taus 1.0 where BOP's bounding-sphere projection
  test fails); MSSD is normalised by the diameter, MSPD multiplied by 640 / image width;
- greedy matching per image and object, separately for each error type and threshold (and tau for VSD):
  estimates in decreasing score each take the not yet matched valid GT with the lowest error strictly below the
  threshold; recall = matched valid GTs / valid GTs, pooled over all targets; AR of an error type = mean recall
  over its thresholds (and taus), AR = mean of AR_VSD, AR_MSSD and AR_MSPD.
ADD(S) (not part of BOP 19): each valid GT takes the error of the estimate greedily matched to it by score and
lowest error (no threshold), inf when none; recall at 0.1 diameter (strict <) and PoseCNN's AUC up to 100 mm;
the outcome of each valid GT instance is kept (scores["add_s"]["per_target"], `add_s_outcomes`) for intervals.
"""

from __future__ import annotations

import re as _re
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..bop.dataset import BopDataset, ImageRecord, Target
from ..bop.images import read_rgb
from ..bop.render import Renderer
from ..errors import ConfigError, DataError
from . import errors as E
from .auc import AUC_MAX_MM, auc_per_object, recall_at
from .results import PoseEstimate
from .symmetry import Symmetries, stack_symmetries, symmetry_transformations

#: Objects evaluated with ADI in ADD(S), per dataset (bop_toolkit_lib.dataset_params).
BOP_SYMMETRIC_OBJ_IDS: dict[str, list[int]] = {
    "lm": [3, 7, 10, 11], "lmo": [10, 11], "tless": list(range(1, 31)), "tudl": [],
    "tyol": [3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 15, 16, 17, 18, 19, 21], "ruapc": [8, 9, 12, 13], "icmi": [1, 2, 6],
    "icbin": [1], "itodd": [2, 3, 4, 5, 7, 8, 9, 11, 12, 14, 17, 18, 19, 23, 24, 25, 27, 28],
    "hbs": [10, 12, 18, 29], "hb": [6, 10, 11, 12, 13, 14, 18, 24, 29], "ycbv": [1, 13, 14, 16, 18, 19, 20, 21],
    "hope": [],
}
#: PoseCNN's symmetric classes of YCB-Video (used for its ADD(S) AUC).
POSECNN_SYMMETRIC_OBJ_IDS: dict[str, list[int]] = {"ycbv": [13, 16, 19, 20, 21]}
#: BOP's VSD visibility tolerance delta (mm) per dataset; 15 for every other one.
VSD_DELTAS: dict[str, float] = {"itodd": 5.0}

ERROR_TYPES = ("vsd", "mssd", "mspd")


def dataset_key(name: str) -> str | None:
    """The BOP dataset key of a folder name ('lmo-sample' -> 'lmo', 'T-LESS' -> 'tless'), None if unknown."""
    flat = _re.sub(r"[^a-z0-9]", "", name.lower())
    keys = sorted(set(BOP_SYMMETRIC_OBJ_IDS) | {"lmo", "lm"}, key=len, reverse=True)
    for k in keys:
        if flat.startswith(k):
            return k
    return None


def symmetric_obj_ids(dataset_name: str, models_info: dict | None = None, convention: str = "bop") -> list[int]:
    """Objects scored with ADI in ADD(S): the dataset's BOP list (or PoseCNN's for YCB-V with convention='posecnn');
    for an unknown dataset, the objects whose models_info lists any symmetry."""
    key = dataset_key(dataset_name)
    if convention == "posecnn" and key in POSECNN_SYMMETRIC_OBJ_IDS:
        return list(POSECNN_SYMMETRIC_OBJ_IDS[key])
    if convention not in ("bop", "posecnn"):
        raise ValueError(f"unknown symmetric-object convention {convention!r} (bop or posecnn)")
    if key in BOP_SYMMETRIC_OBJ_IDS:
        return list(BOP_SYMMETRIC_OBJ_IDS[key])
    return sorted(int(i) for i, info in (models_info or {}).items() if info.is_symmetric)


@dataclass
class Bop19Config:
    """Settings of a BOP 19 evaluation (defaults are BOP's)."""

    errors: tuple[str, ...] = ERROR_TYPES
    vsd_delta: float | None = None  # None: 5 mm for ITODD, 15 mm otherwise
    vsd_taus: np.ndarray = field(default_factory=lambda: E.VSD_TAUS.copy())
    vsd_thresholds: np.ndarray = field(default_factory=lambda: E.VSD_THRESHOLDS.copy())
    mssd_thresholds: np.ndarray = field(default_factory=lambda: E.MSSD_THRESHOLDS.copy())
    mspd_thresholds: np.ndarray = field(default_factory=lambda: E.MSPD_THRESHOLDS.copy())
    max_sym_disc_step: float = 0.01
    visib_gt_min: float = -1.0
    add_s: bool = True
    symmetric_ids_recall: Sequence[int] | None = None  # None: the dataset's BOP list
    symmetric_ids_auc: Sequence[int] | None = None  # None: PoseCNN's list for YCB-V, else the BOP list
    targets_filename: str = "test_targets_bop19.json"

    def __post_init__(self) -> None:
        from ..validation import check_number, check_path_component

        self.errors = tuple(self.errors)
        bad = [e for e in self.errors if e not in ERROR_TYPES]
        if bad or not self.errors:
            raise ConfigError(f"Bop19Config.errors = {list(self.errors)}: must be some of {', '.join(ERROR_TYPES)}")
        check_number("Bop19Config", "vsd_delta", self.vsd_delta, 0, lo_open=True, allow_none=True)
        check_number("Bop19Config", "max_sym_disc_step", self.max_sym_disc_step, 0, lo_open=True)
        if self.visib_gt_min != -1:
            check_number("Bop19Config", "visib_gt_min", self.visib_gt_min, 0, 1)
        check_path_component(self.targets_filename, "Bop19Config.targets_filename")

    def to_json(self) -> dict[str, Any]:
        """The settings as JSON-ready values."""
        return {"errors": list(self.errors), "vsd_delta": self.vsd_delta, "vsd_taus": np.asarray(self.vsd_taus).tolist(),
                "vsd_thresholds": np.asarray(self.vsd_thresholds).tolist(),
                "mssd_thresholds": np.asarray(self.mssd_thresholds).tolist(),
                "mspd_thresholds": np.asarray(self.mspd_thresholds).tolist(),
                "max_sym_disc_step": self.max_sym_disc_step, "visib_gt_min": self.visib_gt_min,
                "targets_filename": self.targets_filename}


@dataclass
class TargetGroup:
    """One target (image, object): its top estimates (score order), the object's GTs there, and their errors."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    est_index: np.ndarray  # (E,) indices into the estimate list, decreasing score
    scores: np.ndarray  # (E,)
    gt_ids: np.ndarray  # (G,) GT indices in the image
    gt_valid: np.ndarray  # (G,) bool
    width: int
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # type -> (E, G) or (E, G, T) for vsd


def gt_validity(record: ImageRecord, inst_counts: dict[int, int], visib_gt_min: float) -> np.ndarray:
    """Which GTs of an image count (BOP's eval_calc_scores, localization mode): (G,) bool."""
    infos = record.gt_infos
    if infos is None:
        raise DataError(record.scene.path / "scene_gt_info.json",
                        "scene_gt_info.json (visib_fract of each GT) is needed by the BOP evaluation")
    n = len(record.gts)
    valid = np.zeros(n, bool)
    visib = [float(i.visib_fract) for i in infos]
    if visib_gt_min >= 0:
        for g, gt in enumerate(record.gts):
            valid[g] = gt.obj_id in inst_counts and visib[g] >= visib_gt_min
        return valid
    to_add = dict(inst_counts)
    for g in sorted(range(n), key=lambda i: visib[i], reverse=True):
        obj = record.gts[g].obj_id
        if to_add.get(obj, 0) > 0:
            valid[g] = True
            to_add[obj] -= 1
    return valid


def greedy_match(errors: np.ndarray, thresholds: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """BOP's greedy matching under C conditions: errors (E, G, C) in score order, thresholds (C,) -> matched (G, C)."""
    Ecount, G, C = errors.shape
    matched = np.zeros((G, C), bool)
    if G == 0:
        return matched
    for e in range(Ecount):
        err = errors[e]  # (G, C)
        cand = valid[:, None] & ~matched & (err < thresholds[None, :])
        has = cand.any(axis=0)
        if not has.any():
            continue
        best = np.argmin(np.where(cand, err, np.inf), axis=0)
        cols = np.nonzero(has)[0]
        matched[best[cols], cols] = True
    return matched


def assign_errors(errors: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Greedy score-order assignment without threshold: per GT (G,) the error of its estimate, inf if none/invalid."""
    G = errors.shape[1] if errors.ndim == 2 else 0
    out = np.full(G, np.inf)
    if G == 0:
        return out
    taken = np.zeros(G, bool)
    for e in range(errors.shape[0]):
        cand = valid & ~taken & ~np.isnan(errors[e])
        if not cand.any():
            continue
        g = int(np.argmin(np.where(cand, errors[e], np.inf)))
        taken[g] = True
        out[g] = errors[e, g]
    out[~valid] = np.inf
    return out


class Bop19Evaluator:
    """Computes the errors of pose estimates on a BOP dataset split and scores them as BOP 19 does."""

    def __init__(self, dataset: BopDataset, split: str = "test", config: Bop19Config | None = None,
                 renderer: Renderer | None = None):
        self.dataset = dataset
        self.split_name = split
        self.split = dataset.split(split)
        self.config = config or Bop19Config()
        for t in self.config.errors:
            if t not in ERROR_TYPES:
                raise ValueError(f"unknown BOP error type {t!r} (choose from {', '.join(ERROR_TYPES)})")
        self._renderer = renderer
        self._points: dict[int, E.ModelPoints] = {}
        self._syms: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._widths: dict[int, int] = {}

    # ------------------------------------------------------------------ resources
    @property
    def renderer(self) -> Renderer:
        """Ray-casting renderer over the evaluation models (built on first use)."""
        if self._renderer is None:
            self._renderer = Renderer.from_dataset(self.dataset, eval=True)
        return self._renderer

    def points(self, obj_id: int) -> E.ModelPoints:
        """Vertices of the evaluation model (models_eval/, else models/) as ModelPoints (cached)."""
        if obj_id not in self._points:
            self._points[obj_id] = E.ModelPoints(self.dataset.model(obj_id, eval=True).vertices)
        return self._points[obj_id]

    def symmetries(self, obj_id: int) -> Symmetries:
        """BOP's symmetry transformations of an object as Symmetries: R (S, 3, 3), t (S, 3) mm (cached)."""
        if obj_id not in self._syms:
            info = self.dataset.models_info[obj_id]
            self._syms[obj_id] = stack_symmetries(symmetry_transformations(info, self.config.max_sym_disc_step))
        return self._syms[obj_id]

    @property
    def vsd_delta(self) -> float:
        """VSD visibility tolerance in mm."""
        if self.config.vsd_delta is not None:
            return float(self.config.vsd_delta)
        return VSD_DELTAS.get(dataset_key(self.dataset.name) or "", self.dataset.visib_delta)

    def image_width(self, record: ImageRecord) -> int:
        """Image width in px (camera.json at the dataset root, else the scene's first colour/depth image)."""
        sid = record.scene_id
        if sid not in self._widths:
            cam = self.dataset.root / "camera.json"
            width = None
            if cam.is_file():
                from ..fileio import read_json
                data = read_json(cam)
                if isinstance(data, dict) and "width" in data:
                    width = int(data["width"])
            if width is None:
                try:
                    width = int(read_rgb(record.rgb_path()).shape[1])
                except DataError:
                    width = int(record.depth().shape[1])
            self._widths[sid] = width
        return self._widths[sid]

    # ------------------------------------------------------------------ errors
    def groups(self, estimates: Sequence[PoseEstimate], targets: Iterable[Target] | None = None) -> list[TargetGroup]:
        """The target groups (top estimates, GTs, validity) of the split; no errors yet."""
        targets = self.dataset.test_targets(self.config.targets_filename) if targets is None else list(targets)
        by_image: dict[tuple[int, int], dict[int, int]] = {}
        for tg in targets:
            by_image.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
        by_key: dict[tuple[int, int, int], list[int]] = {}
        for i, est in enumerate(estimates):
            by_key.setdefault((est.scene_id, est.im_id, est.obj_id), []).append(i)
        out = []
        for (scene_id, im_id), counts in by_image.items():
            rec = self.split.scene(scene_id).image(im_id)
            valid = gt_validity(rec, counts, self.config.visib_gt_min)
            width = self.image_width(rec)
            for obj_id, inst_count in counts.items():
                idx = by_key.get((scene_id, im_id, obj_id), [])
                idx = sorted(idx, key=lambda i: estimates[i].score, reverse=True)[:inst_count]
                gt_ids = np.array([g for g, gt in enumerate(rec.gts) if gt.obj_id == obj_id], np.int64)
                out.append(TargetGroup(scene_id, im_id, obj_id, inst_count, np.array(idx, np.int64),
                                       np.array([estimates[i].score for i in idx], np.float64), gt_ids,
                                       valid[gt_ids] if len(gt_ids) else np.zeros(0, bool), width))
        return out

    def _pairs(self, groups: list[TargetGroup], estimates: Sequence[PoseEstimate], obj_id: int):
        """All (estimate, GT) pairs of one object: arrays R_e, t_e, R_g, t_g, K (Q, ...) and (group, e, g) slots."""
        Re, te, Rg, tg, Ks, slots = [], [], [], [], [], []
        for gi, grp in enumerate(groups):
            if grp.obj_id != obj_id or not len(grp.est_index) or not len(grp.gt_ids):
                continue
            rec = self.split.scene(grp.scene_id).image(grp.im_id)
            for e, ei in enumerate(grp.est_index):
                est = estimates[ei]
                for g, gid in enumerate(grp.gt_ids):
                    gt = rec.gts[gid]
                    Re.append(est.R), te.append(est.t), Rg.append(gt.R), tg.append(np.asarray(gt.t).reshape(3))
                    Ks.append(rec.K)
                    slots.append((gi, e, g))
        if not slots:
            return None
        return (np.array(Re, np.float64), np.array(te, np.float64), np.array(Rg, np.float64),
                np.array(tg, np.float64), np.array(Ks, np.float64), slots)

    def compute_errors(self, groups: list[TargetGroup], estimates: Sequence[PoseEstimate],
                       progress: bool = False) -> list[TargetGroup]:
        """Fill each group's errors: mssd/mspd (mm, px), vsd (taus), and add/adi (mm) when config.add_s."""
        cfg = self.config
        types = [t for t in ("mssd", "mspd") if t in cfg.errors] + (["add", "adi"] if cfg.add_s else [])
        for grp in groups:
            E_, G_ = len(grp.est_index), len(grp.gt_ids)
            for t in types:
                grp.errors[t] = np.full((E_, G_), np.inf)
            if "vsd" in cfg.errors:
                grp.errors["vsd"] = np.ones((E_, G_, len(cfg.vsd_taus)))
        obj_ids = sorted({g.obj_id for g in groups})
        for obj_id in obj_ids:
            pairs = self._pairs(groups, estimates, obj_id)
            if pairs is None:
                continue
            Re, te, Rg, tg, Ks, slots = pairs
            mp = self.points(obj_id)
            diameter = self.dataset.models_info[obj_id].diameter
            vals: dict[str, np.ndarray] = {}
            if "mssd" in types:
                v = E.mssd(Re, te, Rg, tg, mp, self.symmetries(obj_id))
                v[np.linalg.norm(te - tg, axis=1) >= diameter] = np.inf
                vals["mssd"] = v
            if "mspd" in types:
                vals["mspd"] = E.mspd(Re, te, Rg, tg, Ks, mp, self.symmetries(obj_id))
            if "add" in types:
                vals["add"] = E.add(Re, te, Rg, tg, mp)
                vals["adi"] = E.adi(Re, te, Rg, tg, mp)
            for t, v in vals.items():
                for q, (gi, e, g) in enumerate(slots):
                    groups[gi].errors[t][e, g] = v[q]
        if "vsd" in cfg.errors:
            self._vsd(groups, estimates, progress)
        return groups

    def _vsd(self, groups: list[TargetGroup], estimates: Sequence[PoseEstimate], progress: bool) -> None:
        cfg = self.config
        by_image: dict[tuple[int, int], list[TargetGroup]] = {}
        for grp in groups:
            if len(grp.est_index) and len(grp.gt_ids):
                by_image.setdefault((grp.scene_id, grp.im_id), []).append(grp)
        items = list(by_image.items())
        if progress:
            from tqdm import tqdm
            items = tqdm(items, desc="VSD", unit="image")
        delta = self.vsd_delta
        for (scene_id, im_id), grps in items:
            rec = self.split.scene(scene_id).image(im_id)
            depth = rec.depth()
            for grp in grps:
                diameter = self.dataset.models_info[grp.obj_id].diameter
                for e, ei in enumerate(grp.est_index):
                    est = estimates[ei]
                    for g, gid in enumerate(grp.gt_ids):
                        gt = rec.gts[gid]
                        if not E.overlapping_sphere_projections(0.5 * diameter, est.t, gt.t):
                            continue  # BOP: 1.0 for every tau
                        grp.errors["vsd"][e, g] = E.vsd(est.R, est.t, gt.R, gt.t, depth, rec.K, self.renderer,
                                                        grp.obj_id, diameter, delta, cfg.vsd_taus)

    # ------------------------------------------------------------------ scores
    def score(self, groups: list[TargetGroup]) -> dict[str, Any]:
        """BOP 19 recalls and ARs (pooled and per object) and ADD(S) figures from groups with errors."""
        cfg = self.config
        obj_ids = sorted({g.obj_id for g in groups})
        targets = {o: 0 for o in obj_ids}
        for grp in groups:
            targets[grp.obj_id] += int(grp.gt_valid.sum())
        n_targets = int(sum(targets.values()))
        out: dict[str, Any] = {"n_targets": n_targets, "targets_per_object": {str(o): targets[o] for o in obj_ids}}
        recalls: dict[str, Any] = {}
        per_obj: dict[int, dict[str, Any]] = {o: {"targets": targets[o]} for o in obj_ids}
        for t in cfg.errors:
            if t == "vsd":
                taus, th = np.asarray(cfg.vsd_taus, float), np.asarray(cfg.vsd_thresholds, float)
                thresholds = np.tile(th, len(taus))
            else:
                th = np.asarray(cfg.mssd_thresholds if t == "mssd" else cfg.mspd_thresholds, float)
                thresholds = th
            tps = {o: np.zeros(len(thresholds)) for o in obj_ids}
            for grp in groups:
                if not len(grp.gt_ids):
                    continue
                err = grp.errors[t]
                if t == "vsd":
                    cond = np.repeat(err, len(th), axis=2)  # (E, G, tau*th), tau-major
                elif t == "mssd":
                    cond = np.repeat((err / self.dataset.models_info[grp.obj_id].diameter)[:, :, None], len(th), 2)
                else:
                    cond = np.repeat((err * (640.0 / grp.width))[:, :, None], len(th), 2)
                matched = greedy_match(cond, thresholds, grp.gt_valid)
                tps[grp.obj_id] += (matched & grp.gt_valid[:, None]).sum(axis=0)
            total_tp = np.sum([tps[o] for o in obj_ids], axis=0) if obj_ids else np.zeros(len(thresholds))
            rec = total_tp / n_targets if n_targets else np.zeros(len(thresholds))
            entry: dict[str, Any] = {"thresholds": th.tolist(), "recall": rec.tolist()}
            if t == "vsd":
                entry["taus"] = np.asarray(cfg.vsd_taus, float).tolist()
                entry["recall"] = rec.reshape(len(cfg.vsd_taus), len(th)).tolist()
            recalls[t] = entry
            out[f"ar_{t}"] = float(rec.mean())
            for o in obj_ids:
                r = tps[o] / targets[o] if targets[o] else np.zeros(len(thresholds))
                per_obj[o][f"ar_{t}"] = float(r.mean())
                per_obj[o][f"recall_{t}"] = (r.reshape(len(cfg.vsd_taus), -1).tolist() if t == "vsd" else r.tolist())
        present = [out[f"ar_{t}"] for t in ERROR_TYPES if t in cfg.errors]
        out["ar"] = float(np.mean(present)) if present else 0.0
        out["ar_complete"] = all(t in cfg.errors for t in ERROR_TYPES)
        out["ar_label"] = ar_label(cfg.errors)
        for o in obj_ids:
            vals = [per_obj[o][f"ar_{t}"] for t in ERROR_TYPES if t in cfg.errors]
            per_obj[o]["ar"] = float(np.mean(vals)) if vals else 0.0
        out["recalls"] = recalls
        if cfg.add_s:
            out["add_s"] = self._add_s(groups, obj_ids, per_obj)
        out["per_object"] = {str(o): per_obj[o] for o in obj_ids}
        return out

    def _add_s(self, groups: list[TargetGroup], obj_ids: list[int], per_obj: dict[int, dict]) -> dict[str, Any]:
        cfg = self.config
        name = self.dataset.name
        sym_recall = set(cfg.symmetric_ids_recall if cfg.symmetric_ids_recall is not None else
                         symmetric_obj_ids(name, self.dataset.models_info, "bop"))
        sym_auc = set(cfg.symmetric_ids_auc if cfg.symmetric_ids_auc is not None else
                      symmetric_obj_ids(name, self.dataset.models_info, "posecnn"))
        lists: dict[str, dict[int, list[np.ndarray]]] = {k: {o: [] for o in obj_ids}
                                                         for k in ("add", "adi", "adds_recall", "adds_auc")}
        per_target: list[dict[str, Any]] = []
        for grp in groups:
            if not len(grp.gt_ids):
                continue
            valid = grp.gt_valid
            a = assign_errors(grp.errors["add"], valid)[valid]
            i = assign_errors(grp.errors["adi"], valid)[valid]
            d = float(self.dataset.models_info[grp.obj_id].diameter)
            sym = grp.obj_id in sym_recall
            for gid, err in zip(grp.gt_ids[valid], i if sym else a):
                per_target.append({"scene_id": int(grp.scene_id), "im_id": int(grp.im_id), "obj_id": int(grp.obj_id),
                                   "gt_id": int(gid), "err_mm": float(err) if np.isfinite(err) else None,
                                   "diameter_mm": d, "symmetric": bool(sym), "ok": bool(err < 0.1 * d)})
            lists["add"][grp.obj_id].append(a)
            lists["adi"][grp.obj_id].append(i)
            lists["adds_recall"][grp.obj_id].append(i if grp.obj_id in sym_recall else a)
            lists["adds_auc"][grp.obj_id].append(i if grp.obj_id in sym_auc else a)
        cat = {k: {o: (np.concatenate(v[o]) if v[o] else np.zeros(0)) for o in obj_ids} for k, v in lists.items()}
        recall01 = {}
        for o in obj_ids:
            d = self.dataset.models_info[o].diameter
            recall01[o] = recall_at(cat["adds_recall"][o], 0.1 * d)
            per_obj[o]["add_s_recall_0.1d"] = recall01[o]
        pooled_hits = np.concatenate([cat["adds_recall"][o] < 0.1 * self.dataset.models_info[o].diameter
                                      for o in obj_ids]) if obj_ids else np.zeros(0, bool)
        auc = {k: auc_per_object(cat[k], AUC_MAX_MM) for k in ("adds_auc", "adi", "add")}
        for o in obj_ids:
            per_obj[o]["add_s_auc"] = auc["adds_auc"]["per_object"][o]
            per_obj[o]["adi_auc"] = auc["adi"]["per_object"][o]
            per_obj[o]["add_auc"] = auc["add"]["per_object"][o]
        return {
            "recall_0.1d": float(pooled_hits.mean()) if len(pooled_hits) else 0.0,
            "recall_0.1d_mean_over_objects": float(np.mean(list(recall01.values()))) if recall01 else 0.0,
            "add_s_auc": {"mean_over_objects": auc["adds_auc"]["mean"], "pooled": auc["adds_auc"]["pooled"]},
            "adi_auc": {"mean_over_objects": auc["adi"]["mean"], "pooled": auc["adi"]["pooled"]},
            "add_auc": {"mean_over_objects": auc["add"]["mean"], "pooled": auc["add"]["pooled"]},
            "auc_max_mm": AUC_MAX_MM,
            "symmetric_ids_recall": sorted(sym_recall),
            "symmetric_ids_auc": sorted(sym_auc),
            "errors_mm": {k: {str(o): cat[k][o].tolist() for o in obj_ids} for k in ("adds_recall", "adds_auc", "adi",
                                                                                       "add")},
            "per_target": per_target,
        }


#: Keys of one ADD(S) outcome record (`scores["add_s"]["per_target"]`, `add_s_outcomes`).
OUTCOME_KEYS = ("scene_id", "im_id", "obj_id", "gt_id", "err_mm", "diameter_mm", "symmetric", "ok")


def add_s_outcomes(scores: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The ADD(S) outcome of every valid GT target instance of an evaluation (evaluate_bop19's scores).

    One record per valid GT instance (the population of `recall_0.1d`, in target order): scene_id, im_id, obj_id,
    gt_id (the instance's index in the image's scene_gt.json list), err_mm (ADI for the symmetric objects of
    `symmetric_ids_recall`, ADD otherwise, in mm, of the estimate greedily matched to it; None when no estimate
    was), diameter_mm, symmetric (ADI used) and ok (err_mm < 0.1 diameter, strict). mean(ok) is `recall_0.1d`.
    Raises DataError when the scores hold no ADD(S) outcomes (Bop19Config.add_s off, or written before they were).
    """
    add = scores.get("add_s") if isinstance(scores, Mapping) else None
    if not isinstance(add, Mapping) or "per_target" not in add:
        raise DataError(None, "these scores hold no per-target ADD(S) outcomes (add_s.per_target): evaluate with "
                              "Bop19Config(add_s=True)")
    return [dict(r) for r in add["per_target"]]


def ar_label(errors: tuple[str, ...] | list[str]) -> str:
    """What `ar` is for these error types: "AR (BOP 19)" only with VSD, MSSD and MSPD all scored; otherwise
    "mean of AR_MSSD, AR_MSPD (not BOP 19 AR: no VSD)"."""
    scored = [t for t in ERROR_TYPES if t in errors]
    missing = [t for t in ERROR_TYPES if t not in errors]
    if not missing:
        return "AR (BOP 19)"
    names = ", ".join(f"AR_{t.upper()}" for t in scored)
    return f"mean of {names} (not BOP 19 AR: no {', '.join(t.upper() for t in missing)})"


def evaluate_bop19(dataset: BopDataset | str, estimates: Sequence[PoseEstimate], split: str = "test",
                   targets: Iterable[Target] | None = None, config: Bop19Config | None = None,
                   renderer: Renderer | None = None, progress: bool = False) -> dict[str, Any]:
    """Score estimates on a split as BOP 19 does (AR, AR_VSD/MSSD/MSPD, per object) plus ADD(S) figures."""
    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(dataset)
    ev = Bop19Evaluator(ds, split, config, renderer)
    groups = ev.groups(estimates, targets)
    ev.compute_errors(groups, estimates, progress)
    scores = ev.score(groups)
    scores["dataset"] = ds.name
    scores["split"] = split
    scores["n_estimates"] = len(estimates)
    scores["n_estimates_evaluated"] = int(sum(len(g.est_index) for g in groups))
    scores["vsd_delta"] = ev.vsd_delta if "vsd" in ev.config.errors else None
    scores["config"] = ev.config.to_json()
    scores["average_time_per_image"] = average_time_per_image(estimates)
    return scores


def images_not_in_split(estimates: Sequence[PoseEstimate], split: Any) -> list[tuple[int, int]]:
    """(scene_id, im_id) of estimates whose image the split (a keygnet.bop.dataset.Split) does not have, sorted."""
    keys = sorted({(int(e.scene_id), int(e.im_id)) for e in estimates})
    scenes = set(split.scene_ids)
    missing = []
    for sid, im in keys:
        if sid not in scenes or im not in split.scene(sid).camera:
            missing.append((sid, im))
    return missing


def average_time_per_image(estimates: Sequence[PoseEstimate]) -> float:
    """Mean run time over images (BOP 19); -1 when any estimate has no time (-1)."""
    times: dict[tuple[int, int], float] = {}
    for est in estimates:
        times[(est.scene_id, est.im_id)] = est.time
    if not times or any(t < 0 for t in times.values()):
        return -1.0
    return float(np.mean(list(times.values())))
