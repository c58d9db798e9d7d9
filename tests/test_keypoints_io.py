"""The keypoint file: round trip, and clear errors (naming the file) for every kind of malformed content."""

from __future__ import annotations

import json

import numpy as np
import pytest

from keygnet.errors import DataError
from keygnet.keypoints.io import FORMAT, KeypointSet, check_keypoints, load_keypoints, save_keypoints

GOOD = {1: [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]],
        5: [[1.0, 2.0, 3.0], [-40.0, 5.0, 9.0], [7.0, 70.0, -3.0]]}


def write(tmp_path, doc, name="kp.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def doc(**over):
    d = {"format": FORMAT, "format_version": 1, "units": "mm", "method": "fps",
         "keypoints": {str(k): v for k, v in GOOD.items()}}
    d.update(over)
    return d


def test_round_trip_keeps_everything(tmp_path):
    ks = KeypointSet({5: np.array(GOOD[5]), 1: np.array(GOOD[1])}, method="bbox-min", vote_type="radial", seed=3,
                     dataset="/data/lmo", params={"scale": 2.0})
    p = save_keypoints(tmp_path / "a.json", ks)
    data = json.loads(p.read_text())
    assert data["units"] == "mm" and data["frame"] == "bop_model" and data["num_keypoints"] == 3
    assert list(data["keypoints"]) == ["1", "5"]
    back = load_keypoints(p, known_obj_ids=[1, 5, 6])
    assert back.obj_ids == [1, 5] and back.method == "bbox-min" and back.vote_type == "radial"
    assert back.seed == 3 and back.dataset == "/data/lmo" and back.params == {"scale": 2.0}
    np.testing.assert_array_equal(back[5], GOOD[5])
    assert back.version == ks.version


@pytest.mark.parametrize("content,match", [
    (doc(keypoints={"1": GOOD[1], "99": GOOD[5]}), "object id 99 is not an object of the dataset"),
    (doc(keypoints={"1": [[0, 0], [1, 0], [0, 1]]}), "list of \\[x, y, z\\]"),
    (doc(keypoints={"1": [0.0, 1.0, 2.0, 3.0]}), "list of \\[x, y, z\\]"),
    (doc(keypoints={"1": [[[0, 0, 0]], [[1, 0, 0]], [[0, 1, 0]]]}), "list of \\[x, y, z\\]"),
    (doc(keypoints={"1": [[0, 0, 0], [1, "a", 0], [0, 1, 0]]}), "must be numbers"),
    (doc(keypoints={"1": [[0, 0, 0], [1, 0], [0, 1, 0]]}), "must be numbers"),
    (doc(keypoints={"1": [[0, 0, 0], [1, 0, float("nan")], [0, 1, 0]]}), "NaN"),
    (doc(keypoints={"1": [[0, 0, 0], [1, 0, float("inf")], [0, 1, 0]]}), "NaN or infinite"),
    (doc(keypoints={"1": [[0, 0, 0], [1, 0, 0]]}), "2 keypoints; at least 3"),
    (doc(keypoints={"1": [[0, 0, 0], [1, 1, 1], [2, 2, 2], [-5, -5, -5]]}), "collinear"),
    (doc(keypoints={"1": [[3, 3, 3]] * 4}), "coincide"),
    (doc(keypoints={"x": GOOD[1]}), "not an integer"),
    (doc(keypoints={"1_0": GOOD[1]}), "'1_0' is not an integer"),  # int() reads it as 10
    (doc(keypoints={" 5": GOOD[1]}), "' 5' is not an integer"),
    (doc(keypoints={"1": GOOD[1], "01": GOOD[1]}), "object ids '1' and '01' are the same object"),
    (doc(dataset=5), "'dataset' is 5; it must be a path string"),
    (doc(frame="camera"), "'frame' is 'camera'; it must be 'bop_model'"),
    (doc(format="pvnet"), "'format' is 'pvnet'"),
    (doc(format_version=2), "'format_version' is 2"),
    (doc(seed="0"), "'seed' is '0'; it must be an integer"),
    (doc(num_keypoints=8), "'num_keypoints' is 8 but the objects have 3 keypoints each"),
    (doc(keypoints={"1": GOOD[1], "5": GOOD[5] + [[0.0, 0.0, 1.0]]}), "different numbers of keypoints"),
    (doc(keypoints={}), "must map object ids"),
    (doc(keypoints=[GOOD[1]]), "must map object ids"),
    (doc(units="m"), "units are 'm'"),
    ({"objects": {"1": GOOD[1]}}, "not a keypoint file"),
    ("{\"keypoints\": {\"1\": [[0, 0, 0], ", "malformed JSON"),
])
def test_malformed_files_raise_clear_errors(tmp_path, content, match):
    p = write(tmp_path, content)
    with pytest.raises(DataError, match=match) as exc:
        load_keypoints(p, known_obj_ids=[1, 5])
    assert str(p) in str(exc.value)


def test_missing_file_and_unknown_ids_only_checked_when_known(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_keypoints(tmp_path / "nope.json")
    p = write(tmp_path, doc(keypoints={"1": GOOD[1], "99": GOOD[5]}))
    assert load_keypoints(p).obj_ids == [1, 99]


def test_save_validates_before_writing(tmp_path):
    bad = KeypointSet({1: np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])}, method="x")
    with pytest.raises(DataError, match="collinear"):
        save_keypoints(tmp_path / "bad.json", bad)
    assert not (tmp_path / "bad.json").exists()


def test_check_keypoints_min_count_and_tolerance():
    arr = check_keypoints([[0, 0, 0], [1, 0, 0]], "obj", min_count=2)
    assert arr.shape == (2, 3)
    nearly = [[0, 0, 0], [100, 0, 0], [50, 0.01, 0]]
    with pytest.raises(DataError, match="collinear"):
        check_keypoints(nearly, "obj")
    check_keypoints([[0, 0, 0], [100, 0, 0], [50, 5, 0]], "obj")
