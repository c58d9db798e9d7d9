"""Training time to a validation error normalised per keypoint set.

A fixed error in mm is not a fair target across keypoint sets: keypoints farther from the surface have larger
votes and larger vote errors for any network (in the `small` run FPS reached 50 mm after 92 s and KeyGNet, whose
keypoints lie ~1.2 diameters out, never did). The normalised target is a fraction of the set's own constant-vote
floor (`keygnet.pose.regressor.constant_baseline_error`: the error of predicting each object's median training
vote): "time to get to 80 % of the floor" compares sets on their own scale, at several fractions. The validation
error of a network's history is a mean over its validation segments, so the floor is weighted the same way.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..segments import SegmentSet

#: the fractions of the constant-vote floor whose training times the confirming networks' rows report
RELATIVE_TARGETS: tuple[float, ...] = (0.9, 0.8, 0.7, 0.6, 0.5)


def rel_key(fraction: float) -> str:
    """The row key of the time to a fraction of the floor: time_to_80pct_floor_s for 0.8."""
    return f"time_to_{round(100 * fraction)}pct_floor_s"


def baseline_floor(train: SegmentSet, val: SegmentSet, keypoints: Mapping[int, np.ndarray], scheme: str,
                   obj_ids: list[int] | None = None) -> float:
    """The constant-vote validation error (mm / deg) over the validation segments of `obj_ids` (all: None), each
    object's floor weighted by its number of validation segments, as a network's validation error is."""
    from ..pose.regressor import constant_baseline_error

    objs = sorted({int(o) for o in val.obj_ids} if obj_ids is None else {int(o) for o in obj_ids})
    errs, weights = [], []
    for o in objs:
        va = val.of_object(o)
        if len(va) == 0 or len(train.of_object(o)) == 0:
            continue
        errs.append(constant_baseline_error(train, va, keypoints, scheme))
        weights.append(len(va))
    return float(np.average(errs, weights=weights)) if errs else float("nan")


def relative_time(history: list[Mapping[str, float]], floor: float,
                  fractions: tuple[float, ...] = RELATIVE_TARGETS) -> dict[str, Any]:
    """Seconds until the validation error first reached each fraction x floor (None: never; keys `rel_key`), the
    floor (`baseline_err`) and the last validation error as a fraction of it (`val_err_rel`)."""
    from ..pose.regressor import time_to_error

    out: dict[str, Any] = {"baseline_err": floor if np.isfinite(floor) else None}
    for f in fractions:
        hit = time_to_error(history, f * floor) if np.isfinite(floor) else None
        out[rel_key(f)] = None if hit is None else float(hit["elapsed_s"])
    last = history[-1].get("val_err") if history else None
    out["val_err_rel"] = None if last is None or not np.isfinite(floor) or floor <= 0 else float(last) / floor
    return out


def add_relative_times(records: list[dict[str, Any]], train: SegmentSet, val: SegmentSet,
                       keypoints_of: Mapping[tuple[str, str], Mapping[int, np.ndarray]],
                       fractions: tuple[float, ...] = RELATIVE_TARGETS) -> None:
    """Give the rows of every unit that kept its training history (the dedicated networks) the times to fractions
    of its set's constant-vote floor (`relative_time`; SISO: per object, and the pooled row the sum over objects,
    None when an object never reached it). keypoints_of[(scheme, keypoints name)]: the set's votes' keypoints
    (scheme_keypoints: with the centre where the scheme votes for it). Rows change in place."""
    floors: dict[tuple, float] = {}
    for rec in records:
        hist = rec.get("history") or {}
        rows = rec.get("rows") or []
        if not hist or not rows:
            continue
        head = rows[0]
        name = str(head["keypoints"]).split("+")[0].split("/")[0]
        kps = keypoints_of.get((head["scheme"], name))
        if kps is None:
            continue
        per: dict[Any, dict[str, Any]] = {}
        for net, h in hist.items():
            obj = int(net[4:]) if net.startswith("obj_") else None
            key = (head["scheme"], name, obj)
            if key not in floors:
                floors[key] = baseline_floor(train, val, kps, head["scheme"], None if obj is None else [obj])
            per[obj] = relative_time(h, floors[key], fractions)
        for row in rows:
            o = row.get("obj_id")
            if isinstance(o, int) and o in per:
                row.update(per[o])
            elif not isinstance(o, int):  # pooled rows: the one network, or the sum over SISO's networks
                if None in per:
                    row.update(per[None])
                else:
                    row.update(baseline_err=None, val_err_rel=None)
                    for f in fractions:
                        t = [v[rel_key(f)] for v in per.values()]
                        row[rel_key(f)] = None if any(x is None for x in t) else float(sum(t))
