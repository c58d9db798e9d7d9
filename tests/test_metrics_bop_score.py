"""BOP 19 scoring (matching, validity, recall, AR), ADD(S) figures, PoseCNN AUC, and `keygnet eval-poses`."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from keygnet.bop.dataset import BopDataset, Target
from keygnet.cli import main
from keygnet.errors import DataError
from keygnet.metrics import (Bop19Config, add, estimates_from_gt, evaluate_bop19, symmetric_obj_ids,
                             symmetry_transformations, vocap, write_results)
from keygnet.metrics.bop_score import assign_errors, dataset_key, greedy_match, gt_validity


@pytest.fixture(scope="module")
def lmo(lmo_root):
    return BopDataset(lmo_root)


@pytest.fixture(scope="module")
def lmo_gt(lmo):
    return estimates_from_gt(lmo, "test")


@pytest.fixture(scope="module")
def synth(synth_root):
    """conftest's synthetic BOP dataset: LM-O models, a can (continuous symmetry), a box (discrete), a mug."""
    return BopDataset(synth_root)


# ------------------------------------------------------------------ whole evaluations

def test_gt_as_estimates_scores_one_on_the_real_lmo_frame(lmo, lmo_gt):
    s = evaluate_bop19(lmo, lmo_gt)
    assert s["n_targets"] == 8
    assert s["ar"] == s["ar_vsd"] == s["ar_mssd"] == s["ar_mspd"] == 1.0
    assert all(v["ar"] == 1.0 for v in s["per_object"].values())
    assert s["add_s"]["recall_0.1d"] == 1.0 and s["add_s"]["add_s_auc"]["mean_over_objects"] == 1.0
    assert s["add_s"]["symmetric_ids_recall"] == [10, 11] and s["vsd_delta"] == 15.0


def test_gt_as_estimates_scores_one_on_synthetic_scenes(synth):
    ests = estimates_from_gt(synth, "test")
    assert ests
    s = evaluate_bop19(synth, ests)
    assert s["n_targets"] >= 3
    assert s["ar"] == s["ar_vsd"] == s["ar_mssd"] == s["ar_mspd"] == 1.0
    # objects with a continuous symmetry, turned about their axis by an angle between the 315 steps: still 1.0
    cont = {o for o, i in synth.models_info.items() if i.symmetries_continuous}
    turned = []
    for e in ests:
        if e.obj_id in cont:
            sym = synth.models_info[e.obj_id].symmetries_continuous[0]
            Rc = Rotation.from_rotvec(np.asarray(sym["axis"]) / np.linalg.norm(sym["axis"]) * 1.2345).as_matrix()
            tc = sym["offset"] - Rc @ sym["offset"]
            e = replace(e, R=e.R @ Rc, t=e.R @ tc + e.t)
        turned.append(e)
    assert cont & {e.obj_id for e in ests}, "the synthetic test split should hold an object with a continuous symmetry"
    s = evaluate_bop19(synth, turned, config=Bop19Config(errors=("mssd", "mspd")))
    assert s["ar_mssd"] == s["ar_mspd"] == 1.0


def test_flipped_eggbox_still_scores_one_on_mssd(lmo, lmo_gt):
    sym = symmetry_transformations(lmo.models_info[10])[1]  # eggbox's discrete symmetry
    ests = []
    for e in lmo_gt:
        if e.obj_id == 10:
            R = e.R @ sym["R"]
            t = e.R @ sym["t"] + e.t
            pts = lmo.model(10, eval=True).vertices
            assert add(R, t, e.R, e.t, pts) > 0.3 * lmo.models_info[10].diameter  # really a different pose
            e = replace(e, R=R, t=t)
        ests.append(e)
    s = evaluate_bop19(lmo, ests, config=Bop19Config(errors=("mssd", "mspd")))
    assert s["per_object"]["10"]["ar_mssd"] == 1.0 and s["ar_mssd"] == 1.0
    assert s["per_object"]["10"]["ar_mspd"] == 1.0
    assert s["per_object"]["10"]["add_s_recall_0.1d"] == 1.0  # eggbox is scored with ADI in LM-O
    assert s["per_object"]["10"]["add_auc"] < 0.5  # plain ADD sees the flip


def test_a_known_shift_gives_the_recall_geometry_says(lmo, lmo_gt):
    d = lmo.models_info[1].diameter
    ests = [replace(e, t=e.t + np.array([0.12 * d, 0.0, 0.0])) if e.obj_id == 1 else e for e in lmo_gt]
    s = evaluate_bop19(lmo, ests, config=Bop19Config(errors=("mssd",)))
    # MSSD of a pure translation is its length (ape has no symmetry): 0.12 d passes the thresholds 0.15 .. 0.5
    np.testing.assert_array_equal(s["per_object"]["1"]["recall_mssd"], [0, 0, 1, 1, 1, 1, 1, 1, 1, 1])
    assert s["per_object"]["1"]["ar_mssd"] == pytest.approx(0.8)
    assert s["ar_mssd"] == pytest.approx((7 + 0.8) / 8)
    assert s["per_object"]["1"]["add_s_recall_0.1d"] == 0.0
    errs = json.loads(json.dumps(s["add_s"]["errors_mm"]))["add"]["1"]
    assert errs[0] == pytest.approx(0.12 * d, rel=1e-12)  # ADD of a shift is its length


def test_missing_and_low_scored_estimates(lmo, lmo_gt):
    keep = [e for e in lmo_gt if e.obj_id not in (5, 6)]  # two targets get no estimate
    wrong = replace([e for e in lmo_gt if e.obj_id == 8][0], t=np.array([0.0, 0.0, 3000.0]), score=5.0)
    s = evaluate_bop19(lmo, keep + [wrong], config=Bop19Config(errors=("mssd", "mspd")))
    # inst_count is 1: only the top-scored estimate of object 8 (the wrong one) is evaluated
    assert s["n_estimates_evaluated"] == 6
    assert s["ar_mssd"] == pytest.approx(5 / 8) and s["ar_mspd"] == pytest.approx(5 / 8)
    assert s["per_object"]["5"]["ar"] == 0.0 and s["per_object"]["8"]["ar"] == 0.0
    assert s["ar_complete"] is False


def test_add_s_outcomes_per_target_instance_pool_to_the_recall(synth):
    from keygnet.metrics.bop_score import OUTCOME_KEYS, add_s_outcomes

    ests = estimates_from_gt(synth, "test")
    kept, shifts = [], {}
    for n, e in enumerate(ests):
        if n % 5 == 4:
            continue  # no estimate for this GT
        d = synth.models_info[e.obj_id].diameter
        f = (0.05, 0.2, 0.0)[n % 3]  # below, above and at zero of the 0.1 d threshold
        kept.append(replace(e, t=e.t + np.array([f * d, 0.0, 0.0])))
        shifts[(e.scene_id, e.im_id, e.obj_id)] = f * d
    s = evaluate_bop19(synth, kept, config=Bop19Config(errors=("mssd",)))
    out = add_s_outcomes(s)
    assert out == s["add_s"]["per_target"] and len(out) == s["n_targets"] and all(set(r) == set(OUTCOME_KEYS)
                                                                                   for r in out)
    ok = np.array([r["ok"] for r in out], float)
    assert 0 < ok.mean() < 1 and ok.mean() == pytest.approx(s["add_s"]["recall_0.1d"], abs=1e-15)
    for o, v in s["per_object"].items():
        mine = [r["ok"] for r in out if r["obj_id"] == int(o)]
        assert len(mine) == v["targets"] and np.mean(mine) == pytest.approx(v["add_s_recall_0.1d"], abs=1e-15)
    keys = [(r["scene_id"], r["im_id"], r["obj_id"], r["gt_id"]) for r in out]
    assert len(set(keys)) == len(keys)
    sym = set(s["add_s"]["symmetric_ids_recall"])
    sp = synth.split("test")
    for r in out:
        rec = sp.scene(r["scene_id"]).image(r["im_id"])
        assert rec.gts[r["gt_id"]].obj_id == r["obj_id"]  # gt_id indexes the image's scene_gt list
        assert r["symmetric"] == (r["obj_id"] in sym) and r["diameter_mm"] == synth.models_info[r["obj_id"]].diameter
        key = (r["scene_id"], r["im_id"], r["obj_id"])
        if r["err_mm"] is None:
            assert r["ok"] is False
        elif not r["symmetric"] and key in shifts:  # ADD of a shift is its length (one instance per object here)
            assert r["err_mm"] == pytest.approx(shifts[key], abs=1e-6)
            assert r["ok"] == (r["err_mm"] < 0.1 * r["diameter_mm"])
    assert any(r["err_mm"] is None for r in out)
    json.dumps(out, allow_nan=False)  # plain JSON: no inf
    with pytest.raises(DataError, match="per-target"):
        add_s_outcomes({"ar": 1.0})


# ------------------------------------------------------------------ the pieces, against BOP's loops

def _bop_match(errs, ths, valid):
    """pose_matching.match_poses (one condition), as dict loops: returns the set of matched GT ids."""
    gt_matched = []
    for e in errs:  # already in decreasing score
        best_gt, best_err = -1, ths
        for g, err in enumerate(e):
            if valid[g] and g not in gt_matched and err < best_err:
                best_gt, best_err = g, err
        if best_gt >= 0:
            gt_matched.append(best_gt)
    return set(gt_matched)


def test_greedy_matching_equals_bop_loops():
    rng = np.random.default_rng(0)
    for _ in range(200):
        E, G, C = rng.integers(1, 5), rng.integers(1, 5), 6
        errs = np.round(rng.uniform(0, 1, (E, G, C)), 1)  # ties happen
        errs[rng.uniform(size=errs.shape) < 0.1] = np.inf
        ths = rng.uniform(0.05, 1.0, C)
        valid = rng.uniform(size=G) < 0.8
        m = greedy_match(errs, ths, valid)
        for c in range(C):
            assert set(np.nonzero(m[:, c])[0]) == _bop_match(errs[:, :, c], ths[c], valid)


def test_assign_errors_takes_lowest_free_gt_in_score_order():
    errs = np.array([[1.0, 0.5, 9.0], [0.7, 0.2, 3.0]])
    np.testing.assert_array_equal(assign_errors(errs, np.array([True, True, True])), [0.7, 0.5, np.inf])
    np.testing.assert_array_equal(assign_errors(errs, np.array([True, False, True])), [1.0, np.inf, 3.0])


def test_gt_validity_rules(lmo):
    rec = lmo.split("test").scene(2).image(3)
    visib = np.array([i.visib_fract for i in rec.gt_infos])
    counts = {gt.obj_id: 1 for gt in rec.gts if gt.obj_id != 5}
    v = gt_validity(rec, counts, -1.0)
    np.testing.assert_array_equal(v, [gt.obj_id != 5 for gt in rec.gts])
    v = gt_validity(rec, counts, 0.5)
    np.testing.assert_array_equal(v, [(gt.obj_id != 5) and visib[g] >= 0.5 for g, gt in enumerate(rec.gts)])


def test_vocap_hand_example_and_limits():
    # errors 10, 20 mm, one above 100 mm, one miss: steps 0.25 over (0, 10], 0.5 over (10, 20] and (20, 100]
    assert vocap([10.0, 20.0, 150.0, np.inf]) == pytest.approx((10 * 0.25 + 10 * 0.5 + 80 * 0.5) / 100)
    assert vocap([]) == 0.0 and vocap([np.inf, 200.0]) == 0.0
    assert vocap(np.zeros(5)) == 1.0
    # many uniform errors on [0, 100]: the area under a straight line from 0 to 1
    assert vocap(np.linspace(0, 100, 10001)) == pytest.approx(0.5, abs=1e-3)


def test_symmetric_ids_and_dataset_keys(lmo):
    assert dataset_key("lmo-sample") == "lmo" and dataset_key("lm") == "lm" and dataset_key("T-LESS") == "tless"
    assert symmetric_obj_ids("ycbv") == [1, 13, 14, 16, 18, 19, 20, 21]
    assert symmetric_obj_ids("ycbv", convention="posecnn") == [13, 16, 19, 20, 21]
    assert symmetric_obj_ids("lm") == [3, 7, 10, 11] and symmetric_obj_ids("icbin") == [1]
    assert symmetric_obj_ids("my-objects", lmo.models_info) == [10, 11]  # unknown dataset: from models_info


def test_targets_with_more_instances_than_estimates(lmo, lmo_gt):
    # a target asking for 2 instances of object 1 while the image holds one: the extra estimate is a false positive
    targets = [Target(2, 3, 1, 2)]
    extra = replace(lmo_gt[0], t=lmo_gt[0].t + 500.0, score=0.1)
    s = evaluate_bop19(lmo, [lmo_gt[0], extra], targets=targets, config=Bop19Config(errors=("mssd",)))
    assert s["n_targets"] == 1 and s["n_estimates_evaluated"] == 2 and s["ar_mssd"] == 1.0


# ------------------------------------------------------------------ command line

def test_eval_poses_cli_writes_scores_table_and_curves(lmo_root, lmo, lmo_gt, tmp_path, capsys):
    csv = write_results(tmp_path / "gt_lmo-test.csv", lmo_gt)
    out = tmp_path / "eval"
    assert main(["eval-poses", str(csv), "--dataset", str(lmo_root), "--split", "test", "--out", str(out),
                 "--no-progress"]) == 0
    scores = json.loads((out / "scores.json").read_text())
    for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd"):
        assert scores[k] == 1.0
    assert set(scores["per_object"]) == {str(i) for i in lmo.obj_ids}
    assert scores["add_s"]["recall_0.1d"] == 1.0 and "errors_mm" not in scores["add_s"]
    assert "per_target" not in scores["add_s"]  # the outcomes have their own file
    outcomes = json.loads((out / "add_s_outcomes.json").read_text())
    assert len(outcomes) == 8 and all(r["ok"] for r in outcomes)
    table = (out / "scores.md").read_text()
    assert "| 10 | 1 | 100.0 |" in table
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "AR (BOP 19) 1.0000" in capsys.readouterr().out


def test_eval_poses_without_vsd_does_not_call_the_mean_bop19_ar(lmo_root, lmo_gt, tmp_path, capsys):
    csv = write_results(tmp_path / "gt_lmo-test.csv", lmo_gt)
    out = tmp_path / "eval"
    assert main(["eval-poses", str(csv), "--dataset", str(lmo_root), "--out", str(out), "--errors", "mssd,mspd",
                 "--no-progress", "--no-add-s"]) == 0
    printed = capsys.readouterr().out
    assert "AR (BOP 19)" not in printed and "mean of AR_MSSD, AR_MSPD (not BOP 19 AR: no VSD) 1.0000" in printed
    scores = json.loads((out / "scores.json").read_text())
    assert scores["ar_complete"] is False and scores["ar_label"].startswith("mean of AR_MSSD, AR_MSPD")
    table = (out / "scores.md").read_text()
    assert "AR (BOP 19)" not in table and "- mean of AR_MSSD, AR_MSPD" in table


def test_eval_poses_cli_reports_bad_csv_cleanly(lmo_root, tmp_path, capsys):
    csv = tmp_path / "bad.csv"
    csv.write_text("2,3,42,1.0,1 0 0 0 1 0 0 0 1,0 0 1000,-1\n")
    assert main(["eval-poses", str(csv), "--dataset", str(lmo_root), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "line 1: unknown object id 42" in err
    assert main(["eval-poses", str(csv), "--dataset", str(lmo_root), "--out", str(tmp_path / "o"),
                 "--errors", "vsd,foo"]) == 2
    assert "unknown error type(s) foo" in capsys.readouterr().err


def test_evaluator_symmetries_by_name(synth):
    from keygnet.metrics import Bop19Evaluator

    ev = Bop19Evaluator(synth, "test")
    box = ev.symmetries(102)  # the procedural box: the identity and three discrete half-turns
    assert box.R.shape == (4, 3, 3) and box.t.shape == (4, 3)
    np.testing.assert_array_equal(ev.symmetries(103).R, np.eye(3)[None])  # the mug has none
