"""Training time to a validation error normalised per keypoint set.

A fixed error in mm is not a fair target across keypoint sets: keypoints farther from the surface have larger
votes and larger vote errors for any network (in the `small` run FPS reached 50 mm after 92 s and KeyGNet, whose
keypoints lie ~1.2 diameters out, never did). The normalised target is a fraction of the set's own constant-vote
floor (`keygnet.pose.regressor.constant_baseline_error`: the error of predicting each object's median training
vote): "time to explain half of what can be explained" compares sets on their own scale. The validation error of
a network's history is a mean over its validation segments, so the floor is weighted the same way.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..segments import SegmentSet

#: the fraction of the constant-vote floor whose training time the confirming networks' rows report
RELATIVE_TARGET = 0.5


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


def relative_time(history: list[Mapping[str, float]], floor: float, fraction: float = RELATIVE_TARGET
                  ) -> dict[str, Any]:
    """Seconds and steps until the validation error first reached fraction x floor (None: never), with the target
    and the last validation error as a fraction of the floor."""
    from ..pose.regressor import time_to_error

    target = fraction * floor
    hit = time_to_error(history, target) if np.isfinite(target) else None
    last = history[-1].get("val_err") if history else None
    return {"rel_target": fraction, "baseline_err": floor if np.isfinite(floor) else None,
            "time_to_rel_error_s": None if hit is None else float(hit["elapsed_s"]),
            "steps_to_rel_error": None if hit is None else int(hit["step"]),
            "val_err_rel": None if last is None or not np.isfinite(floor) or floor <= 0 else float(last) / floor}


def add_relative_times(records: list[dict[str, Any]], train: SegmentSet, val: SegmentSet,
                       keypoints_of: Mapping[tuple[str, str], Mapping[int, np.ndarray]],
                       fraction: float = RELATIVE_TARGET) -> None:
    """Give the rows of every unit that kept its training history (the dedicated networks) the time to `fraction`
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
            per[obj] = relative_time(h, floors[key], fraction)
        for row in rows:
            o = row.get("obj_id")
            if isinstance(o, int) and o in per:
                row.update(per[o])
            elif not isinstance(o, int):  # pooled rows: the one network, or the sum over SISO's networks
                if None in per:
                    row.update(per[None])
                else:
                    t = [v["time_to_rel_error_s"] for v in per.values()]
                    row.update(rel_target=fraction, baseline_err=None, val_err_rel=None, steps_to_rel_error=None,
                               time_to_rel_error_s=None if any(x is None for x in t) else float(sum(t)))
