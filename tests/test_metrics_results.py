"""BOP 19 results CSV: round trip, and clear errors that name the line."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from keygnet.errors import DataError
from keygnet.metrics import PoseEstimate, read_results, write_results
from keygnet.metrics.results import HEADER

R0 = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
GOOD = f"2,3,1,0.9,{' '.join(map(str, R0.reshape(-1)))},1.5 -2.25 800.125,0.5"


def test_round_trip(tmp_path):
    ests = [PoseEstimate(2, 3, 1, 0.9, R0, np.array([1.5, -2.25, 800.125]), 0.5),
            PoseEstimate(2, 3, 5, 0.123456789012345, np.eye(3), np.array([0.0, 0.0, 1e3]), 0.5),
            PoseEstimate(7, 1, 5, 1.0, R0.T, np.array([-3.0, 4.0, 5.0]), -1.0)]
    path = write_results(tmp_path / "r.csv", ests)
    assert path.read_text().splitlines()[0] == HEADER
    back = read_results(path, known_obj_ids=[1, 5])
    assert len(back) == 3
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.R, b.R)  # repr() round-trips float64 exactly
        np.testing.assert_array_equal(a.t, b.t)


def test_header_is_optional_and_blank_lines_are_skipped(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text(GOOD + "\n\n" + GOOD.replace("2,3,1", "2,4,1") + "\n")
    assert [e.im_id for e in read_results(p)] == [3, 4]


@pytest.mark.parametrize("line, needle", [
    ("2,3,1,0.9,1 0 0 0 1 0 0 0 1,1 2 3", "expected 7 comma-separated fields"),
    ("2,3,x,0.9,1 0 0 0 1 0 0 0 1,1 2 3,-1", "obj_id must be an integer"),
    ("2,3,1,0.9,1 0 0 0 1 0 0 0,1 2 3,-1", "R must have 9"),
    ("2,3,1,0.9,1 0 0 0 1 0 0 0 1,1 2 abc,-1", "t holds a value that is not a number"),
    ("2,3,1,0.9,1 0 0 0 nan 0 0 0 1,1 2 3,-1", "R contains NaN"),
    ("2,3,1,0.9,1 0 0 0 1 0 0 0 1,1 2 inf,-1", "t contains NaN or infinite"),
    ("2,3,1,nan,1 0 0 0 1 0 0 0 1,1 2 3,-1", "score is nan"),
    ("2,3,1,0.9,1 0 0 0 1 0 0 0 1,1 2 3,nan", "time is nan"),
    ("2,3,99,0.9,1 0 0 0 1 0 0 0 1,1 2 3,-1", "unknown object id 99"),
    ("2,3,1,0.9,2 0 0 0 1 0 0 0 1,1 2 3,-1", "R is not a rotation"),
    ("2,3,1,0.9,1 0 0 0 1 0 0 0 -1,1 2 3,-1", "R is not a rotation"),  # a reflection (det -1)
])
def test_bad_lines_name_the_line(tmp_path, line, needle):
    p = tmp_path / "r.csv"
    p.write_text(HEADER + "\n" + GOOD + "\n" + line + "\n")
    with pytest.raises(DataError) as exc:
        read_results(p, known_obj_ids=[1, 5])
    msg = str(exc.value)
    assert "line 3" in msg and needle in msg and str(p) in msg


def test_inconsistent_times_within_an_image(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text(GOOD + "\n" + GOOD.replace("2,3,1", "2,3,5").replace(",0.5", ",0.7") + "\n")
    with pytest.raises(DataError, match="line 2: time 0.7 differs from 0.5 on line 1"):
        read_results(p)
    assert len(read_results(p, check_times=False)) == 2


def test_missing_file_and_bad_header(tmp_path):
    with pytest.raises(DataError, match="results file not found"):
        read_results(tmp_path / "nope.csv")
    p = tmp_path / "r.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t\n" + GOOD + "\n")
    with pytest.raises(DataError, match="line 1: header must be"):
        read_results(p)
