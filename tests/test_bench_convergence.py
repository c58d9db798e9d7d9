"""keygnet.bench.convergence: time to a fraction of each keypoint set's constant-vote floor."""

from __future__ import annotations

import numpy as np
import pytest

from keygnet.bench.convergence import RELATIVE_TARGETS, add_relative_times, baseline_floor, rel_key, relative_time
from keygnet.pose.regressor import constant_baseline_error

from test_pose_regressor import KEYPOINTS, tiny_segments

HIST = [{"epoch": 1, "step": 10, "elapsed_s": 1.0, "val_err": 9.0},
        {"epoch": 2, "step": 20, "elapsed_s": 2.0, "val_err": 4.0},
        {"epoch": 3, "step": 30, "elapsed_s": 3.0, "val_err": 3.0}]


def test_relative_time_is_time_to_a_fraction_of_the_floor():
    r = relative_time(HIST, floor=10.0, fractions=(0.5, 0.2))
    assert r[rel_key(0.5)] == 2.0 and rel_key(0.5) == "time_to_50pct_floor_s"
    assert r["val_err_rel"] == pytest.approx(0.3) and r["baseline_err"] == 10.0
    assert r[rel_key(0.2)] is None
    # the same history against a larger floor (farther keypoints: larger votes) reaches the fraction sooner
    assert relative_time(HIST, floor=20.0, fractions=(0.5,))[rel_key(0.5)] == 1.0
    assert relative_time(HIST, floor=float("nan"))[rel_key(0.9)] is None
    assert set(relative_time(HIST, 10.0)) == {"baseline_err", "val_err_rel", *map(rel_key, RELATIVE_TARGETS)}


def test_baseline_floor_weights_objects_by_validation_segments():
    seg = tiny_segments(12)
    val = seg.subset(np.array([0, 1, 3, 5, 7]))  # object 1 at even indices: 1 segment; object 2: 4
    per = {o: constant_baseline_error(seg, val.of_object(o), KEYPOINTS, "offset") for o in (1, 2)}
    assert baseline_floor(seg, val, KEYPOINTS, "offset") == pytest.approx((per[1] + 4 * per[2]) / 5)
    assert baseline_floor(seg, val, KEYPOINTS, "offset", [2]) == pytest.approx(per[2])
    assert np.isnan(baseline_floor(seg, val, KEYPOINTS, "offset", [99]))


def test_add_relative_times_fills_the_rows_of_units_with_a_history():
    seg = tiny_segments(12)
    floor = baseline_floor(seg, seg, KEYPOINTS, "offset")
    hist = [{"epoch": 1, "step": 5, "elapsed_s": 4.0, "val_err": floor * 0.8},
            {"epoch": 2, "step": 10, "elapsed_s": 8.0, "val_err": floor * 0.4}]
    mimo = {"rows": [{"scheme": "offset", "keypoints": "fps/dedicated", "obj_id": "all"},
                     {"scheme": "offset", "keypoints": "fps/dedicated", "obj_id": 1}], "history": {"mimo": hist}}
    siso = {"rows": [{"scheme": "offset", "keypoints": "fps/dedicated", "obj_id": "all"}],
            "history": {"obj_000001": hist, "obj_000002": hist[:1]}}
    paired = {"rows": [{"scheme": "offset", "keypoints": "fps", "obj_id": "all"}], "history": {}}
    add_relative_times([mimo, siso, paired], seg, seg, {("offset", "fps"): KEYPOINTS})
    assert mimo["rows"][0][rel_key(0.5)] == 8.0 and mimo["rows"][0]["baseline_err"] == pytest.approx(floor)
    assert mimo["rows"][0][rel_key(0.9)] == 4.0
    assert "baseline_err" not in mimo["rows"][1]  # one network for all objects: a unit-level figure, as train_s
    assert siso["rows"][0][rel_key(0.5)] is None  # object 2's network never got there
    assert "baseline_err" not in paired["rows"][0]
