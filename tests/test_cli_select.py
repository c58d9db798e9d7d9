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


def test_select_holds_out_segments_and_keeps_a_baseline_it_does_not_beat(bank_inputs, capsys):
    base, ds = bank_inputs
    out = base / "sel_hold.json"
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"), "--oracle",
               "--scheme", "offset", "--noise-mm", "1", "--noise-per-100mm", "10", "--num-keypoints", "8",
               "--baseline", "box_x1", "--holdout", "0.3", "--beam", "1", "--init-pool", "4", "--out", str(out),
               "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| kept |" in printed
    p = json.loads(out.read_text())["params"]
    assert p["holdout"] == 0.3
    for o in ("1", "2"):
        hv = p["holdout_values"][o]
        assert set(hv) == {"search", "box_x1"}
        # the kept subset is the better one on the held-out segments; on a tie, the baseline
        assert p["kept"][o] == ("search" if hv["search"] < hv["box_x1"] else "box_x1")
        if p["kept"][o] == "box_x1":
            assert p["families"][o] == ["box_x1"] * 8
        assert f"| {p['kept'][o]} |" in printed
    # a family of another size is refused, naming the ones that fit
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"), "--oracle",
               "--scheme", "offset", "--num-keypoints", "4", "--baseline", "box_x1", "--out", str(base / "x.json"),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--baseline 'box_x1' has 8 candidates" in err and "fps" in err
    assert not (base / "x.json").exists()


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


def test_error_model_recovers_the_oracle_and_feeds_the_oracle_back(bank_inputs, capsys):
    base, ds = bank_inputs
    out = base / "em"
    rc = main(["error-model", "--segments", str(base / "train.npz"), "--keypoints", str(base / "bank.json"),
               "--oracle", "--scheme", "offset", "--noise-mm", "2", "--noise-per-100mm", "8", "--noise-shared", "0.3",
               "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "offset: sigma = " in printed
    model = json.loads((out / "noise_model.json").read_text())
    assert model["noise_per_100mm"] == pytest.approx(8.0, rel=0.3) and model["shared"] == pytest.approx(0.3, abs=0.15)
    md = (out / "error_model.md").read_text()
    for needle in ("Fitted oracle noise", "By bank family", "| shell_1.5 |", "| centre |", "W1"):
        assert needle in md, needle
    assert (out / "error_model.png").stat().st_size > 1000
    # the fitted noise drives the oracle of select and pose-estimate
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"), "--oracle",
               "--scheme", "offset", "--noise-model", str(out / "noise_model.json"), "--num-keypoints", "3",
               "--out", str(base / "sel_nm.json"), "--no-progress"])
    assert rc == 0
    assert json.loads((base / "sel_nm.json").read_text())["params"]["source"] == "oracle"
    rc = main(["pose-estimate", "--segments", str(base / "val.npz"), "--keypoints", str(base / "sel_nm.json"),
               "--scheme", "offset", "--oracle", "--noise-model", str(out / "noise_model.json"),
               "--out", str(base / "est.csv"), "--no-progress"])
    assert rc == 0 and (base / "est.csv").is_file()
    capsys.readouterr()
    # a noise model of another scheme, or beside the noise flags, is refused
    rc = main(["pose-estimate", "--segments", str(base / "val.npz"), "--keypoints", str(base / "sel_nm.json"),
               "--scheme", "radial", "--oracle", "--noise-model", str(out / "noise_model.json"),
               "--out", str(base / "est2.csv"), "--no-progress"])
    assert rc == 2 and "measured on 'offset' votes" in capsys.readouterr().err
    rc = main(["select", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"), "--oracle",
               "--scheme", "offset", "--noise-model", str(out / "noise_model.json"), "--noise-mm", "3",
               "--num-keypoints", "3", "--out", str(base / "x.json"), "--no-progress"])
    assert rc == 2 and "drop --noise-mm" in capsys.readouterr().err


def test_error_model_of_a_network(bank_inputs, capsys):
    base, ds = bank_inputs
    run = base / "bankrun"
    if not (run / "regressor.pt").is_file():
        assert main(["pose-train", "--segments", str(base / "train.npz"), "--keypoints", str(base / "bank.json"),
                     "--scheme", "offset", "--preset", "tiny", "--out", str(run), "--no-progress"]) == 0
    rc = main(["error-model", "--segments", str(base / "val.npz"), "--keypoints", str(base / "bank.json"),
               "--bank", str(run / "regressor.pt"), "--out", str(base / "em_net")])
    assert rc == 0
    model = json.loads((base / "em_net" / "noise_model.json").read_text())
    assert model["scheme"] == "offset" and model["source"] == str(run / "regressor.pt") and model["samples"] > 0
