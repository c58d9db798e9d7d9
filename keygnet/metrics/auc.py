"""PoseCNN's area under the accuracy-threshold curve (YCB-Video toolbox VOCap) and recall curves.

Errors above the maximum threshold (0.1 m = 100 mm) and missed targets count as infinite. The sorted finite errors
are the x positions of a step curve whose height after the k-th error is k / n (n = all targets, misses included);
the curve is extended to the maximum threshold at its last height and the area is normalised by that threshold,
with the right-endpoint rule of VOCap: sum over steps of (x_k - x_{k-1}) * y_k.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

#: PoseCNN's maximum threshold: 0.1 m, in mm.
AUC_MAX_MM = 100.0


def vocap(errors: Sequence[float] | np.ndarray, max_threshold: float = AUC_MAX_MM) -> float:
    """Area under the accuracy-vs-threshold curve in [0, 1] (PoseCNN's VOCap); errors in mm, misses as inf."""
    D = np.array(errors, dtype=np.float64).reshape(-1)
    n = len(D)
    if n == 0:
        return 0.0
    D[np.isnan(D)] = np.inf
    D[D > max_threshold] = np.inf
    d = np.sort(D)
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    rec, prec = d[finite], acc[finite]
    if len(rec) == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


def auc_per_object(errors: Mapping[int, Sequence[float]], max_threshold: float = AUC_MAX_MM) -> dict[str, object]:
    """VOCap per object, their mean over objects, and the AUC of all errors pooled; all in [0, 1]."""
    per = {int(k): vocap(v, max_threshold) for k, v in sorted(errors.items())}
    pooled = np.concatenate([np.asarray(v, np.float64).reshape(-1) for v in errors.values()]) if errors else np.zeros(0)
    return {"per_object": per, "mean": float(np.mean(list(per.values()))) if per else 0.0,
            "pooled": vocap(pooled, max_threshold)}


def recall_at(errors: Sequence[float] | np.ndarray, threshold: float) -> float:
    """Fraction of errors strictly below threshold (misses are inf)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    return float(np.mean(e < threshold)) if len(e) else 0.0


def recall_curve(errors: Sequence[float] | np.ndarray, thresholds: Sequence[float] | np.ndarray) -> np.ndarray:
    """Recall (fraction of errors < th) at each threshold: (T,)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        return np.zeros(len(th))
    return (e[None, :] < th[:, None]).mean(axis=1)
