"""BOP 19 results files: `scene_id,im_id,obj_id,score,R,t,time` (R 9 numbers row-major, t 3 numbers in mm).

Reading validates every line and names it in the error: wrong field count, non-numbers, NaN or infinite values,
object ids the dataset does not have, rotations that are not orthonormal, and run times that differ within an
image (BOP 19 requires one time per image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import DataError
from ..fileio import atomic_path

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass(frozen=True)
class PoseEstimate:
    """One estimated pose: R (3, 3) row-major, t (3,) mm, confidence score, run time per image in s (-1 unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0

    def to_line(self) -> str:
        """The CSV line of this estimate (no newline)."""
        R = " ".join(repr(float(v)) for v in np.asarray(self.R, float).reshape(9))
        t = " ".join(repr(float(v)) for v in np.asarray(self.t, float).reshape(3))
        return f"{int(self.scene_id)},{int(self.im_id)},{int(self.obj_id)},{float(self.score)!r},{R},{t},{float(self.time)!r}"


def _numbers(text: str, n: int, what: str, path: Path, lineno: int) -> np.ndarray:
    parts = text.split()
    if len(parts) != n:
        raise DataError(path, f"line {lineno}: {what} must have {n} space-separated numbers, found {len(parts)}")
    try:
        arr = np.array([float(p) for p in parts])
    except ValueError:
        raise DataError(path, f"line {lineno}: {what} holds a value that is not a number ({text.strip()!r})") from None
    if not np.all(np.isfinite(arr)):
        raise DataError(path, f"line {lineno}: {what} contains NaN or infinite values")
    return arr


def _int(text: str, what: str, path: Path, lineno: int) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise DataError(path, f"line {lineno}: {what} must be an integer, found {text.strip()!r}") from None


def _float(text: str, what: str, path: Path, lineno: int) -> float:
    try:
        v = float(text.strip())
    except ValueError:
        raise DataError(path, f"line {lineno}: {what} must be a number, found {text.strip()!r}") from None
    if not math.isfinite(v):
        raise DataError(path, f"line {lineno}: {what} is {v} (must be finite)")
    return v


def parse_line(line: str, path: Path, lineno: int, known_obj_ids: set[int] | None = None,
               rot_atol: float = 1e-2) -> PoseEstimate:
    """Parse and validate one results line; errors name the file and the line."""
    elems = line.rstrip("\r\n").split(",")
    if len(elems) != 7:
        raise DataError(path, f"line {lineno}: expected 7 comma-separated fields ({HEADER}), found {len(elems)}")
    scene_id = _int(elems[0], "scene_id", path, lineno)
    im_id = _int(elems[1], "im_id", path, lineno)
    obj_id = _int(elems[2], "obj_id", path, lineno)
    if known_obj_ids is not None and obj_id not in known_obj_ids:
        known = ", ".join(str(i) for i in sorted(known_obj_ids))
        raise DataError(path, f"line {lineno}: unknown object id {obj_id} (the dataset has {known})")
    score = _float(elems[3], "score", path, lineno)
    R = _numbers(elems[4], 9, "R", path, lineno).reshape(3, 3)
    t = _numbers(elems[5], 3, "t", path, lineno)
    time = _float(elems[6], "time", path, lineno)
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if dev > rot_atol or abs(det - 1.0) > 3 * rot_atol:
        raise DataError(path, f"line {lineno}: R is not a rotation (max |R^T R - I| = {dev:.3g}, det = {det:.4g}; "
                              f"tolerance {rot_atol:g})")
    return PoseEstimate(scene_id, im_id, obj_id, score, R, t, time)


def read_results(path: str | Path, known_obj_ids: Iterable[int] | None = None, rot_atol: float = 1e-2,
                 check_times: bool = True) -> list[PoseEstimate]:
    """Read a BOP 19 results CSV (header optional, blank lines skipped) with per-line validation."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "results file not found")
    known = None if known_obj_ids is None else {int(i) for i in known_obj_ids}
    out: list[PoseEstimate] = []
    times: dict[tuple[int, int], tuple[float, int]] = {}
    try:
        fh = open(path, "r", encoding="utf-8")
    except OSError as exc:
        raise DataError(path, f"cannot open: {exc.strerror}") from None
    with fh:
        try:
            for lineno, line in enumerate(fh, start=1):
                if not line.strip():
                    continue
                if lineno == 1 and line.strip().replace(" ", "") == HEADER:
                    continue
                if lineno == 1 and line.lower().startswith("scene_id"):
                    raise DataError(path, f"line 1: header must be {HEADER!r}, found {line.strip()!r}")
                est = parse_line(line, path, lineno, known, rot_atol)
                if check_times:
                    key = (est.scene_id, est.im_id)
                    if key in times and times[key][0] != est.time:
                        raise DataError(path, f"line {lineno}: time {est.time} differs from {times[key][0]} on line "
                                              f"{times[key][1]} for the same image (scene {key[0]}, image {key[1]}); "
                                              "BOP 19 needs one run time per image")
                    times.setdefault(key, (est.time, lineno))
                out.append(est)
        except UnicodeDecodeError:
            raise DataError(path, "not a text file (cannot decode as UTF-8)") from None
    return out


def write_results(path: str | Path, estimates: Iterable[PoseEstimate]) -> Path:
    """Write estimates as a BOP 19 results CSV (with header), atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(HEADER + "\n")
            for est in estimates:
                fh.write(est.to_line() + "\n")
    return path


def estimates_from_gt(dataset, split: str, targets=None, score: float | None = None,
                      time: float = -1.0) -> list[PoseEstimate]:
    """Estimates equal to the GT poses of every target object's GTs (score: the GT's visib_fract unless given)."""
    targets = dataset.test_targets() if targets is None else targets
    wanted: dict[tuple[int, int], set[int]] = {}
    for tg in targets:
        wanted.setdefault((tg.scene_id, tg.im_id), set()).add(tg.obj_id)
    sp = dataset.split(split)
    out = []
    for (scene_id, im_id), objs in sorted(wanted.items()):
        rec = sp.scene(scene_id).image(im_id)
        for g, gt in enumerate(rec.gts):
            if gt.obj_id in objs:
                s = score if score is not None else (float(rec.gt_infos[g].visib_fract) if rec.gt_infos else 1.0)
                out.append(PoseEstimate(scene_id, im_id, gt.obj_id, s, np.asarray(gt.R, float),
                                        np.asarray(gt.t, float).reshape(3), time))
    return out
