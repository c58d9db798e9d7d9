"""Visible-surface segments: coloured point clouds of each GT instance, in mm in the object frame, and their cache.

For every GT instance with enough visible pixels that have valid depth, the pixels of its visible mask are
back-projected through pixel centres with K, moved into the object frame with the GT pose, coloured from the
RGB image, cleaned of outliers (points outside the model's bounding box grown by a margin in mm, and points with
too few neighbours within a radius in mm), and resampled to a fixed count (never zero-padded).

The cache is one .npz (see SegmentSet.save). Extraction works scene by scene; each finished scene is written
atomically beside the output (`OUT.parts/`), so an interrupted run resumes without redoing finished scenes. A part
is keyed by everything that determines it (the dataset's location and a stamp of its content, the split, the scene,
the image selection and the extraction settings): a rerun on other data, or with another selection, redoes it.
A run that fails (rather than being interrupted) removes `OUT.parts/`; a run that extracts no segment is an error.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zipfile
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

import numpy as np
from scipy.spatial import cKDTree

from . import version_string
from .bop.dataset import BopDataset, ImageRecord
from .errors import DataError
from .fileio import atomic_path, check_writable, save_npz_atomic
from .geometry import backproject, inverse_transform_points, transform_points

_ARRAY_FIELDS = ("points", "colors", "obj_ids", "scene_ids", "im_ids", "gt_ids", "R_m2c", "t_m2c", "K",
                 "n_visible", "visib_fract")


class SegmentSplit(NamedTuple):
    """A train/validation split of a SegmentSet (disjoint; every object keeps >= 1 training segment).

    train: the training segments (SegmentSet)
    val: the validation segments (SegmentSet, possibly empty)
    """

    train: SegmentSet
    val: SegmentSet


@dataclass
class SegmentSet:
    """S segments of N points: object-frame xyz (S, N, 3) mm, rgb (S, N, 3) in [0, 1], and where they came from."""

    points: np.ndarray  # (S, N, 3) float32 mm, object frame
    colors: np.ndarray  # (S, N, 3) float32 in [0, 1]
    obj_ids: np.ndarray  # (S,) int32
    scene_ids: np.ndarray  # (S,) int32
    im_ids: np.ndarray  # (S,) int32
    gt_ids: np.ndarray  # (S,) int32
    R_m2c: np.ndarray  # (S, 3, 3) float64
    t_m2c: np.ndarray  # (S, 3) float64 mm
    K: np.ndarray  # (S, 3, 3) float64
    n_visible: np.ndarray  # (S,) int32: visible pixels with valid depth before resampling
    visib_fract: np.ndarray  # (S,) float32: visible fraction of the silhouette (-1 when unknown)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_points(self) -> int:
        """Points per segment N."""
        return int(self.points.shape[1]) if self.points.ndim == 3 else 0

    @property
    def object_ids(self) -> list[int]:
        """Distinct object ids present, sorted."""
        return sorted(int(i) for i in np.unique(self.obj_ids))

    def subset(self, index: np.ndarray | Sequence[int]) -> SegmentSet:
        """The segments at `index` (indices or a boolean mask)."""
        index = np.asarray(index)
        return SegmentSet(**{f: getattr(self, f)[index] for f in _ARRAY_FIELDS}, meta=dict(self.meta))

    def of_object(self, obj_id: int) -> SegmentSet:
        """The segments of one object."""
        return self.subset(self.obj_ids == int(obj_id))

    def points_camera(self) -> np.ndarray:
        """Segment points in the camera frame (S, N, 3) mm: R_m2c p + t_m2c."""
        return transform_points(self.points.astype(np.float64), self.R_m2c, self.t_m2c).astype(np.float32)

    def split(self, val_fraction: float, seed: int = 0) -> SegmentSplit:
        """Train/validation split, stratified by object (each object keeps >= 1 training segment); seeded."""
        from .validation import check_number

        check_number("", "val_fraction (--val-fraction)", val_fraction, 0, 1, hi_open=True)
        rng = np.random.default_rng(seed)
        val = np.zeros(len(self), dtype=bool)
        for obj_id in self.object_ids:
            idx = np.flatnonzero(self.obj_ids == obj_id)
            n_val = int(round(val_fraction * len(idx)))
            n_val = min(n_val, len(idx) - 1)
            if n_val > 0:
                val[rng.choice(idx, size=n_val, replace=False)] = True
        return SegmentSplit(self.subset(~val), self.subset(val))

    @staticmethod
    def concatenate(sets: Sequence[SegmentSet], meta: dict[str, Any] | None = None) -> SegmentSet:
        """Concatenate segment sets with the same number of points."""
        sets = [s for s in sets if len(s)]
        if not sets:
            return empty_segments(0, meta)
        return SegmentSet(**{f: np.concatenate([getattr(s, f) for s in sets]) for f in _ARRAY_FIELDS},
                          meta=dict(meta if meta is not None else sets[0].meta))

    def fingerprint(self) -> str:
        """A hash (hex) of the segments' content (points, colours, where they came from): the data's identity."""
        h = hashlib.sha1()
        for f in _ARRAY_FIELDS:
            a = np.ascontiguousarray(getattr(self, f))
            h.update(f"{f}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def save(self, path: str | Path) -> Path:
        """Write the cache as one .npz, atomically (meta as a JSON string)."""
        arrays = {f: getattr(self, f) for f in _ARRAY_FIELDS}
        return save_npz_atomic(path, **arrays, meta=np.array(json.dumps(self.meta)))

    @classmethod
    def load(cls, path: str | Path, allow_empty: bool = False) -> SegmentSet:
        """Read and validate a segment cache; one with no segments is a DataError unless allow_empty.

        A damaged file (truncated, bit-flipped, not a .npz) is a DataError naming it."""
        path = Path(path)
        if not path.is_file():
            raise DataError(path, "segment cache not found (make one with `keygnet segments DATASET --split ... --out ...`)")
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):  # a .npy: one array, not the cache's archive
                raise DataError(path, "not a segment cache: a single array (.npy), not an .npz archive")
            with z:
                missing = [f for f in _ARRAY_FIELDS if f not in z.files]
                if missing:
                    raise DataError(path, f"not a segment cache: missing arrays {missing}")
                arrays = {f: z[f] for f in _ARRAY_FIELDS}
                meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
        except DataError:
            raise
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
            raise DataError(path, f"cannot read segment cache (damaged or not a .npz): {exc}") from None
        s = arrays["points"].shape
        if len(s) != 3 or s[2] != 3:
            raise DataError(path, f"'points' must have shape (S, N, 3), found {s}")
        for f in _ARRAY_FIELDS:
            if arrays[f].shape[0] != s[0]:
                raise DataError(path, f"'{f}' has {arrays[f].shape[0]} rows but 'points' has {s[0]}")
        _check_fields(path, arrays, meta)
        if s[0] == 0 and not allow_empty:
            raise DataError(path, "segment cache holds no segments")
        return cls(**arrays, meta=meta)


#: per-segment shapes after the first axis (None: any length, the point count) and whether the field is an integer id
_FIELD_SHAPES: dict[str, tuple[tuple[int | None, ...], bool]] = {
    "points": ((None, 3), False), "colors": ((None, 3), False), "obj_ids": ((), True), "scene_ids": ((), True),
    "im_ids": ((), True), "gt_ids": ((), True), "R_m2c": ((3, 3), False), "t_m2c": ((3,), False), "K": ((3, 3), False),
    "n_visible": ((), False), "visib_fract": ((), False)}


def _check_fields(path: Path, arrays: Mapping[str, np.ndarray], meta: Any) -> None:
    """The contents of a segment cache's arrays (shapes, dtypes, finite values, rotations, intrinsics, colours in
    [0, 1]) and its meta (a JSON object naming its dataset by a string): a DataError naming the file and field."""
    N = arrays["points"].shape[1]
    for f, (tail, integer) in _FIELD_SHAPES.items():
        a = arrays[f]
        want = tuple(N if d is None else d for d in tail)
        if a.shape[1:] != want:
            raise DataError(path, f"'{f}' must have shape (S{''.join(', ' + str(d) for d in want)}), found {a.shape}")
        kind = np.integer if integer else np.number
        if not np.issubdtype(a.dtype, kind) or a.dtype == np.bool_:
            raise DataError(path, f"'{f}' must hold {'integers' if integer else 'numbers'}, found dtype {a.dtype}")
        if not integer and not np.all(np.isfinite(a)):
            raise DataError(path, f"'{f}' contains NaN or infinite values")
    c = arrays["colors"]
    if c.size and (c.min() < 0 or c.max() > 1):
        raise DataError(path, f"'colors' must be in [0, 1] (found {c.min():g} to {c.max():g}; 0-255 values?)")
    R = arrays["R_m2c"].astype(np.float64)
    if len(R):
        off = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
        bad = np.flatnonzero((off > 1e-2) | (det <= 0))  # real LM-O annotations are off by ~3e-3
        if bad.size:
            i = int(bad[0])
            raise DataError(path, f"'R_m2c' of segment {i} is not a rotation (max |R^T R - I| = {off[i]:.3g}, "
                                  f"det = {det[i]:.3g})")
        K = arrays["K"]
        if np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
            raise DataError(path, "'K' has a focal length <= 0")
    if not isinstance(meta, dict):
        raise DataError(path, f"'meta' must be a JSON object, found {type(meta).__name__}")
    if meta.get("dataset") is not None and not isinstance(meta["dataset"], str):
        raise DataError(path, f"meta 'dataset' must be a path string, found {meta['dataset']!r}")


def dataset_root_of(segments: SegmentSet, override: str | Path | None = None,
                    source: str | Path | None = None) -> Path:
    """The BOP dataset root to read with a segment cache: `override` (e.g. --dataset) when given, else the root the
    cache was made from (its meta "dataset").

    Raises:
        DataError: neither names a dataset (source: the cache file, for the message).
    """
    root = override or segments.meta.get("dataset")
    if not root:
        raise DataError(source, "the segment cache does not name its dataset: pass --dataset ROOT")
    return Path(root)


def empty_segments(num_points: int, meta: dict[str, Any] | None = None) -> SegmentSet:
    """A segment set with no segments."""
    z = lambda *shape, dt=np.float32: np.zeros((0, *shape), dt)  # noqa: E731
    return SegmentSet(z(num_points, 3), z(num_points, 3), z(dt=np.int32), z(dt=np.int32), z(dt=np.int32),
                      z(dt=np.int32), z(3, 3, dt=np.float64), z(3, dt=np.float64), z(3, 3, dt=np.float64),
                      z(dt=np.int32), z(), meta=dict(meta or {}))


@dataclass(frozen=True)
class SegmentConfig:
    """How segments are extracted (lengths in mm)."""

    num_points: int = 1024
    min_visible: int = 100
    bbox_margin_mm: float = 10.0
    radius_mm: float = 10.0
    min_neighbors: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        from .validation import check_number

        check_number("SegmentConfig", "num_points", self.num_points, 1, integer=True)
        check_number("SegmentConfig", "min_visible", self.min_visible, 1, integer=True)
        check_number("SegmentConfig", "bbox_margin_mm", self.bbox_margin_mm, 0)
        check_number("SegmentConfig", "radius_mm", self.radius_mm, 0, lo_open=True)
        check_number("SegmentConfig", "min_neighbors", self.min_neighbors, 0, integer=True)
        check_number("SegmentConfig", "seed", self.seed, 0, integer=True)

    def key(self) -> str:
        """A short hash of the settings (parts written under other settings are not reused)."""
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


def remove_outliers(points_obj: np.ndarray, bbox_min: np.ndarray, bbox_max: np.ndarray, margin_mm: float,
                    radius_mm: float, min_neighbors: int) -> np.ndarray:
    """Keep mask (M,) of object-frame points (M, 3) mm: inside the model box grown by margin, with enough neighbours."""
    keep = inside_box(points_obj, bbox_min, bbox_max, margin_mm)
    idx = np.flatnonzero(keep)
    if min_neighbors > 0 and len(idx) > min_neighbors:
        keep[idx] = has_neighbors(cKDTree(points_obj[idx]), points_obj[idx], radius_mm, min_neighbors)
    return keep


def inside_box(points: np.ndarray, bbox_min: np.ndarray, bbox_max: np.ndarray, margin_mm: float) -> np.ndarray:
    """Mask (M,) of points (M, 3) mm inside the box [bbox_min, bbox_max] grown by margin_mm."""
    return np.all((points >= bbox_min - margin_mm) & (points <= bbox_max + margin_mm), axis=1)


def has_neighbors(tree: cKDTree, query: np.ndarray, radius_mm: float, min_neighbors: int) -> np.ndarray:
    """Mask (Q,) of query points (members of the tree's cloud) with >= min_neighbors other points within radius."""
    # at least min_neighbors others within radius <=> the (min_neighbors + 1)-th nearest point, counting the
    # point itself, lies within radius
    dist, _ = tree.query(query, k=min_neighbors + 1, distance_upper_bound=radius_mm * (1 + 1e-9))
    return np.isfinite(dist[:, -1])


def sample_inliers(points_obj: np.ndarray, bbox_min: np.ndarray, bbox_max: np.ndarray, config: SegmentConfig,
                   rng: np.random.Generator) -> np.ndarray | None:
    """Indices (N,) of config.num_points inlier points, or None when fewer than config.min_visible remain.

    Same result as `remove_outliers` followed by `resample_indices`, but the neighbour test runs only on as many
    randomly ordered candidates as are needed (the tree holds every point in the box).
    """
    box = np.flatnonzero(inside_box(points_obj, bbox_min, bbox_max, config.bbox_margin_mm))
    if len(box) < config.min_visible:
        return None
    order = box[rng.permutation(len(box))]
    if config.min_neighbors <= 0 or len(box) <= config.min_neighbors:
        kept = order
    else:
        tree = cKDTree(points_obj[box])
        kept_parts, n_kept, start, chunk = [], 0, 0, max(2 * config.num_points, config.min_visible)
        while start < len(order) and n_kept < config.num_points:
            cand = order[start:start + chunk]
            ok = cand[has_neighbors(tree, points_obj[cand], config.radius_mm, config.min_neighbors)]
            kept_parts.append(ok)
            n_kept += len(ok)
            start += len(cand)
        kept = np.concatenate(kept_parts)
        if start < len(order) and n_kept >= config.num_points:
            kept = kept[:config.num_points]
        elif len(kept) < config.min_visible:
            return None
    if len(kept) >= config.num_points:
        return kept[:config.num_points]
    return kept[resample_indices(len(kept), config.num_points, rng)]


def resample_indices(n_available: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """n indices into n_available points: without replacement when possible, else all points plus random repeats."""
    if n_available <= 0:
        raise ValueError("cannot resample an empty point set")
    if n_available >= n:
        return rng.choice(n_available, size=n, replace=False)
    extra = rng.choice(n_available, size=n - n_available, replace=True)
    return rng.permutation(np.concatenate([np.arange(n_available), extra]))


def instance_rng(seed: int, scene_id: int, im_id: int, gt_id: int) -> np.random.Generator:
    """A generator that depends only on the seed and the instance (so any worker order gives the same bytes)."""
    return np.random.default_rng([int(seed), int(scene_id), int(im_id), int(gt_id)])


@dataclass
class ImageSegments:
    """The segments extracted from one image, and what was skipped (gt index -> reason)."""

    segments: SegmentSet
    skipped: dict[int, str]


def extract_image(rec: ImageRecord, config: SegmentConfig, infos: dict[int, Any]) -> ImageSegments:
    """Segments of every GT instance of one image with >= config.min_visible visible pixels with valid depth."""
    depth = rec.depth()
    rgb = None
    rows: list[dict[str, Any]] = []
    skipped: dict[int, str] = {}
    for gi, gt in enumerate(rec.gts):
        mask = rec.mask_visib(gi)
        if mask.shape != depth.shape:
            raise DataError(rec.mask_visib_path(gi), f"mask is {mask.shape[::-1]} but depth is {depth.shape[::-1]} (w x h)")
        vs, us = np.nonzero(mask & (depth > 0))
        if len(vs) < config.min_visible:
            skipped[gi] = f"{len(vs)} visible pixels with depth < {config.min_visible}"
            continue
        info = infos[gt.obj_id]
        pc = backproject(depth[vs, us], rec.K, us, vs)
        po = inverse_transform_points(pc, gt.R, gt.t)
        sel = sample_inliers(po, info.min_xyz, info.max_xyz, config,
                             instance_rng(config.seed, rec.scene_id, rec.im_id, gi))
        if sel is None:
            skipped[gi] = f"fewer than {config.min_visible} points left after outlier removal"
            continue
        if rgb is None:
            rgb = rec.rgb()
            if rgb.shape[:2] != depth.shape:
                raise DataError(rec.rgb_path(), f"colour image is {rgb.shape[1::-1]} but depth is {depth.shape[::-1]}")
        po, cols = po[sel], rgb[vs[sel], us[sel]].astype(np.float32) / 255.0
        vf = rec.gt_infos[gi].visib_fract if rec.gt_infos is not None else -1.0
        rows.append(dict(points=po.astype(np.float32), colors=cols, obj_id=gt.obj_id, gt_id=gi,
                         R=gt.R, t=gt.t, n_visible=len(vs), visib_fract=vf))
    n = len(rows)
    seg = SegmentSet(
        points=np.stack([r["points"] for r in rows]) if n else np.zeros((0, config.num_points, 3), np.float32),
        colors=np.stack([r["colors"] for r in rows]) if n else np.zeros((0, config.num_points, 3), np.float32),
        obj_ids=np.array([r["obj_id"] for r in rows], np.int32),
        scene_ids=np.full(n, rec.scene_id, np.int32), im_ids=np.full(n, rec.im_id, np.int32),
        gt_ids=np.array([r["gt_id"] for r in rows], np.int32),
        R_m2c=np.array([r["R"] for r in rows], np.float64).reshape(n, 3, 3),
        t_m2c=np.array([r["t"] for r in rows], np.float64).reshape(n, 3),
        K=np.repeat(rec.K[None], n, axis=0), n_visible=np.array([r["n_visible"] for r in rows], np.int32),
        visib_fract=np.array([r["visib_fract"] for r in rows], np.float32))
    return ImageSegments(seg, skipped)


def _scene_task(args: tuple[str, str, int, SegmentConfig, Path | None, int | None, str]
                ) -> tuple[int, int, int, SegmentSet]:
    """Worker: extract one scene (optionally writing its part file); returns (scene, images, skipped, segments)."""
    root, split, scene_id, config, part_path, max_images, part_key = args
    ds = BopDataset(root)
    scene = ds.split(split).scene(scene_id)
    infos = ds.models_info
    sets, n_skipped = [], 0
    im_ids = scene.im_ids if max_images is None else scene.im_ids[:max_images]
    for im_id in im_ids:
        res = extract_image(scene.image(im_id), config, infos)
        sets.append(res.segments)
        n_skipped += len(res.skipped)
    seg = SegmentSet.concatenate(sets) if sets else empty_segments(config.num_points)
    if part_path is not None:
        seg.meta = {"config_key": config.key(), "part_key": part_key, "images": len(im_ids), "skipped": n_skipped}
        seg.save(part_path)
    return scene_id, len(im_ids), n_skipped, seg


_STAMPED_FOLDERS = ("rgb", "gray", "depth", "mask_visib")
_STAMPED_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")


def _file_stamp(h: "hashlib._Hash", path: Path) -> None:
    """Fold a file's name, size and modification time (ns) into h (a missing file counts too)."""
    try:
        st = path.stat()
        h.update(f"{path.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    except FileNotFoundError:
        h.update(f"{path.name}:-;".encode())


def scene_stamp(scene_path: Path) -> str:
    """A stamp (hex) of a scene's content: its JSON files' bytes and every image file's name, size and mtime."""
    h = hashlib.sha1()
    for name in _STAMPED_FILES:
        p = scene_path / name
        h.update(name.encode() + (p.read_bytes() if p.is_file() else b"-"))
    for folder in _STAMPED_FOLDERS:
        d = scene_path / folder
        if d.is_dir():
            with os.scandir(d) as it:
                entries = sorted((e.name, e.stat()) for e in it if e.is_file())
            h.update(folder.encode() + "".join(f"{n}:{s.st_size}:{s.st_mtime_ns};" for n, s in entries).encode())
    return h.hexdigest()


def dataset_stamp(ds: BopDataset) -> str:
    """A stamp (hex) of what every scene's segments depend on besides the scene: models_info.json's bytes."""
    p = ds.root / "models" / "models_info.json"
    return hashlib.sha1(p.read_bytes() if p.is_file() else b"-").hexdigest()


def part_key(dataset_root: Path, data_stamp: str, split: str, scene_id: int, stamp: str,
             max_images: int | None, config: SegmentConfig) -> str:
    """The key of one scene's part: everything that determines its segments (hex, 16 characters)."""
    ident = {"dataset": str(Path(dataset_root).resolve()), "dataset_stamp": data_stamp, "split": split,
             "scene": int(scene_id), "scene_stamp": stamp, "max_images": max_images, "config": asdict(config)}
    return hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def extract_segments(dataset_root: str | Path, split: str, config: SegmentConfig = SegmentConfig(),
                     out: str | Path | None = None, workers: int = 1, scene_ids: Iterable[int] | None = None,
                     max_images_per_scene: int | None = None, progress: bool = True) -> SegmentSet:
    """Extract the segments of a split (all scenes, or scene_ids), in parallel worker processes.

    With `out`, finished scenes are kept in `out.parts/` and reused by a rerun on the same data with the same
    selection and settings (see `part_key`); the merged cache is written atomically to `out` and the parts are
    removed. `out` is checked writable before any work. No segment at all is a DataError (nothing is written).
    """
    from tqdm import tqdm

    from .validation import check_number

    check_number("", "workers", workers, 1, integer=True)
    check_number("", "max_images_per_scene", max_images_per_scene, 1, integer=True, allow_none=True)
    if out is not None:
        check_writable(out)
    ds = BopDataset(dataset_root)
    sp = ds.split(split)
    ids = sp.scene_ids if scene_ids is None else [int(s) for s in scene_ids]
    if not ids:
        raise DataError(sp.path, "split has no scene folders")
    for sid in ids:  # fail early, in this process, on a scene without masks
        scene = sp.scene(sid)
        first = scene.image(scene.im_ids[0]) if scene.im_ids else None
        if first is not None and first.gts and not first.has_masks(visib=True):
            raise DataError(first.mask_visib_path(0).parent,
                            f"visible masks missing; derive them with `keygnet masks {ds.root} --split {split}`")
    parts_dir = None if out is None else Path(str(out) + ".parts")
    done: dict[int, SegmentSet] = {}
    todo = []
    keys: dict[int, str] = {}
    if parts_dir is not None:
        data_stamp = dataset_stamp(ds)
        keys = {sid: part_key(ds.root, data_stamp, split, sid, scene_stamp(sp.scene(sid).path),
                              max_images_per_scene, config) for sid in ids}
    wanted = {f"scene_{sid:06d}_{k}.npz" for sid, k in keys.items()}
    if parts_dir is not None and parts_dir.is_dir():
        for stale in parts_dir.glob("scene_*.npz"):  # parts of other data, selections or settings
            if stale.name not in wanted:
                stale.unlink()
    for sid in ids:
        part = None if parts_dir is None else parts_dir / f"scene_{sid:06d}_{keys[sid]}.npz"
        if part is not None and part.is_file():
            try:
                seg = SegmentSet.load(part, allow_empty=True)
                if seg.meta.get("part_key") == keys[sid]:
                    done[sid] = seg
                    continue
            except DataError:
                pass
            part.unlink()  # a damaged or foreign part is redone
        todo.append((str(ds.root), split, sid, config, part, max_images_per_scene, keys.get(sid, "")))
    created = parts_dir is not None and not parts_dir.exists()
    if parts_dir is not None:
        parts_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(ids), initial=len(done), desc=f"segments {ds.name}/{split}", unit="scene",
               disable=not progress)
    try:
        if workers > 1 and len(todo) > 1:
            from .procs import die_with_parent

            with ProcessPoolExecutor(max_workers=workers, initializer=die_with_parent) as pool:
                for sid, _, _, seg in pool.map(_scene_task, todo):
                    done[sid] = seg
                    bar.update(1)
        else:
            for task in todo:
                sid, _, _, seg = _scene_task(task)
                done[sid] = seg
                bar.update(1)
        bar.close()
        meta = {"dataset": str(ds.root.resolve()), "dataset_name": ds.name, "split": split, "scene_ids": ids,
                "max_images_per_scene": max_images_per_scene, "config": asdict(config), "version": version_string()}
        result = SegmentSet.concatenate([done[s] for s in ids], meta=meta)
        result.meta = meta
        if not len(result):
            raise DataError(sp.path, f"no segments: every GT instance of scenes {ids} has fewer than "
                                     f"{config.min_visible} visible pixels with depth (or no GT); nothing written")
        if out is not None:
            result.save(out)
    except KeyboardInterrupt:  # interrupted: the finished parts stay for a rerun
        bar.close()
        if created and parts_dir is not None and not any(parts_dir.iterdir()):
            parts_dir.rmdir()
        raise
    except BaseException:  # failed: no stale parts are left behind
        bar.close()
        if parts_dir is not None:
            shutil.rmtree(parts_dir, ignore_errors=True)
        raise
    if parts_dir is not None:
        shutil.rmtree(parts_dir, ignore_errors=True)
    return result


def cached_segments(dataset_root: str | Path, split: str, config: SegmentConfig, out: str | Path, workers: int = 1,
                    progress: bool = True) -> SegmentSet:
    """The segments of a split from the cache `out` when it was made from this dataset and split with this config;
    otherwise extracted (`extract_segments`, resumable) and cached there."""
    out = Path(out)
    if out.is_file():
        seg = SegmentSet.load(out)
        m = seg.meta
        if (m.get("config") == asdict(config) and m.get("dataset") == str(Path(dataset_root).resolve())
                and m.get("split") == split):
            return seg
    return extract_segments(dataset_root, split, config, out=out, workers=workers, progress=progress)


def summarize(segments: SegmentSet) -> list[dict[str, Any]]:
    """Per-object rows (obj_id, instances, points, mean visible fraction, mean visible pixels) plus an 'all' row."""
    rows = []
    for obj_id in segments.object_ids:
        s = segments.of_object(obj_id)
        vf = s.visib_fract[s.visib_fract >= 0]
        rows.append({"obj_id": obj_id, "instances": len(s), "points": len(s) * s.num_points,
                     "visib_fract": float(vf.mean()) if len(vf) else float("nan"),
                     "visible_px": float(s.n_visible.mean())})
    vf = segments.visib_fract[segments.visib_fract >= 0]
    rows.append({"obj_id": "all", "instances": len(segments), "points": len(segments) * segments.num_points,
                 "visib_fract": float(vf.mean()) if len(vf) else float("nan"),
                 "visible_px": float(segments.n_visible.mean()) if len(segments) else float("nan")})
    return rows


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, samples: int = 400_000,
                      seed: int = 0) -> np.ndarray:
    """Distance (M,) mm from points (M, 3) to a mesh surface, approximated by dense area-uniform surface samples."""
    from .bop.models import ObjectModel

    dense, _ = ObjectModel(-1, vertices, faces, None, None).sample_surface(samples, seed)
    d, _ = cKDTree(dense).query(points)
    return d


def write_summary_markdown(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """Write the summary rows as a markdown table."""
    lines = ["| object | instances | points | visible fraction | visible px |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['obj_id']} | {r['instances']} | {r['points']} | {r['visib_fract']:.3f} | {r['visible_px']:.0f} |")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path
