"""A lazy reader of BOP-format datasets: models, splits, scenes, cameras, GT poses, images and masks.

Nothing is read until asked for: listing splits and scenes only lists folders, a scene's JSON files are read
on first access, and images are read only by the ImageRecord methods that return pixels.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import DataError
from ..fileio import read_json
from . import images as imgio
from .models import ModelInfo, ObjectModel, read_model, read_models_info

#: Folders that hold the object models, in order of preference for each purpose.
MODEL_DIRS = ("models",)
EVAL_MODEL_DIRS = ("models_eval", "models")

#: Split folders of the BOP core datasets (any other folder with scene sub-folders is a split too).
KNOWN_SPLITS = (
    "train_pbr", "train_real", "train_primesense", "train_synt", "train_render_reconst", "train",
    "val", "test", "test_primesense", "test_all",
)


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and p.name.isdigit()


@dataclass(frozen=True)
class CameraInfo:
    """Per-image camera: intrinsics K (3, 3), depth_scale (mm per raw unit), optional world-to-camera pose."""

    K: np.ndarray
    depth_scale: float
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None
    elev: float | None = None
    mode: int | None = None

    def to_json(self) -> dict[str, Any]:
        """The scene_camera.json entry of this camera."""
        out: dict[str, Any] = {"cam_K": np.asarray(self.K, float).reshape(-1).tolist(), "depth_scale": float(self.depth_scale)}
        if self.R_w2c is not None:
            out["cam_R_w2c"] = np.asarray(self.R_w2c, float).reshape(-1).tolist()
            out["cam_t_w2c"] = np.asarray(self.t_w2c, float).reshape(-1).tolist()
        return out


@dataclass(frozen=True)
class GtPose:
    """One GT instance: object id and model-to-camera pose, R (3, 3) row-major, t (3,) mm."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray

    def to_json(self) -> dict[str, Any]:
        """The scene_gt.json entry of this instance."""
        return {"cam_R_m2c": np.asarray(self.R, float).reshape(-1).tolist(),
                "cam_t_m2c": np.asarray(self.t, float).reshape(-1).tolist(), "obj_id": int(self.obj_id)}


@dataclass(frozen=True)
class GtInfo:
    """One scene_gt_info.json entry: boxes (x, y, w, h) and pixel counts, as the BOP toolkit defines them."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def to_json(self) -> dict[str, Any]:
        """The scene_gt_info.json entry."""
        return {"bbox_obj": [int(v) for v in self.bbox_obj], "bbox_visib": [int(v) for v in self.bbox_visib],
                "px_count_all": int(self.px_count_all), "px_count_valid": int(self.px_count_valid),
                "px_count_visib": int(self.px_count_visib), "visib_fract": float(self.visib_fract)}


@dataclass(frozen=True)
class Target:
    """One entry of test_targets_bop19.json."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def _floats(entry: dict, key: str, n: int, path: Path, where: str) -> np.ndarray:
    if key not in entry:
        raise DataError(path, f"{where}: missing {key!r}")
    try:
        arr = np.array(entry[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DataError(path, f"{where}: {key!r} must be a list of numbers") from None
    if arr.size != n:
        raise DataError(path, f"{where}: {key!r} must have {n} numbers, found {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise DataError(path, f"{where}: {key!r} contains NaN or infinite values")
    return arr


def _im_key(key: str, path: Path) -> int:
    try:
        return int(key)
    except ValueError:
        raise DataError(path, f"image id {key!r} is not an integer") from None


def parse_scene_camera(data: Any, path: Path) -> dict[int, CameraInfo]:
    """Validate scene_camera.json content into {im_id: CameraInfo}."""
    if not isinstance(data, dict):
        raise DataError(path, "scene_camera.json must map image ids to camera entries")
    out = {}
    for key, entry in data.items():
        im_id = _im_key(key, path)
        where = f"image {im_id}"
        if not isinstance(entry, dict):
            raise DataError(path, f"{where}: entry must be an object")
        K = _floats(entry, "cam_K", 9, path, where).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DataError(path, f"{where}: cam_K focal lengths must be positive")
        if "depth_scale" not in entry:  # BOP requires it; a default would silently rescale the depth
            raise DataError(path, f"{where}: missing 'depth_scale' (mm per raw depth unit, e.g. 0.1 for LM-O)")
        ds = entry["depth_scale"]
        if isinstance(ds, bool) or not isinstance(ds, (int, float)):
            raise DataError(path, f"{where}: 'depth_scale' must be a number, found {ds!r}")
        ds = float(ds)
        if not np.isfinite(ds) or ds <= 0:
            raise DataError(path, f"{where}: depth_scale must be positive, found {ds}")
        R_w2c = t_w2c = None
        if "cam_R_w2c" in entry and "cam_t_w2c" in entry:
            R_w2c = _floats(entry, "cam_R_w2c", 9, path, where).reshape(3, 3)
            t_w2c = _floats(entry, "cam_t_w2c", 3, path, where)
        out[im_id] = CameraInfo(K, ds, R_w2c, t_w2c, entry.get("elev"), entry.get("mode"))
    return dict(sorted(out.items()))


def parse_scene_gt(data: Any, path: Path, known_obj_ids: set[int] | None = None) -> dict[int, list[GtPose]]:
    """Validate scene_gt.json content into {im_id: [GtPose, ...]} (order = gt index)."""
    if not isinstance(data, dict):
        raise DataError(path, "scene_gt.json must map image ids to lists of GT poses")
    out = {}
    for key, entries in data.items():
        im_id = _im_key(key, path)
        if not isinstance(entries, list):
            raise DataError(path, f"image {im_id}: GT entry must be a list")
        gts = []
        for gi, e in enumerate(entries):
            where = f"image {im_id}, gt {gi}"
            if not isinstance(e, dict) or "obj_id" not in e:
                raise DataError(path, f"{where}: missing 'obj_id'")
            obj_id = int(e["obj_id"])
            if known_obj_ids is not None and obj_id not in known_obj_ids:
                raise DataError(path, f"{where}: object id {obj_id} is not in models_info.json")
            R = _floats(e, "cam_R_m2c", 9, path, where).reshape(3, 3)
            t = _floats(e, "cam_t_m2c", 3, path, where)
            gts.append(GtPose(obj_id, R, t))
        out[im_id] = gts
    return dict(sorted(out.items()))


def parse_scene_gt_info(data: Any, path: Path) -> dict[int, list[GtInfo]]:
    """Validate scene_gt_info.json content into {im_id: [GtInfo, ...]}."""
    if not isinstance(data, dict):
        raise DataError(path, "scene_gt_info.json must map image ids to lists of entries")
    out = {}
    for key, entries in data.items():
        im_id = _im_key(key, path)
        infos = []
        for gi, e in enumerate(entries):
            try:
                infos.append(GtInfo(tuple(int(v) for v in e["bbox_obj"]), tuple(int(v) for v in e["bbox_visib"]),
                                    int(e["px_count_all"]), int(e["px_count_valid"]), int(e["px_count_visib"]),
                                    float(e["visib_fract"])))
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(path, f"image {im_id}, gt {gi}: bad or missing field ({exc})") from None
        out[im_id] = infos
    return dict(sorted(out.items()))


class BopDataset:
    """A BOP dataset root: `models/`, `models_eval/`, split folders with scene folders."""

    def __init__(self, root: str | Path, models_dir: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(self.root, "dataset folder not found")
        if models_dir is None:
            found = [d for d in MODEL_DIRS if (self.root / d).is_dir()]
            if not found:
                raise DataError(self.root / "models", "models folder not found (a BOP dataset has models/)")
            models_dir = found[0]
        self.models_dir = self.root / models_dir
        self._models: dict[tuple[int, bool], ObjectModel] = {}

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r})"

    @property
    def name(self) -> str:
        """Dataset name (the root folder's name, e.g. 'lmo')."""
        return self.root.name

    @property
    def visib_delta(self) -> float:
        """BOP's visibility tolerance delta in mm: 5 for ITODD, 15 otherwise."""
        return 5.0 if "itodd" in self.name.lower() else 15.0

    @functools.cached_property
    def models_info(self) -> dict[int, ModelInfo]:
        """{obj_id: ModelInfo} from models/models_info.json."""
        return read_models_info(self.models_dir / "models_info.json")

    @property
    def obj_ids(self) -> list[int]:
        """Object ids of the dataset, sorted."""
        return list(self.models_info)

    def model_path(self, obj_id: int, eval: bool = False) -> Path:
        """Path of obj_{id:06d}.ply in models/ (or models_eval/ when eval, falling back to models/)."""
        dirs = [self.root / d for d in EVAL_MODEL_DIRS] if eval else [self.models_dir]
        for d in dirs:
            p = d / f"obj_{obj_id:06d}.ply"
            if p.is_file():
                return p
        return dirs[0] / f"obj_{obj_id:06d}.ply"

    def model(self, obj_id: int, eval: bool = False) -> ObjectModel:
        """The mesh of an object (cached); eval=True reads models_eval/ as the BOP metrics do."""
        obj_id = int(obj_id)
        if obj_id not in self.models_info:
            raise DataError(self.models_dir / "models_info.json", f"object id {obj_id} is not listed")
        key = (obj_id, bool(eval))
        if key not in self._models:
            self._models[key] = read_model(self.model_path(obj_id, eval), obj_id)
        return self._models[key]

    def splits(self) -> list[str]:
        """Names of split folders (folders holding numbered scene folders), known BOP splits first."""
        names = []
        for p in sorted(self.root.iterdir()):
            if p.is_dir() and p.name not in ("models", "models_eval", "models_cad", "models_reconst"):
                with os.scandir(p) as it:
                    if any(e.is_dir() and e.name.isdigit() for e in it):
                        names.append(p.name)
        order = {n: i for i, n in enumerate(KNOWN_SPLITS)}
        return sorted(names, key=lambda n: (order.get(n, len(order)), n))

    def split(self, name: str) -> Split:
        """One split by folder name (e.g. 'test', 'train_pbr'): one folder of the root, never a path out of it."""
        from ..validation import check_path_component

        check_path_component(name, "split name (--split)")
        path = self.root / name
        if not path.is_dir():
            avail = ", ".join(self.splits()) or "none"
            raise DataError(path, f"split folder not found (splits present: {avail})")
        return Split(self, name, path)

    def test_targets(self, filename: str = "test_targets_bop19.json") -> list[Target]:
        """The BOP test targets (scene_id, im_id, obj_id, inst_count)."""
        path = self.root / filename
        data = read_json(path)
        if not isinstance(data, list):
            raise DataError(path, "test targets must be a list of entries")
        out = []
        for i, e in enumerate(data):
            try:
                out.append(Target(int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"]), int(e["inst_count"])))
            except (KeyError, TypeError, ValueError):
                raise DataError(path, f"entry {i}: needs integer scene_id, im_id, obj_id, inst_count") from None
        return out


class Split:
    """A split folder of a dataset: numbered scene folders."""

    def __init__(self, dataset: BopDataset, name: str, path: Path):
        self.dataset = dataset
        self.name = name
        self.path = path
        self._scenes: dict[int, Scene] = {}

    def __repr__(self) -> str:
        return f"Split({self.dataset.name}/{self.name})"

    @functools.cached_property
    def scene_ids(self) -> list[int]:
        """Scene ids present (folder names), sorted; reads no file."""
        with os.scandir(self.path) as it:
            return sorted(int(e.name) for e in it if e.is_dir() and e.name.isdigit())

    def scene(self, scene_id: int) -> Scene:
        """One scene (its JSON files are read on first use)."""
        scene_id = int(scene_id)
        if scene_id not in self._scenes:
            path = self.path / f"{scene_id:06d}"
            if not path.is_dir():
                raise DataError(path, "scene folder not found")
            self._scenes[scene_id] = Scene(self, scene_id, path)
        return self._scenes[scene_id]

    def scenes(self) -> Iterator[Scene]:
        """All scenes in id order."""
        for sid in self.scene_ids:
            yield self.scene(sid)

    def images(self) -> Iterator[ImageRecord]:
        """Every image record of the split, scene by scene (reads JSON, never pixels)."""
        for scene in self.scenes():
            for im_id in scene.im_ids:
                yield scene.image(im_id)

    def num_images(self) -> int:
        """Number of images (reads each scene_camera.json)."""
        return sum(len(s.im_ids) for s in self.scenes())


class Scene:
    """A scene folder: scene_camera.json, scene_gt.json, scene_gt_info.json and image folders."""

    def __init__(self, split: Split, scene_id: int, path: Path):
        self.split = split
        self.scene_id = scene_id
        self.path = path

    def __repr__(self) -> str:
        return f"Scene({self.split.dataset.name}/{self.split.name}/{self.scene_id:06d})"

    @functools.cached_property
    def camera(self) -> dict[int, CameraInfo]:
        """{im_id: CameraInfo} from scene_camera.json."""
        p = self.path / "scene_camera.json"
        return parse_scene_camera(read_json(p), p)

    @functools.cached_property
    def gt(self) -> dict[int, list[GtPose]]:
        """{im_id: [GtPose]} from scene_gt.json (empty when the split has no GT, as BOP test splits may)."""
        p = self.path / "scene_gt.json"
        if not p.exists():
            return {}
        return parse_scene_gt(read_json(p), p, set(self.split.dataset.models_info))

    @property
    def has_gt_info(self) -> bool:
        """True when scene_gt_info.json exists."""
        return (self.path / "scene_gt_info.json").is_file()

    @functools.cached_property
    def gt_info(self) -> dict[int, list[GtInfo]] | None:
        """{im_id: [GtInfo]} from scene_gt_info.json, or None when the file is absent."""
        p = self.path / "scene_gt_info.json"
        if not p.exists():
            return None
        return parse_scene_gt_info(read_json(p), p)

    @functools.cached_property
    def im_ids(self) -> list[int]:
        """Image ids listed in scene_camera.json, sorted. An image of scene_gt.json that scene_camera.json does not
        list is an error (DataError naming scene_camera.json): skipping it would silently drop its instances."""
        cams = self.camera
        missing = sorted(set(self.gt) - set(cams))
        if missing:
            raise DataError(self.path / "scene_camera.json",
                            f"image {missing[0]} of scene_gt.json is not listed"
                            + (f" ({len(missing)} images)" if len(missing) > 1 else ""))
        return list(cams)

    @functools.cached_property
    def color_dir(self) -> Path:
        """rgb/ or, for gray-only datasets such as ITODD, gray/."""
        for d in ("rgb", "gray"):
            if (self.path / d).is_dir():
                return self.path / d
        return self.path / "rgb"

    def image(self, im_id: int) -> ImageRecord:
        """One image record (camera, GT poses, GT info); reads no pixels."""
        im_id = int(im_id)
        if im_id not in self.camera:
            raise DataError(self.path / "scene_camera.json", f"image {im_id} is not listed")
        gts = self.gt.get(im_id, [])
        infos = None
        if self.gt_info is not None:
            infos = self.gt_info.get(im_id)
            if infos is not None and len(infos) != len(gts):
                raise DataError(self.path / "scene_gt_info.json",
                                f"image {im_id}: {len(infos)} entries but scene_gt.json lists {len(gts)} GTs")
        return ImageRecord(self, im_id, self.camera[im_id], tuple(gts), None if infos is None else tuple(infos))


@dataclass(frozen=True)
class ImageRecord:
    """One image of a scene: camera, GT poses and info, and accessors for its pixels."""

    scene: Scene = field(repr=False)
    im_id: int
    camera: CameraInfo = field(repr=False)
    gts: tuple[GtPose, ...] = field(repr=False)
    gt_infos: tuple[GtInfo, ...] | None = field(repr=False)

    @property
    def scene_id(self) -> int:
        """Scene id."""
        return self.scene.scene_id

    @property
    def K(self) -> np.ndarray:
        """Intrinsics (3, 3) of this image."""
        return self.camera.K

    @property
    def depth_scale(self) -> float:
        """mm per raw depth unit."""
        return self.camera.depth_scale

    @property
    def stem(self) -> str:
        """File stem {im_id:06d}."""
        return f"{self.im_id:06d}"

    def rgb_path(self) -> Path:
        """Path of the colour (or gray) image; DataError when absent."""
        p = imgio.find_image(self.scene.color_dir, self.stem, imgio.RGB_EXTENSIONS)
        if p is None:
            raise DataError(self.scene.color_dir / f"{self.stem}.png",
                            f"image {self.im_id} is listed in scene_camera.json but its colour file is absent")
        return p

    def depth_path(self) -> Path:
        """Path of the depth image; DataError when absent."""
        folder = self.scene.path / "depth"
        p = imgio.find_image(folder, self.stem, imgio.DEPTH_EXTENSIONS)
        if p is None:
            raise DataError(folder / f"{self.stem}.png",
                            f"image {self.im_id} is listed in scene_camera.json but its depth file is absent")
        return p

    def rgb(self) -> np.ndarray:
        """Colour image (H, W, 3) uint8."""
        return imgio.read_rgb(self.rgb_path())

    def depth(self) -> np.ndarray:
        """Depth (H, W) float64 in mm (raw x depth_scale); 0 where there is no measurement."""
        p = self.depth_path()
        raw = imgio.read_depth_raw(p)
        d = raw.astype(np.float64) * self.depth_scale
        if not np.all(np.isfinite(d)):
            raise DataError(p, "depth contains NaN or infinite values")
        if np.any(d < 0):
            raise DataError(p, "depth contains negative values")
        return d

    def _mask_path(self, kind: str, gt_idx: int) -> Path:
        return self.scene.path / kind / f"{self.stem}_{gt_idx:06d}.png"

    def mask_path(self, gt_idx: int) -> Path:
        """Path of mask/{im:06d}_{gt:06d}.png (full silhouette)."""
        return self._mask_path("mask", gt_idx)

    def mask_visib_path(self, gt_idx: int) -> Path:
        """Path of mask_visib/{im:06d}_{gt:06d}.png (visible part)."""
        return self._mask_path("mask_visib", gt_idx)

    def has_masks(self, visib: bool = True) -> bool:
        """True when every GT of this image has its mask file."""
        f = self.mask_visib_path if visib else self.mask_path
        return all(f(i).is_file() for i in range(len(self.gts)))

    def _read_mask(self, kind: str, gt_idx: int) -> np.ndarray:
        if not 0 <= gt_idx < len(self.gts):
            raise DataError(self.scene.path / "scene_gt.json", f"image {self.im_id} has no gt index {gt_idx}")
        p = self._mask_path(kind, gt_idx)
        if not p.is_file():
            raise DataError(p, f"{kind} of GT {gt_idx} (object {self.gts[gt_idx].obj_id}) is missing; "
                               f"derive masks with `keygnet masks {self.scene.split.dataset.root} "
                               f"--split {self.scene.split.name}`")
        return imgio.read_mask(p)

    def mask(self, gt_idx: int) -> np.ndarray:
        """Full silhouette mask (H, W) bool of GT gt_idx."""
        return self._read_mask("mask", gt_idx)

    def mask_visib(self, gt_idx: int) -> np.ndarray:
        """Visible mask (H, W) bool of GT gt_idx."""
        return self._read_mask("mask_visib", gt_idx)
