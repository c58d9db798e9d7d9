"""Write a keypoint set in the file layouts that PVNet, PVN3D, FFB6D and RCVPose read (checked against their code).

All input keypoints are mm in the BOP model frame; the model frame is kept (no re-centring). A set made with
`--center` has the box centre as its last row (params.center_appended); the exporters strip it where the consumer
adds the centre itself.

- pvnet  : OUT/<name>/fps.txt -- the K keypoints in metres: clean-pvnet's custom-data pipeline is in metres
           throughout (tools/handle_custom_dataset.py custom_to_coco: model points / 1000, fps_3d = loadtxt(fps.txt)
           projected with the pose in metres; diameter.txt in metres); PVNet appends the box centre itself.
           OUT/<name>/diameter.txt (m, where models_info is known). OUT/<name>/farthest.txt (K = 8) or
           farthest{K}.txt, in metres, PVNet's LINEMOD layout.
- pvn3d  : OUT/<name>/farthest.txt (K = 8) or farthest{K}.txt, OUT/<name>/corners.txt (the 8 corners of the
           axis-aligned model box, PVNet's corner order), OUT/<name>/center.txt, all in metres. PVN3D takes its
           centre keypoint as the mean of corners.txt (= center.txt, the box centre).
- ffb6d  : OUT/<name>_{K}_kps.txt (kps_orb9_fps layout, metres), OUT/<name>_corners.txt (centre = their mean),
           OUT/<name>_center.txt, as FFB6D's dataset tool writes them.
- rcvpose: OUT/<name>/Outside9.npy, float64 (1 + K, 3) in metres: row 0 the centre, rows 1..K the keypoints (RCVPose
           trains keypoint j from row j; its 3 keypoints are rows 1-3).

Names: LINEMOD class names (PVN3D / RCVPose spelling, 'cam' for object 4) for LM / LM-O datasets, YCB-V's
'002_master_chef_can' style names for YCB-V, obj_000001 style otherwise; or given with --names.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..bop.models import ModelInfo
from ..errors import ConfigError, DataError
from ..fileio import atomic_path, read_json, write_json
from ..validation import check_path_component
from .heuristics import CORNER_SIGNS
from .io import KeypointSet

FORMATS: tuple[str, ...] = ("pvnet", "pvn3d", "ffb6d", "rcvpose")

LM_NAMES: dict[int, str] = {1: "ape", 2: "benchvise", 3: "bowl", 4: "cam", 5: "can", 6: "cat", 7: "cup",
                            8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron",
                            14: "lamp", 15: "phone"}
YCBV_NAMES: dict[int, str] = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser", 13: "024_bowl",
    14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors", 18: "040_large_marker",
    19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick"}
NAME_TABLES = {"lm": LM_NAMES, "lmo": LM_NAMES, "ycbv": YCBV_NAMES}

_SAFE = re.compile(r"^[A-Za-z0-9_.+-]+$")


def default_table(dataset_name: str | None) -> str:
    """Which name table fits a dataset: 'ycbv', 'lm' (LM, LM-O and unnamed datasets) or 'ids'."""
    n = (dataset_name or "").lower()
    if "ycb" in n:
        return "ycbv"
    if not n or n.startswith("lm") or "linemod" in n or "occlusion" in n:
        return "lm"
    return "ids"


def resolve_names(obj_ids: list[int], spec: str | None = None, dataset_name: str | None = None) -> dict[int, str]:
    """Class name of every object id: spec None/'auto' (by dataset name), 'lm', 'lmo', 'ycbv', 'ids', a JSON file
    {"1": "ape", ...}, or 'ID=NAME,ID=NAME'; ids a table lacks become obj_000023."""
    spec = spec or "auto"
    table: dict[int, str] = {}
    if spec == "auto":
        spec = default_table(dataset_name)
    if spec in NAME_TABLES:
        table = dict(NAME_TABLES[spec])
    elif spec == "ids":
        table = {}
    elif "=" in spec:
        for item in spec.split(","):
            key, _, val = item.partition("=")
            try:
                table[int(key.strip())] = val.strip()
            except ValueError:
                raise ConfigError(f"--names: {item!r} is not ID=NAME") from None
    elif Path(spec).is_file():
        data = read_json(spec)
        if not isinstance(data, dict):
            raise DataError(spec, "a names file maps object ids to class names")
        try:
            table = {int(k): str(v) for k, v in data.items()}
        except ValueError:
            raise DataError(spec, "object ids must be integers") from None
    else:
        raise ConfigError(f"--names {spec!r}: expected auto, lm, lmo, ycbv, ids, ID=NAME,... or a JSON file")
    names = {o: table.get(o, f"obj_{o:06d}") for o in obj_ids}
    source = spec if Path(spec).is_file() and "=" not in spec else None
    for o, n in names.items():
        check_path_component(n, f"class name of object {o} (--names)", source)
        if not _SAFE.match(n):
            raise ConfigError(f"class name {n!r} of object {o} is not usable as a file name")
    if len(set(names.values())) != len(names):
        raise ConfigError(f"two objects share a class name: {names}")
    return names


class CenteredKeypoints(NamedTuple):
    """An object's keypoints apart from its centre, BOP model frame.

    keypoints: (K, 3) float64 mm, without an appended centre
    center: (3,) float64 mm (appended, recorded in the set's params, or the models_info box centre); None if unknown
    """

    keypoints: np.ndarray
    center: np.ndarray | None


def split_center(kpset: KeypointSet, obj_id: int, infos: dict[int, ModelInfo] | None = None) -> CenteredKeypoints:
    """CenteredKeypoints: the keypoints without an appended centre (K, 3) mm, the centre (3,) mm or None."""
    kps = np.asarray(kpset[obj_id], dtype=np.float64)
    if kpset.params.get("center_appended"):
        return CenteredKeypoints(kps[:-1], kps[-1])
    centers = kpset.params.get("centers") or {}
    c = centers.get(str(obj_id), centers.get(obj_id)) if isinstance(centers, dict) else None
    if c is not None:
        return CenteredKeypoints(kps, np.asarray(c, dtype=np.float64).reshape(3))
    if infos is not None and obj_id in infos:
        return CenteredKeypoints(kps, np.asarray(infos[obj_id].bbox_center, dtype=np.float64))
    return CenteredKeypoints(kps, None)


def aabb_corners_mm(info: ModelInfo) -> np.ndarray:
    """The 8 corners (8, 3) mm of the models_info box in PVNet's get_model_corners order."""
    return info.bbox_center + CORNER_SIGNS * (0.5 * np.asarray(info.size_xyz, dtype=np.float64))


def _savetxt(path: Path, arr: np.ndarray) -> Path:
    """Write a text matrix atomically (a killed export leaves no truncated file for a consumer to read)."""
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.atleast_2d(arr), fmt="%.10g")
    return path


def farthest_name(k: int) -> str:
    """PVNet / PVN3D keypoint file name for K keypoints: farthest.txt for 8, farthest{K}.txt otherwise."""
    return "farthest.txt" if k == 8 else f"farthest{k}.txt"


def _info(infos: dict[int, ModelInfo] | None, obj_id: int, fmt: str) -> ModelInfo:
    if infos is None or obj_id not in infos:
        raise ConfigError(f"{fmt} export writes the model box corners and needs models_info.json of object {obj_id} "
                          "(give --dataset ROOT)")
    return infos[obj_id]


def export_keypoints(kpset: KeypointSet, fmt: str, out: str | Path, names: dict[int, str] | None = None,
                     models_info: dict[int, ModelInfo] | None = None, source: str | None = None) -> list[Path]:
    """Write kpset in one consumer's layout under `out`; returns the files written (plus OUT/keygnet_export.json)."""
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")
    out = Path(out)
    names = names or resolve_names(kpset.obj_ids, None, Path(kpset.dataset).name if kpset.dataset else None)
    written: list[Path] = []
    for obj_id in kpset.obj_ids:
        kps, center = split_center(kpset, obj_id, models_info)
        name = names[obj_id]
        k = len(kps)
        m = kps / 1000.0
        if fmt == "pvnet":
            written.append(_savetxt(out / name / "fps.txt", m))
            written.append(_savetxt(out / name / farthest_name(k), m))
            if models_info is not None and obj_id in models_info:
                written.append(_savetxt(out / name / "diameter.txt", np.array([models_info[obj_id].diameter / 1000.0])))
        elif fmt == "pvn3d":
            corners = aabb_corners_mm(_info(models_info, obj_id, fmt)) / 1000.0
            written.append(_savetxt(out / name / farthest_name(k), m))
            written.append(_savetxt(out / name / "corners.txt", corners))
            written.append(_savetxt(out / name / "center.txt", corners.mean(0)[None]))
        elif fmt == "ffb6d":
            corners = aabb_corners_mm(_info(models_info, obj_id, fmt)) / 1000.0
            written.append(_savetxt(out / f"{name}_{k}_kps.txt", m))
            written.append(_savetxt(out / f"{name}_corners.txt", corners))
            written.append(_savetxt(out / f"{name}_center.txt", corners.mean(0)[None]))
        else:  # rcvpose
            if center is None:
                raise ConfigError(f"RCVPose's row 0 is the centre: object {obj_id} has none in the keypoint file "
                                  "(give --dataset ROOT for the models_info box centre)")
            path = out / name / "Outside9.npy"
            with atomic_path(path) as tmp, open(tmp, "wb") as f:  # np.save on a path would append ".npy"
                np.save(f, np.vstack([center[None], kps]).astype(np.float64) / 1000.0)
            written.append(path)
    manifest: dict[str, Any] = {
        "format": fmt, "source": source, "method": kpset.method, "vote_type": kpset.vote_type,
        "units": "m",
        "frame": "bop_model", "names": {str(o): n for o, n in names.items() if o in kpset.keypoints},
        "files": [str(p.relative_to(out)) for p in written], "version": kpset.version,
    }
    write_json(out / "keygnet_export.json", manifest)
    return written
