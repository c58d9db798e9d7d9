"""`keygnet bank` -> `keygnet select` end to end: with the oracle, and with a vote network trained on the bank."""

from __future__ import annotations

import json

import numpy as np
import pytest

from keygnet.cli import main
from keygnet.keypoints.bank import bank_from_keypoint_set
from keygnet.keypoints.io import load_keypoints
from keygnet_tiny import make_dataset, make_segments


@pytest.fixture(scope="module")
def bank_inputs(tmp_path_factory):
    base = tmp_path_factory.mktemp("select")
    ds = make_dataset(base / "ds")
    make_segments(ds, per_object=10, points=64, seed=0).save(base / "train.npz")
    make_segments(ds, per_object=8, points=64, seed=1).save(base / "val.npz")
    rc = main(["bank", str(ds), "--out", str(base / "bank.json"), "--fps", "4", "--shells", "0.5", "1.5",
               "--per-shell", "3", "--box-scales", "1", "--samples", "2000"])
    assert rc == 0
    return base, ds


def test_bank_file_names_the_families(bank_inputs, capsys):
    base, ds = bank_inputs
    bank = bank_from_keypoint_set(load_keypoints(base / "bank.json"))
    assert bank.families == ("fps",) * 4 + ("shell_0.5",) * 3 + ("shell_1.5",) * 3 + ("box_x1",) * 8
    assert sorted(bank.keypoints) == [1, 2] and bank.keypoints[1].shape == (18, 3)


def test_select_with_the_oracle_writes_bank_candidates(bank_inputs, capsys):
    base, ds = bank_inputs
    out = base / "sel.json"
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"), "--oracle",
               "--scheme", "offset", "--noise-mm", "1", "--noise-per-100mm", "10", "--num-keypoints", "4",
               "--objective", "kp_err", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| object | segments | keypoint error |" in printed
    sel = load_keypoints(out)
    bank = bank_from_keypoint_set(load_keypoints(base / "bank.json"))
    doc = json.loads(out.read_text())
    for o in (1, 2):
        idx = doc["params"]["indices"][str(o)]
        assert len(idx) == 4 and sel.keypoints[o].shape == (4, 3)
        np.testing.assert_allclose(sel.keypoints[o], bank.keypoints[o][idx])
        # noise grows with the voter-keypoint distance: the keypoint-error objective keeps off the far shell
        assert "shell_1.5" not in doc["params"]["families"][str(o)]
    assert sel.vote_type == "offset" and doc["params"]["fixed_columns"] == 1  # the centre, as PVN3D votes it


def test_select_with_a_network_trained_on_the_bank(bank_inputs, capsys):
    base, ds = bank_inputs
    run = base / "bankrun"
    rc = main(["pose-train", "--segments", str(base / "train.npz"), "--keypoints", str(base / "bank.json"),
               "--scheme", "offset", "--mode", "mimo", "--preset", "tiny", "--out", str(run), "--no-progress"])
    assert rc == 0
    out = base / "sel_net.json"
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"), "--bank",
               str(run / "regressor.pt"), "--num-keypoints", "3", "--beam", "2", "--out", str(out), "--no-progress"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["params"]["source"] == str(run / "regressor.pt") and doc["params"]["objective"] == "add_s"
    assert all(len(v) == 3 for v in doc["params"]["indices"].values())
    # a network trained on other keypoints is refused
    other = base / "other.json"
    kp = json.loads((base / "bank.json").read_text())
    kp["keypoints"] = {o: [[c + 1.0 for c in row] for row in rows] for o, rows in kp["keypoints"].items()}
    other.write_text(json.dumps(kp))
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(other), "--bank",
               str(run / "regressor.pt"), "--num-keypoints", "3", "--out", str(base / "x.json"), "--no-progress"])
    assert rc == 2 and "not trained on the bank" in capsys.readouterr().err
