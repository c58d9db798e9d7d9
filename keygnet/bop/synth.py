"""Synthetic BOP datasets: the real LM-O models and procedural shapes, posed on a table, rendered by ray casting.

Per image, several objects (3-6 by default, distinct ids) are placed at random orientations, resting on or
floating just above a textured table (the world plane z = 0, world frame in mm), packed closely without touching
each other so that they occlude one another from most views. A camera looks at the group from a random azimuth,
elevation (15-75 deg), roll and distance such that every object point lies 0.4-1.5 m in front of it. RGB is
Lambert + ambient shading of the interpolated vertex colours (and normals) with one directional light, plus
pixel noise; depth is the exact ray-cast depth (optionally with Gaussian noise), stored as 16-bit PNG with
``depth_scale`` mm per unit; pixels that see neither an object nor the table have depth 0. Masks and
scene_gt_info.json are derived from the stored depth with BOP's rule (keygnet.bop.masks).

Optional clutter and sensor effects (all off by default, and then the output is byte for byte what it was before
they existed): ``distractors`` procedural shapes per image that are not GT (in rgb and depth, not in scene_gt),
placed between the camera and the GT objects so they occlude them; ``plane``, a textured wall behind the
objects; ``sensor``, a depth-sensor model (keygnet.bop.sensor: noise growing with depth, disparity
quantisation, missing depth) applied to the stored depth. With a sensor, the masks (and visib_fract) come from
the exact depth, as a dataset's GT masks come from its GT models rather than from its sensor, while
px_count_valid counts the silhouette pixels that keep a stored depth; segments read the stored depth, so the
pixels the sensor lost give no point.

Everything random derives from (seed, split, scene, image), so the output does not depend on the number of
worker processes, and the same configuration gives the same bytes.
"""

from __future__ import annotations

import copy
import functools
import multiprocessing as mp
import os
import zlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, NamedTuple, Sequence

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError, DataError
from ..fileio import copy_file_atomic, read_json, write_text_atomic
from ..geometry import look_at_rotation, random_rotations
from . import images as imgio
from .dataset import BopDataset
from .masks import calc_gt_masks, silhouette_outside
from .models import ObjectModel, read_models_info
from .render import Composite, InstanceRender, Renderer, projected_bbox
from .sensor import SensorConfig, apply_sensor
from .shapes import SHAPE_IDS, SHAPE_NAMES, make_shape
from ..data import LMO_SAMPLE
from .writer import bop_json_text, write_bop_json, write_ply

#: Linemod / LM-O intrinsics (640 x 480).
LM_K: tuple[float, ...] = (572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0)
#: Splits and their colour-image format, as in BOP (PBR training images are JPEG).
RGB_EXT = {"train_pbr": ".jpg"}
DEFAULT_RGB_EXT = ".png"
CONFIG_FILE = "synth_config.json"
GENERATOR_VERSION = 1
#: SynthConfig fields that synth_config.json holds only when they differ from these defaults
_OPTIONAL_DEFAULTS: dict[str, Any] = {"sensor": None, "distractors": 0, "plane": False}


def default_lmo_root() -> Path | None:
    """The real LM-O sample: $KEYGNET_LMO_SAMPLE when set, else the copy shipped in the package (keygnet/data/lmo-sample).

    None only where neither holds `models/models_info.json` (an install stripped of its package data); callers that
    need the real models must then stop with an error that says so, never switch to other objects."""
    env = os.environ.get("KEYGNET_LMO_SAMPLE")
    cand = Path(env) if env else LMO_SAMPLE
    return cand if (cand / "models" / "models_info.json").is_file() else None


@dataclass
class SynthConfig:
    """What to generate. Counts are per split; `objects` tokens: lmo, shapes, all, object ids, shape names."""

    scenes: int = 2
    images: int = 10  # per scene
    seed: int = 0
    objects: tuple[str, ...] = ("all",)
    splits: tuple[str, ...] = ("train_pbr", "test")
    min_objects: int = 3
    max_objects: int = 6
    width: int = 640
    height: int = 480
    K: tuple[float, ...] = LM_K
    depth_scale: float = 0.1  # mm per raw depth unit (BOP PBR uses 0.1)
    depth_noise: float = 0.0  # std of Gaussian depth noise, mm
    depth_range: tuple[float, float] = (400.0, 1500.0)  # every object point lies within this depth, mm
    elevation_deg: tuple[float, float] = (15.0, 75.0)
    views_per_layout: int = 1  # >1: consecutive images of a scene see the same object arrangement
    delta: float = 15.0  # visibility tolerance of the masks, mm
    jpg_quality: int = 95
    lmo_root: str | None = field(default=None, compare=False)  # where the LM-O models are (default: found)
    sensor: SensorConfig | None = None  # a depth-sensor model applied to the stored depth (None: exact depth)
    distractors: int = 0  # procedural shapes per image that are not GT, between the camera and the objects
    plane: bool = False  # a textured wall behind the objects (stands on the table plane)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError on an impossible configuration (split names must be single folder names)."""
        from ..validation import check_number, check_path_component

        for name in ("scenes", "images", "min_objects", "max_objects", "width", "height", "views_per_layout"):
            check_number("SynthConfig", name, getattr(self, name), 1, integer=True)
        check_number("SynthConfig", "seed", self.seed, 0, integer=True)
        check_number("SynthConfig", "depth_scale", self.depth_scale, 0, lo_open=True)
        check_number("SynthConfig", "depth_noise", self.depth_noise, 0)
        check_number("SynthConfig", "delta", self.delta, 0, lo_open=True)
        check_number("SynthConfig", "jpg_quality", self.jpg_quality, 0, 100, integer=True)
        for split in self.splits:
            check_path_component(split, "SynthConfig.splits (--split-names)")
        if self.scenes < 1 or self.images < 1:
            raise ConfigError("scenes and images must be >= 1")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ConfigError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}")
        if self.depth_scale <= 0 or self.depth_noise < 0 or self.views_per_layout < 1:
            raise ConfigError("depth_scale must be > 0, depth_noise >= 0, views_per_layout >= 1")
        lo, hi = self.depth_range
        if not 0 < lo < hi or hi / self.depth_scale > 65535:
            raise ConfigError(f"depth_range {self.depth_range} must be increasing, positive and fit 16 bits")
        if len(self.K) != 9 or len(set(self.splits)) != len(self.splits) or not self.splits:
            raise ConfigError("K needs 9 numbers; splits must be distinct and not empty")
        check_number("SynthConfig", "distractors", self.distractors, 0, 50, integer=True)
        if not isinstance(self.plane, bool):
            raise ConfigError(f"SynthConfig.plane = {self.plane!r}: must be True or False")
        if self.sensor is not None and not isinstance(self.sensor, SensorConfig):
            raise ConfigError(f"SynthConfig.sensor = {self.sensor!r}: must be a SensorConfig or None")
        if self.sensor is not None and self.depth_noise > 0:
            raise ConfigError(f"SynthConfig.depth_noise = {self.depth_noise!r} with a sensor: the sensor model has "
                              "its own noise (SensorConfig.noise_a_mm, noise_b_per_mm); set depth_noise to 0")

    def to_json(self) -> dict[str, Any]:
        """The settings that determine the output (the LM-O location does not)."""
        d = asdict(self)
        d.pop("lmo_root")
        for k, default in _OPTIONAL_DEFAULTS.items():  # left out at their defaults: older datasets still match
            if d[k] == default:
                d.pop(k)
        d["generator_version"] = GENERATOR_VERSION
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @property
    def K_matrix(self) -> np.ndarray:
        """Intrinsics (3, 3)."""
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)


# --------------------------------------------------------------------------------------------- objects


@dataclass(frozen=True)
class ObjectSelection:
    """Which LM-O ids and which procedural shapes a dataset holds."""

    lmo_ids: tuple[int, ...]
    shapes: tuple[str, ...]

    @property
    def obj_ids(self) -> list[int]:
        """All object ids, sorted."""
        return sorted(list(self.lmo_ids) + [SHAPE_IDS[s] for s in self.shapes])


def select_objects(tokens: Sequence[str | int], lmo_ids_available: Sequence[int] | None) -> ObjectSelection:
    """Resolve `--objects` tokens (lmo, shapes, all, ids, shape names) into LM-O ids and shape names."""
    lmo_all = sorted(lmo_ids_available or [])
    lmo, shp = set(), set()
    id_to_shape = {v: k for k, v in SHAPE_IDS.items()}
    for tok in tokens:
        t = str(tok).strip().lower()
        if t in ("lmo", "all"):
            if not lmo_all:
                raise ConfigError("the LM-O models are needed but were not found; pass lmo_root (--lmo-root) "
                                  "or set KEYGNET_LMO_SAMPLE")
            lmo.update(lmo_all)
        if t in ("shapes", "all"):
            shp.update(SHAPE_NAMES)
        if t in ("lmo", "shapes", "all"):
            continue
        if t in SHAPE_IDS:
            shp.add(t)
        elif t.isdigit():
            i = int(t)
            if i in id_to_shape:
                shp.add(id_to_shape[i])
            elif i in lmo_all:
                lmo.add(i)
            else:
                raise ConfigError(f"object id {i} is neither an LM-O id ({lmo_all or 'LM-O not found'}) "
                                  f"nor a shape id ({sorted(id_to_shape)})")
        else:
            raise ConfigError(f"unknown object {tok!r}: use lmo, shapes, all, an id or one of {', '.join(SHAPE_NAMES)}")
    if not lmo and not shp:
        raise ConfigError("no objects selected")
    return ObjectSelection(tuple(sorted(lmo)), tuple(s for s in SHAPE_NAMES if s in shp))


def write_models(out: Path, selection: ObjectSelection, lmo_root: Path | None) -> None:
    """Write models/ and models_eval/ with their models_info.json (LM-O: copied; shapes: generated)."""
    info: dict[int, dict] = {}
    info_eval: dict[int, dict] = {}
    (out / "models").mkdir(parents=True, exist_ok=True)
    (out / "models_eval").mkdir(parents=True, exist_ok=True)
    if selection.lmo_ids:
        assert lmo_root is not None
        shipped = read_models_info(lmo_root / "models" / "models_info.json")
        eval_info_path = lmo_root / "models_eval" / "models_info.json"
        shipped_eval = read_models_info(eval_info_path) if eval_info_path.is_file() else shipped
        for oid in selection.lmo_ids:
            name = f"obj_{oid:06d}.ply"
            copy_file_atomic(lmo_root / "models" / name, out / "models" / name)
            src_eval = lmo_root / "models_eval" / name
            copy_file_atomic(src_eval if src_eval.is_file() else lmo_root / "models" / name,
                             out / "models_eval" / name)
            info[oid] = shipped[oid].raw
            info_eval[oid] = shipped_eval.get(oid, shipped[oid]).raw
    for name in selection.shapes:
        shape = make_shape(name)
        m = shape.model
        for folder in ("models", "models_eval"):
            write_ply(out / folder / f"obj_{m.obj_id:06d}.ply", m.vertices, m.faces, m.normals, m.colors)
        entry = shape.info().to_json()
        info[m.obj_id] = entry
        info_eval[m.obj_id] = entry
    write_bop_json(out / "models" / "models_info.json", dict(sorted(info.items())))
    write_bop_json(out / "models_eval" / "models_info.json", dict(sorted(info_eval.items())))


@dataclass
class _Obj:
    """Per-object data the generator needs (model frame, mm)."""

    obj_id: int
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray  # (V, 3) float32
    normals: np.ndarray  # (V, 3)
    centre: np.ndarray  # bbox centre
    radius: float  # max vertex distance from the centre
    samples: np.ndarray  # (S, 3) surface samples for the separation test


def _prepare(model) -> _Obj:
    v = model.vertices
    colors = model.colors if model.colors is not None else np.full((len(v), 3), 0.6, np.float32)
    normals = model.normals
    if normals is None or len(normals) != len(v):
        normals = np.asarray(model.to_trimesh().vertex_normals, dtype=np.float64)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    radius = float(np.linalg.norm(v - centre, axis=1).max())
    samples, _ = model.sample_surface(1000, seed=int(model.obj_id))
    return _Obj(model.obj_id, v, model.faces, colors.astype(np.float32), normals, centre, radius,
                np.concatenate([samples, v[:: max(1, len(v) // 200)]]))


# ----------------------------------------------------------------------------------------- generation


def _rng(seed: int, split: str, scene_id: int, index: int, purpose: int) -> np.random.Generator:
    key = zlib.crc32(split.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, key, scene_id, index, purpose]))


@dataclass
class Layout:
    """Objects placed in the world frame (mm): ids, rotations (k, 3, 3), translations (k, 3), table and light."""

    obj_ids: list[int]
    R: np.ndarray
    t: np.ndarray
    table_centre: np.ndarray
    table_half: np.ndarray
    table_yaw: float
    table_color: np.ndarray
    table_texture: np.ndarray  # (T, T) float32 in [0, 1]
    light_dir: np.ndarray  # world, unit, towards the light
    ambient: float


def _noise_texture(rng: np.random.Generator, size: int = 256, octaves: Sequence[int] = (4, 16, 64)) -> np.ndarray:
    """Smooth value noise (size, size) float32 in [0, 1], a few octaves."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in octaves:
        small = np.tile(rng.random((o, o)).astype(np.float32), (3, 3))  # tiled: the texture wraps seamlessly
        big = cv2.resize(small, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        out += amp * big[size:2 * size, size:2 * size]
        total += amp
        amp *= 0.5
    out /= total
    return np.clip((out - out.min()) / max(float(out.max() - out.min()), 1e-6), 0, 1)


def make_layout(rng: np.random.Generator, pool: Sequence[int], objs: dict[int, _Obj], cfg: SynthConfig) -> Layout:
    """Choose and place objects on the table (no two within 4 mm), plus the table's look and the light."""
    k = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    k = min(k, len(pool))
    ids = [int(i) for i in rng.choice(np.asarray(pool), size=k, replace=False)]
    gap = 4.0
    spread = 0.4 * np.sqrt(sum(objs[i].radius ** 2 for i in ids)) + 10.0
    Rs, ts, placed = [], [], []  # placed: (kd-tree, lower corner, upper corner, centre, radius)
    batch = 16
    for oid in ids:
        o = objs[oid]
        t = None
        for rnd in range(24):  # each round: one orientation, a batch of candidate positions checked at once
            R = random_rotations(1, rng)[0]
            pts = o.samples @ R.T
            coarse = pts[::10]
            p_lo, p_hi = pts.min(axis=0), pts.max(axis=0)
            vz = (o.vertices @ R[2]).min()
            c_rot = R @ o.centre
            lift = np.where(rng.random(batch) < 0.6, 0.0, rng.uniform(0.0, 1.2 * o.radius, batch))
            rad = spread * (1.0 + rnd / 12.0) * np.sqrt(rng.random(batch))
            ang = rng.uniform(0, 2 * np.pi, batch)
            cand = np.stack([rad * np.cos(ang) - c_rot[0], rad * np.sin(ang) - c_rot[1], lift - vz + 1.0], axis=1)
            ok = np.ones(batch, dtype=bool)
            for tree, lo2, hi2, c2, r2 in placed:
                ok &= np.linalg.norm(cand + c_rot - c2, axis=1) >= 0.3 * (o.radius + r2)
                near = ok & ~(np.any(p_lo + cand > hi2 + gap, axis=1) | np.any(lo2 > p_hi + cand + gap, axis=1))
                if near.any():  # coarse subset of the surface samples first, for all near candidates at once
                    idx = np.nonzero(near)[0]
                    d, _ = tree.query((coarse[None] + cand[idx, None]).reshape(-1, 3), k=1, distance_upper_bound=gap)
                    ok[idx[np.isfinite(d).reshape(len(idx), -1).any(axis=1)]] = False
            for j in np.nonzero(ok)[0]:
                w = pts + cand[j]
                if all(np.isfinite(tree.query(w, k=1, distance_upper_bound=gap)[0]).sum() == 0 for tree, *_ in placed):
                    t = cand[j]
                    break
            if t is not None:
                break
        if t is None:  # crowded: put it beside the group
            t = np.array([spread * 3.0 - c_rot[0], -c_rot[1], 1.0 - vz])
        Rs.append(R)
        ts.append(t)
        placed.append((cKDTree(pts + t), p_lo + t, p_hi + t, c_rot + t, o.radius))
    centres = [(p[3], p[4]) for p in placed]
    group = np.mean([c for c, _ in centres], axis=0)
    half = rng.uniform(450.0, 1200.0, size=2)
    tcol = rng.uniform(0.25, 0.85, size=3)
    el = np.radians(rng.uniform(35.0, 85.0))
    az = rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Layout(ids, np.array(Rs), np.array(ts), np.array([group[0], group[1], 0.0]) + np.r_[rng.normal(0, 80, 2), 0],
                  half, float(rng.uniform(0, np.pi)), tcol, _noise_texture(rng), light, float(rng.uniform(0.25, 0.45)))


class CameraPose(NamedTuple):
    """A camera placed in the world: x_cam = R x_world + t.

    R: (3, 3) rotation, world to camera
    t: (3,) mm, world to camera
    """

    R: np.ndarray
    t: np.ndarray


def place_camera(rng: np.random.Generator, layout: Layout, objs: dict[int, _Obj], cfg: SynthConfig,
                 tries: int = 60) -> CameraPose:
    """World-to-camera (R, t mm) looking at the group; all object vertices within depth_range, centres in view."""
    K = cfg.K_matrix
    lo, hi = cfg.depth_range
    world_pts = [objs[i].vertices @ R.T + t for i, R, t in zip(layout.obj_ids, layout.R, layout.t)]
    centres = np.array([R @ objs[i].centre + t for i, R, t in zip(layout.obj_ids, layout.R, layout.t)])
    allpts = np.concatenate(world_pts)
    group = centres.mean(axis=0)
    best = None
    for _ in range(tries):
        target = group + rng.normal(0.0, 25.0, 3)
        el = np.radians(rng.uniform(*cfg.elevation_deg))
        az = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        z_axis = -direction
        off = (allpts - target) @ z_axis
        d_lo, d_hi = max(lo - off.min(), lo), min(hi - off.max(), hi)
        if d_hi <= d_lo:
            continue
        D = rng.uniform(d_lo, d_hi)
        cam = target + D * direction
        R = look_at_rotation(cam, target, np.array([0.0, 0.0, 1.0]))
        roll = np.radians(rng.uniform(-25.0, 25.0))
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        t = -R @ cam
        pc = centres @ R.T + t
        uv = pc[:, :2] / pc[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cfg.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cfg.height)
        if inside.all():
            return CameraPose(R, t)
        if best is None or inside.sum() > best[0]:
            best = (inside.sum(), R, t)
    if best is None:
        raise DataError(None, "could not place a camera with every object within the depth range; "
                              "widen depth_range or use fewer objects")
    return CameraPose(best[1], best[2])


@functools.lru_cache(maxsize=4)
def _pixel_grid(key: bytes, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    K = np.frombuffer(key, dtype=np.float64).reshape(3, 3)
    vs, us = np.mgrid[0:h, 0:w]
    return (us + 0.5 - K[0, 2]) / K[0, 0], (vs + 0.5 - K[1, 2]) / K[1, 1]


def composite_boxes(renders: Sequence[InstanceRender], boxes: Sequence[tuple[int, int, int, int]], height: int,
                    width: int) -> Composite:
    """render.composite restricted to each render's box: nearest depth (H, W) mm (0 none), instance index (-1)."""
    depth = np.full((height, width), np.inf)
    index = np.full((height, width), -1, np.int32)
    for i, (r, (x0, y0, x1, y1)) in enumerate(zip(renders, boxes)):
        d = r.depth[y0:y1, x0:x1]
        cur = depth[y0:y1, x0:x1]
        closer = (r.tri[y0:y1, x0:x1] >= 0) & (d < cur)
        cur[closer] = d[closer]
        index[y0:y1, x0:x1][closer] = i
    depth[index < 0] = 0.0
    return Composite(depth, index)


def _depth_raw(depth_mm: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth (H, W) mm as stored: uint16 units of depth_scale mm, 0 where missing or out of the 16-bit range."""
    raw = np.round(depth_mm / depth_scale)
    raw[(raw < 0) | (raw > 65535) | ~np.isfinite(raw)] = 0
    return raw.astype(np.uint16)


def distractor_shapes(obj_ids: Sequence[int]) -> tuple[str, ...]:
    """The procedural shapes that can serve as distractors in a dataset of these object ids: those not among them."""
    ids = set(int(i) for i in obj_ids)
    return tuple(n for n in SHAPE_NAMES if SHAPE_IDS[n] not in ids)


@dataclass
class ImageSample:
    """One generated image: pixels, camera, GT, masks and GT info."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_raw: np.ndarray  # (H, W) uint16
    camera: dict
    gts: list[dict]
    masks: list  # list[GtMasks]


class ImageEntries(NamedTuple):
    """The BOP JSON entries of one written image.

    im_id: the image id
    camera: its scene_camera.json entry (cam_K, cam_R_w2c, cam_t_w2c mm, depth_scale)
    gts: its scene_gt.json entries (cam_R_m2c row-major, cam_t_m2c mm, obj_id), one per instance
    gt_infos: its scene_gt_info.json entries (bbox_obj, bbox_visib, px_count_*, visib_fract), one per instance
    """

    im_id: int
    camera: dict
    gts: list[dict]
    gt_infos: list[dict]


class Generator:
    """Renders images of one synthetic dataset (models read from its models/ folder)."""

    def __init__(self, root: Path, cfg: SynthConfig, models: dict[int, ObjectModel] | None = None):
        self.cfg = cfg
        self.ds = BopDataset(root)
        self.renderer = Renderer(models) if models is not None else Renderer.from_dataset(self.ds)
        self.objs: dict[int, _Obj] = {i: _prepare(self.renderer.model(i)) for i in self.ds.obj_ids}
        self.pool = sorted(self.objs)
        self._layout_key = None
        self._layout: Layout | None = None
        self.distractor_names = distractor_shapes(self.pool)
        if cfg.distractors and not self.distractor_names:
            raise ConfigError(f"SynthConfig.distractors = {cfg.distractors}: distractors are procedural shapes that "
                              "are not GT objects, and this dataset holds all of them; select fewer shapes")
        self._dist_objs: dict[str, _Obj] = {}
        self._dist_renderer: Renderer | None = None
        if cfg.distractors:
            self._prepare_distractors()

    def _prepare_distractors(self) -> None:
        models = {SHAPE_IDS[n]: make_shape(n).model for n in self.distractor_names}
        self._dist_renderer = Renderer(models)
        self._dist_objs = {n: _prepare(models[SHAPE_IDS[n]]) for n in self.distractor_names}

    def with_config(self, cfg: SynthConfig) -> Generator:
        """A generator of another configuration of the same dataset (same models): the prepared models and the
        ray-casting scenes are shared, so images of several configurations cost no second start-up."""
        if cfg.distractors and not self.distractor_names:
            raise ConfigError(f"SynthConfig.distractors = {cfg.distractors}: no procedural shape is left to serve "
                              "as a distractor in this dataset")
        g = copy.copy(self)
        g.cfg = cfg
        g._layout_key, g._layout = None, None
        if cfg.distractors and not g._dist_objs:
            g._prepare_distractors()
        return g

    def distractor_poses(self, split: str, scene_id: int, im_id: int,
                         poses: Sequence[tuple[int, np.ndarray, np.ndarray]],
                         camera: CameraPose) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Distractor shapes (name, R, t mm, camera frame) of an image, placed to occlude the GT objects.

        Each one is put in front of a randomly chosen GT object, near its line of sight (a lateral offset of about
        half the two radii), in the far half of the depth interval between the nearest allowed depth
        (depth_range[0]) and the object, above the table plane, not within 4 mm of any GT object or earlier
        distractor; one that finds no such place in 10 tries is left out. poses: the GT instances (obj_id, R, t mm,
        camera frame); camera: the image's world-to-camera pose. Its own random stream: the GT poses, camera and
        colours of an image do not depend on the number of distractors."""
        cfg = self.cfg
        rng = _rng(cfg.seed, split, scene_id, im_id, 3)
        gap = 4.0
        trees = [cKDTree(self.objs[oid].samples @ R.T + t) for oid, R, t in poses]
        centres = [R @ self.objs[oid].centre + t for oid, R, t in poses]
        radii = [self.objs[oid].radius for oid, _, _ in poses]
        out: list[tuple[str, np.ndarray, np.ndarray]] = []
        for _ in range(cfg.distractors):
            name = self.distractor_names[int(rng.integers(len(self.distractor_names)))]
            o = self._dist_objs[name]
            for _try in range(10):
                R = random_rotations(1, rng)[0]
                i = int(rng.integers(len(poses)))
                off = rng.normal(0.0, 0.5 * (radii[i] + o.radius), 2)
                u = rng.random()
                c = centres[i]
                z_lo, z_hi = cfg.depth_range[0] + o.radius, c[2] - radii[i] - o.radius - gap
                if z_hi <= z_lo:
                    continue
                z = z_hi - 0.5 * u * (z_hi - z_lo)
                centre = np.array([c[0] + off[0], c[1] + off[1], c[2]]) * (z / c[2])
                t = centre - R @ o.centre
                pts = o.samples @ R.T + t
                if float(((o.vertices @ R.T + t - camera.t) @ camera.R[:, 2]).min()) < 1.0:  # world z: under the table
                    continue
                if any(np.isfinite(tree.query(pts, k=1, distance_upper_bound=gap)[0]).any() for tree in trees):
                    continue
                out.append((name, R, t))
                trees.append(cKDTree(pts))
                break
        return out

    def wall(self, split: str, scene_id: int, im_id: int, lay: Layout, R_w2c: np.ndarray, t_w2c: np.ndarray,
             xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A textured vertical wall behind the objects, seen from the camera: depth (H, W) mm (0: not seen) and
        colour (H, W, 3) float32 in [0, 1].

        The wall stands on the table plane (world z = 0, up to 1.5 m high), faces the camera horizontally and lies
        30-250 mm behind the farthest object point (seen along that direction). Its own random stream."""
        rng = _rng(self.cfg.seed, split, scene_id, im_id, 4)
        cam_w = -R_w2c.T @ t_w2c
        g = lay.table_centre
        d = cam_w[:2] - g[:2]
        d = d / max(float(np.linalg.norm(d)), 1e-9)
        pts = np.concatenate([self.objs[i].samples @ R.T + t for i, R, t in zip(lay.obj_ids, lay.R, lay.t)])
        behind = float(np.max(-(pts[:, :2] - g[:2]) @ d)) + rng.uniform(30.0, 250.0)
        n_w = np.array([d[0], d[1], 0.0])
        p0 = np.array([g[0], g[1], 0.0]) - behind * n_w
        n_c = R_w2c @ n_w
        denom = n_c[0] * xs + n_c[1] * ys + n_c[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (n_c @ (R_w2c @ p0 + t_w2c)) / denom
        depth[~(depth > 0)] = 0.0
        up = R_w2c.T  # world direction of the camera-frame ray (x, y, 1): up @ (x, y, 1)
        wz = cam_w[2] + depth * (up[2, 0] * xs + up[2, 1] * ys + up[2, 2])
        e_h = np.array([-d[1], d[0]])
        wh = (cam_w[:2] @ e_h) + depth * ((up[0, 0] * e_h[0] + up[1, 0] * e_h[1]) * xs
                                          + (up[0, 1] * e_h[0] + up[1, 1] * e_h[1]) * ys
                                          + (up[0, 2] * e_h[0] + up[1, 2] * e_h[1]))
        depth[(wz < 0) | (wz > 1500.0)] = 0.0
        T = _noise_texture(rng, 256, (3, 12, 48))
        period = 800.0
        tu = ((wh.astype(np.float32) / period) % 1.0) * (T.shape[1] - 1)
        tv = ((wz.astype(np.float32) / period) % 1.0) * (T.shape[0] - 1)
        tex = T[np.nan_to_num(tv).astype(np.int32), np.nan_to_num(tu).astype(np.int32)]
        color = rng.uniform(0.3, 0.9, size=3).astype(np.float32)
        shade = lay.ambient + (1.0 - lay.ambient) * max(float(lay.light_dir @ n_w), 0.0)
        rgb = ((0.6 + 0.4 * tex) * np.float32(shade))[:, :, None] * color
        return depth, rgb

    def layout(self, split: str, scene_id: int, im_id: int) -> Layout:
        """The object arrangement of an image (shared by views_per_layout consecutive images)."""
        key = (split, scene_id, im_id // self.cfg.views_per_layout)
        if key != self._layout_key:
            self._layout = make_layout(_rng(self.cfg.seed, split, scene_id, key[2], 0), self.pool, self.objs, self.cfg)
            self._layout_key = key
        return self._layout

    def image(self, split: str, scene_id: int, im_id: int) -> ImageSample:
        """Generate one image (deterministic in seed, split, scene and image id)."""
        cfg = self.cfg
        K, W, H = cfg.K_matrix, cfg.width, cfg.height
        lay = self.layout(split, scene_id, im_id)
        rng = _rng(cfg.seed, split, scene_id, im_id, 1)
        R_w2c, t_w2c = place_camera(rng, lay, self.objs, cfg)
        poses = []
        for oid, R, t in zip(lay.obj_ids, lay.R, lay.t):
            poses.append((oid, R_w2c @ R, R_w2c @ t + t_w2c))
        renders = [self.renderer.render(oid, R, t, K, W, H) for oid, R, t in poses]
        boxes = [projected_bbox(self.objs[oid].vertices, R, t, K, W, H) or (0, 0, 0, 0) for oid, R, t in poses]
        # every rendered object: the GT instances first, then the distractors (not GT)
        looks = [(self.objs[oid], R) for oid, R, _ in poses]
        all_renders, all_boxes = renders, boxes
        if cfg.distractors:
            extra = self.distractor_poses(split, scene_id, im_id, poses, CameraPose(R_w2c, t_w2c))
            assert self._dist_renderer is not None
            all_renders = renders + [self._dist_renderer.render(SHAPE_IDS[n], R, t, K, W, H) for n, R, t in extra]
            all_boxes = boxes + [projected_bbox(self._dist_objs[n].vertices, R, t, K, W, H) or (0, 0, 0, 0)
                                 for n, R, t in extra]
            looks += [(self._dist_objs[n], R) for n, R, _ in extra]
        obj_depth, index = composite_boxes(all_renders, all_boxes, H, W)
        xs, ys = _pixel_grid(K.tobytes(), H, W)

        # table plane z = 0 (world) in the camera frame: n . X = n . p0, X = depth * (x, y, 1)
        n_c = R_w2c[:, 2]
        denom = n_c[0] * xs + n_c[1] * ys + n_c[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            table_depth = (n_c @ t_w2c) / denom
            table_depth[~(table_depth > 0)] = 0.0
        # table-local coordinates of the hits: world = cam + depth * R^T (x, y, 1), then yaw about the centre
        cam_w = -R_w2c.T @ t_w2c
        cy, sy = np.cos(lay.table_yaw), np.sin(lay.table_yaw)
        axes = np.array([[cy, sy, 0.0], [-sy, cy, 0.0]]) @ R_w2c.T  # (2, 3): local x, y per camera-frame ray
        offs = np.array([[cy, sy], [-sy, cy]]) @ (cam_w[:2] - lay.table_centre[:2])
        lx = offs[0] + table_depth * (axes[0, 0] * xs + axes[0, 1] * ys + axes[0, 2])
        ly = offs[1] + table_depth * (axes[1, 0] * xs + axes[1, 1] * ys + axes[1, 2])
        on_table = (table_depth > 0) & (np.abs(lx) <= lay.table_half[0]) & (np.abs(ly) <= lay.table_half[1])
        is_obj = index >= 0
        on_table &= ~is_obj
        if cfg.plane:
            wall_depth, wall_rgb = self.wall(split, scene_id, im_id, lay, R_w2c, t_w2c, xs, ys)
            on_wall = (wall_depth > 0) & ~is_obj & ~(on_table & (table_depth <= wall_depth))
            on_table &= ~on_wall

        # shading: table and background over the whole frame (cheaper than masked gathers), objects in boxes
        l_c = R_w2c @ lay.light_dir
        amb, diff = lay.ambient, 1.0 - lay.ambient + 0.15
        T = lay.table_texture
        period = 600.0
        lx32, ly32 = lx.astype(np.float32), ly.astype(np.float32)
        tu = ((lx32 / period) % 1.0) * (T.shape[1] - 1)
        tv = ((ly32 / period) % 1.0) * (T.shape[0] - 1)
        tex = T[tv.astype(np.int32), tu.astype(np.int32)]
        grain = 0.5 + 0.5 * np.sin(lx32 / 7.0 + 6.0 * tex)
        table_shade = amb + diff * max(float(lay.light_dir[2]), 0.0)  # table normal is world +z
        level = (0.65 + 0.25 * tex + 0.1 * grain) * table_shade
        bgtex = cv2.resize(_noise_texture(rng, 128, (3, 9, 27)), (W, H), interpolation=cv2.INTER_LINEAR)
        tint = rng.uniform(0.15, 0.7, size=3).astype(np.float32)
        table_rgb = level[:, :, None] * lay.table_color.astype(np.float32)
        bg_rgb = bgtex[:, :, None] * tint + np.float32(0.1)
        rgb = np.where(on_table[:, :, None], table_rgb, bg_rgb)
        if cfg.plane:
            rgb = np.where(on_wall[:, :, None], wall_rgb, rgb)
        for i, (r, (o, R), (x0, y0, x1, y1)) in enumerate(zip(all_renders, looks, all_boxes)):
            pix = index[y0:y1, x0:x1] == i
            if not pix.any():
                continue
            f = o.faces[r.tri[y0:y1, x0:x1][pix]]
            uv = r.bary[y0:y1, x0:x1][pix].astype(np.float64)
            w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
            albedo = np.einsum("nk,nkc->nc", w, o.colors[f])
            nrm = np.einsum("nk,nkc->nc", w, o.normals[f]) @ R.T
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            view = np.stack([xs[y0:y1, x0:x1][pix], ys[y0:y1, x0:x1][pix], np.ones(int(pix.sum()))], axis=1)
            flip = np.einsum("nc,nc->n", nrm, view) > 0
            nrm[flip] *= -1
            shade = amb + diff * np.clip(nrm @ l_c, 0.0, None)
            rgb[y0:y1, x0:x1][pix] = albedo * shade[:, None]
        # pixel noise: uniform with std 2 grey levels (a Gaussian draw costs 5x more)
        noise = rng.random(size=rgb.shape, dtype=np.float32) - np.float32(0.5)
        rgb = rgb * np.float32(255.0) + noise * np.float32(2.0 * np.sqrt(12.0))
        rgb8 = np.clip(np.round(rgb), 0, 255).astype(np.uint8)

        # depth as a sensor would store it
        depth = np.where(is_obj, obj_depth, np.where(on_table, table_depth, 0.0))
        if cfg.plane:
            depth = np.where(on_wall, wall_depth, depth)
        if cfg.depth_noise > 0:
            valid = depth > 0
            depth[valid] += rng.normal(0.0, cfg.depth_noise, size=int(valid.sum()))
        depth_raw = _depth_raw(depth, cfg.depth_scale)
        measured = depth_raw.astype(np.float64) * cfg.depth_scale
        if cfg.sensor is not None:  # masks stay those of the clean depth (measured); the stored depth is sensed
            sensed = apply_sensor(depth, rgb8, K, cfg.sensor, _rng(cfg.seed, split, scene_id, im_id, 2))
            depth_raw = _depth_raw(sensed, cfg.depth_scale)

        outside = [silhouette_outside(self.renderer, oid, R, t, K, W, H) for oid, R, t in poses]
        masks = calc_gt_masks(renders, measured, K, cfg.delta, outside, boxes)
        if cfg.sensor is not None:  # px_count_valid counts the silhouette pixels with stored (sensed) depth
            has_depth = depth_raw > 0
            for m in masks:
                m.info = replace(m.info, px_count_valid=int(np.count_nonzero(m.mask & has_depth)))
        camera = {"cam_K": K.reshape(-1).tolist(), "cam_R_w2c": R_w2c.reshape(-1).tolist(),
                  "cam_t_w2c": t_w2c.reshape(-1).tolist(), "depth_scale": float(cfg.depth_scale)}
        gts = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.reshape(-1).tolist(), "obj_id": int(oid)}
               for oid, R, t in poses]
        return ImageSample(rgb8, depth_raw, camera, gts, masks)

    def write_image(self, split: str, scene_id: int, im_id: int) -> ImageEntries:
        """Generate one image and write rgb/, depth/, mask/, mask_visib/; returns its JSON entries."""
        s = self.image(split, scene_id, im_id)
        sdir = self.ds.root / split / f"{scene_id:06d}"
        ext = RGB_EXT.get(split, DEFAULT_RGB_EXT)
        imgio.write_rgb(sdir / "rgb" / f"{im_id:06d}{ext}", s.rgb, jpg_quality=self.cfg.jpg_quality)
        imgio.write_depth(sdir / "depth" / f"{im_id:06d}.png", s.depth_raw.astype(np.float64) * self.cfg.depth_scale,
                          self.cfg.depth_scale)
        for gi, m in enumerate(s.masks):
            imgio.write_mask(sdir / "mask" / f"{im_id:06d}_{gi:06d}.png", m.mask)
            imgio.write_mask(sdir / "mask_visib" / f"{im_id:06d}_{gi:06d}.png", m.mask_visib)
        return ImageEntries(im_id, s.camera, s.gts, [m.info.to_json() for m in s.masks])


# ------------------------------------------------------------------------------------------ dataset level

_GEN: dict = {}


def _init_worker(root: str, cfg_dict: dict, models: dict | None = None) -> None:
    _GEN["gen"] = Generator(Path(root), _config_from_dict(cfg_dict), models)


def _init_pool_worker(root: str, cfg_dict: dict, models: dict | None = None) -> None:
    """Initializer of a worker process: dies with the parent (a killed run stops writing), then _init_worker."""
    from ..procs import die_with_parent

    die_with_parent()
    _init_worker(root, cfg_dict, models)


def _run_chunk(task: tuple[str, int, list[int]]) -> tuple[str, int, list]:
    split, scene_id, im_ids = task
    gen: Generator = _GEN["gen"]
    return split, scene_id, [gen.write_image(split, scene_id, i) for i in im_ids]


def _config_from_dict(d: dict) -> SynthConfig:
    d = dict(d)
    d.pop("generator_version", None)
    for k in ("objects", "splits", "K", "depth_range", "elevation_deg"):
        if k in d:
            d[k] = tuple(d[k])
    if isinstance(d.get("sensor"), dict):
        d["sensor"] = SensorConfig(**d["sensor"])
    return SynthConfig(**d)


def _dataset_info_md(cfg: SynthConfig, selection: ObjectSelection) -> str:
    K = cfg.K_matrix
    shape_lines = "\n".join(f"    * {SHAPE_IDS[s]}: {s}" for s in selection.shapes) or "    * none"
    lmo_line = ", ".join(str(i) for i in selection.lmo_ids) or "none"
    splits = "\n".join(f"* `{s}`: {cfg.scenes} scenes x {cfg.images} images, rgb "
                       f"{RGB_EXT.get(s, DEFAULT_RGB_EXT)}" for s in cfg.splits)
    return f"""# BOP DATASET: keygnet synthetic scenes

Generated by `keygnet synth` (generator version {GENERATOR_VERSION}, seed {cfg.seed}).
All settings: synth_config.json.

## Dataset parameters

* Objects: {len(selection.obj_ids)}
    * real LM-O models (ids {lmo_line}), copied with their models_info and models_eval
    * procedural shapes:
{shape_lines}
* Object models: meshes with vertex colours and normals (mm).
* Objects per image: {cfg.min_objects}-{cfg.max_objects}, distinct, at {cfg.depth_range[0]:.0f}-{cfg.depth_range[1]:.0f} mm
* Image size: {cfg.width} x {cfg.height}; fx {K[0, 0]}, fy {K[1, 1]}, cx {K[0, 2]}, cy {K[1, 2]}
* Depth: 16-bit PNG, depth_scale {cfg.depth_scale} mm per unit, noise std {cfg.depth_noise} mm; 0 = no measurement
* Visible masks: BOP rule with delta {cfg.delta} mm on the {"clean (pre-sensor)" if cfg.sensor else "stored"} depth
{_clutter_md(cfg)}
## Splits

{splits}

## Dataset format

General information about the dataset format can be found in:
https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md
"""


def _clutter_md(cfg: SynthConfig) -> str:
    """dataset_info.md lines on the sensor model and the clutter (none at the defaults)."""
    lines = []
    if cfg.sensor is not None:
        fields = ", ".join(f"{k} {v}" for k, v in asdict(cfg.sensor).items())
        lines.append(f"* Depth sensor model (keygnet.bop.sensor.SensorConfig): {fields}")
    if cfg.distractors:
        lines.append(f"* Distractors: up to {cfg.distractors} procedural shapes per image, not in scene_gt")
    if cfg.plane:
        lines.append("* A textured wall behind the objects")
    return "".join(line + "\n" for line in lines)


def _scene_complete(sdir: Path) -> bool:
    return all((sdir / f).is_file() for f in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"))


def generate_dataset(out: str | Path, config: SynthConfig | None = None, workers: int = 1, progress: bool = True,
                     force: bool = False) -> Path:
    """Write a complete BOP dataset to `out`; resumes an interrupted run of the same configuration.

    An existing `out` made with another configuration is refused unless force (files are then overwritten).
    """
    cfg = config or SynthConfig()
    cfg.validate()
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    cfg_path = out / CONFIG_FILE
    cfg_json = cfg.to_json()
    if out.exists() and any(out.iterdir()) and not force:
        if not cfg_path.is_file():
            raise ConfigError(f"{out} exists and is not a keygnet synthetic dataset; choose an empty folder or force")
        if read_json(cfg_path) != cfg_json:
            raise ConfigError(f"{out} was generated with another configuration ({cfg_path}); "
                              "use another folder or force to overwrite")
    resume = not force
    lmo_root = Path(cfg.lmo_root) if cfg.lmo_root else default_lmo_root()
    lmo_ids = list(read_models_info(lmo_root / "models" / "models_info.json")) if lmo_root else []
    selection = select_objects(cfg.objects, lmo_ids)
    if selection.lmo_ids and lmo_root is None:
        raise ConfigError("LM-O models requested but not found")
    if cfg.distractors and not distractor_shapes(selection.obj_ids):
        raise ConfigError(f"SynthConfig.distractors = {cfg.distractors} (--distractors): distractors are procedural "
                          "shapes that are not GT objects, and every shape is selected; select fewer shapes "
                          "(e.g. --objects lmo)")
    out.mkdir(parents=True, exist_ok=True)
    write_models(out, selection, lmo_root)
    K = cfg.K_matrix
    write_bop_json(out / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": cfg.depth_scale,
                                         "fx": K[0, 0], "fy": K[1, 1], "height": cfg.height, "width": cfg.width})
    write_text_atomic(out / "dataset_info.md", _dataset_info_md(cfg, selection))
    if not cfg_path.is_file() or force:
        write_text_atomic(cfg_path, bop_json_text(cfg_json))

    chunk = max(1, min(cfg.images, 10))
    tasks = []
    for split in cfg.splits:
        for scene_id in range(cfg.scenes):
            sdir = out / split / f"{scene_id:06d}"
            if resume and _scene_complete(sdir):
                continue
            for start in range(0, cfg.images, chunk):
                tasks.append((split, scene_id, list(range(start, min(start + chunk, cfg.images)))))
    n_images = sum(len(t[2]) for t in tasks)
    pending = {}
    for split, scene_id, ims in tasks:
        pending[(split, scene_id)] = pending.get((split, scene_id), 0) + len(ims)
    collected: dict[tuple[str, int], list] = {k: [] for k in pending}

    def results() -> Iterable[tuple[str, int, list]]:
        if workers == 1 or len(tasks) <= 1:
            _init_worker(str(out), cfg_json | {"lmo_root": None})
            try:
                for t in tasks:
                    yield _run_chunk(t)
            finally:
                _GEN.clear()
        else:
            ds = BopDataset(out)  # read the models once, not in every worker
            models = {i: ds.model(i) for i in ds.obj_ids}
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(tasks)), initializer=_init_pool_worker,
                          initargs=(str(out), cfg_json | {"lmo_root": None}, models)) as pool:
                yield from pool.imap_unordered(_run_chunk, tasks)

    bar = None
    if progress and n_images:
        from tqdm import tqdm
        bar = tqdm(total=n_images, desc=f"synth {out.name}", unit="im")
    for split, scene_id, recs in results():
        key = (split, scene_id)
        collected[key].extend(recs)
        pending[key] -= len(recs)
        if pending[key] == 0:
            _write_scene(out / split / f"{scene_id:06d}", collected.pop(key))
        if bar is not None:
            bar.update(len(recs))
    if bar is not None:
        bar.close()
    if "test" in cfg.splits:
        write_test_targets(out, "test")
    return out


def _write_scene(sdir: Path, recs: list) -> None:
    recs = sorted(recs, key=lambda r: r[0])
    write_bop_json(sdir / "scene_camera.json", {im: cam for im, cam, _, _ in recs})
    write_bop_json(sdir / "scene_gt.json", {im: gts for im, _, gts, _ in recs})
    write_bop_json(sdir / "scene_gt_info.json", {im: info for im, _, _, info in recs})  # last: completion marker


def write_test_targets(root: str | Path, split: str = "test", visib_gt_min: float = 0.1,
                       filename: str = "test_targets_bop19.json") -> Path:
    """BOP19 localisation targets: per image and object, the count of instances with visib_fract >= 0.1."""
    ds = BopDataset(root)
    targets = []
    for scene in ds.split(split).scenes():
        info = scene.gt_info or {}
        for im_id, gts in scene.gt.items():
            counts: dict[int, int] = {}
            for g, inf in zip(gts, info.get(im_id, ())):
                if inf.visib_fract >= visib_gt_min:
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
            targets += [{"im_id": im_id, "inst_count": n, "obj_id": oid, "scene_id": scene.scene_id}
                        for oid, n in sorted(counts.items())]
    return write_bop_json(Path(root) / filename, targets)
