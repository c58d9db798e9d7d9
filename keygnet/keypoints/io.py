"""The keypoint file: one JSON per keypoint set, per-object keypoints in mm in the BOP model frame.

    {
      "format": "keygnet-keypoints", "format_version": 1, "units": "mm", "frame": "bop_model",
      "method": "fps", "vote_type": null, "num_keypoints": 8, "seed": 0,
      "dataset": "/data/lmo", "version": "0.1.0+abc1234", "params": {...},
      "keypoints": {"1": [[x, y, z], ...], "5": [...]}
    }

Reading validates everything: object ids, shapes, finiteness, at least 3 keypoints, not collinear.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .. import version_string
from ..errors import DataError
from ..fileio import read_json, write_json

FORMAT = "keygnet-keypoints"
FORMAT_VERSION = 1


@dataclass
class KeypointSet:
    """Per-object keypoints (K, 3) mm in the BOP model frame, with how they were made."""

    keypoints: dict[int, np.ndarray]
    method: str
    vote_type: str | None = None
    seed: int | None = None
    dataset: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    version: str = field(default_factory=version_string)

    def __post_init__(self) -> None:
        self.keypoints = {int(k): np.asarray(v, dtype=np.float64).reshape(-1, 3)
                          for k, v in sorted(self.keypoints.items(), key=lambda kv: int(kv[0]))}

    @property
    def obj_ids(self) -> list[int]:
        """Object ids with keypoints, sorted."""
        return list(self.keypoints)

    @property
    def num_keypoints(self) -> int:
        """Keypoints per object (the same for every object)."""
        counts = {len(v) for v in self.keypoints.values()}
        return counts.pop() if len(counts) == 1 else -1

    def __getitem__(self, obj_id: int) -> np.ndarray:
        return self.keypoints[int(obj_id)]

    def to_json(self) -> dict[str, Any]:
        """The JSON document of this set."""
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION, "units": "mm", "frame": "bop_model",
            "method": self.method, "vote_type": self.vote_type, "num_keypoints": self.num_keypoints,
            "seed": self.seed, "dataset": self.dataset, "version": self.version, "params": self.params,
            "keypoints": {str(k): v.tolist() for k, v in self.keypoints.items()},
        }


def check_keypoints(kps: np.ndarray, where: str, path: str | Path | None = None, min_count: int = 3,
                    collinear_tol: float = 1e-3) -> np.ndarray:
    """Validate one object's keypoints (K, 3) mm: numbers (a string such as "12" is refused, not converted),
    finite, >= min_count, not all collinear or coincident."""
    bad = _first_non_number(kps)
    if bad is not None:
        raise DataError(path, f"{where}: keypoint coordinates must be numbers, found {bad!r}")
    try:
        arr = np.asarray(kps, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(path, f"{where}: keypoints must be numbers") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise DataError(path, f"{where}: keypoints must be a list of [x, y, z], found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DataError(path, f"{where}: keypoints contain NaN or infinite values")
    if len(arr) < min_count:
        raise DataError(path, f"{where}: {len(arr)} keypoints; at least {min_count} are needed to recover a pose")
    centred = arr - arr.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] <= 1e-9:
        raise DataError(path, f"{where}: all keypoints coincide")
    if min_count >= 3 and sv[1] / sv[0] < collinear_tol:
        raise DataError(path, f"{where}: keypoints are collinear (a pose cannot be recovered from them)")
    return arr


def _first_non_number(value: Any) -> Any:
    """The first leaf of nested lists/tuples that is not a real number (bool and str included), or None."""
    if isinstance(value, np.ndarray):
        return None if value.dtype.kind in "iuf" else (value.flat[0] if value.size else None)
    if isinstance(value, (list, tuple)):
        for v in value:
            bad = _first_non_number(v)
            if bad is not None:
                return bad
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return value
    return None


def save_keypoints(path: str | Path, kpset: KeypointSet) -> Path:
    """Validate and write a keypoint set as JSON (atomically)."""
    for obj_id, kps in kpset.keypoints.items():
        check_keypoints(kps, f"object {obj_id}", path)
    return write_json(path, kpset.to_json())


def load_keypoints(path: str | Path, known_obj_ids: Iterable[int] | None = None, min_count: int = 3) -> KeypointSet:
    """Read and validate a keypoint JSON file; unknown object ids (when known_obj_ids is given) are errors."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict) or "keypoints" not in data:
        raise DataError(path, "not a keypoint file: needs a top-level 'keypoints' object")
    units = data.get("units", "mm")
    if units != "mm":
        raise DataError(path, f"units are {units!r}; keypoint files hold millimetres ('mm')")
    raw = data["keypoints"]
    if not isinstance(raw, dict) or not raw:
        raise DataError(path, "'keypoints' must map object ids to lists of [x, y, z]")
    # header fields: optional, but when present what the file says must be what it is (a file that declares
    # another frame, format or keypoint count is not read as if it did not)
    checks = (("format", lambda v: v == FORMAT, f"{FORMAT!r}"), ("frame", lambda v: v == "bop_model",
              "'bop_model' (keypoints in the BOP model frame)"),
              ("format_version", lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= FORMAT_VERSION,
               f"an integer in [1, {FORMAT_VERSION}]"),
              ("dataset", lambda v: v is None or isinstance(v, str), "a path string or null"),
              ("method", lambda v: isinstance(v, str), "a string"),
              ("vote_type", lambda v: v is None or isinstance(v, str), "a string or null"),
              ("seed", lambda v: v is None or (isinstance(v, int) and not isinstance(v, bool)), "an integer or null"),
              ("params", lambda v: v is None or isinstance(v, dict), "an object or null"))
    for name, ok, want in checks:
        if name in data and not ok(data[name]):
            raise DataError(path, f"{name!r} is {data[name]!r}; it must be {want}")
    known = None if known_obj_ids is None else {int(i) for i in known_obj_ids}
    kps: dict[int, np.ndarray] = {}
    keys: dict[int, str] = {}
    for key, value in raw.items():
        if not (key.isascii() and key.isdigit()):  # int() would take ' 5', '1_0' (10) and non-ASCII digits
            raise DataError(path, f"object id {key!r} is not an integer")
        obj_id = int(key)
        if obj_id in keys:
            raise DataError(path, f"object ids {keys[obj_id]!r} and {key!r} are the same object")
        keys[obj_id] = key
        if known is not None and obj_id not in known:
            raise DataError(path, f"object id {obj_id} is not an object of the dataset (known: {sorted(known)})")
        kps[obj_id] = check_keypoints(value, f"object {obj_id}", path, min_count=min_count)
    counts = {len(v) for v in kps.values()}
    if len(counts) > 1:
        raise DataError(path, f"objects have different numbers of keypoints: {sorted(counts)}")
    n = data.get("num_keypoints")
    if n is not None and n != next(iter(counts)):
        raise DataError(path, f"'num_keypoints' is {n!r} but the objects have {next(iter(counts))} keypoints each")
    return KeypointSet(kps, method=str(data.get("method", "unknown")), vote_type=data.get("vote_type"),
                       seed=data.get("seed"), dataset=data.get("dataset"), params=dict(data.get("params") or {}),
                       version=str(data.get("version", "")))
