"""keygnet.pose.error_model: the fit recovers the oracle's own noise (an independent generator) for every scheme;
the split into shared and per-voter parts; W1 across views; the noise model file."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from keygnet.bop.dataset import BopDataset
from keygnet.errors import DataError
from keygnet.keypoints.bank import BankConfig, build_bank
from keygnet.pose.error_model import (NoiseModel, binned_table, cross_view_w1, fit_noise_model,
                                      w1_beyond_distance)
from keygnet.pose.oracle import OracleConfig, OracleVotes
from keygnet.pose.schemes import get_scheme
from keygnet.pose.vote_targets import gt_keypoints_camera, segment_points_camera


@pytest.fixture(scope="module")
def lmo_segments(lmo_root, tmp_path_factory):
    from keygnet.bop.masks import derive_masks
    from keygnet.segments import SegmentConfig, extract_segments

    root = tmp_path_factory.mktemp("lmo_em") / "lmo"
    shutil.copytree(lmo_root, root)
    derive_masks(root, "test", progress=False)
    seg = extract_segments(root, "test", SegmentConfig(num_points=256), progress=False)
    seg = seg.subset(np.repeat(np.arange(len(seg)), 3))
    seg.gt_ids[:] = np.arange(len(seg))
    ds = BopDataset(root)
    bank = build_bank(ds, seg.object_ids, BankConfig(fps=0, shells=(0.5, 1.0), per_shell=3, box_scales=(),
                                                     samples=1000))
    return seg, bank.keypoints


def _votes(seg, kps, scheme, cfg):
    pred = OracleVotes(scheme, cfg).predict(seg, kps)
    pc, kc = segment_points_camera(seg), gt_keypoints_camera(seg, kps)
    gt = get_scheme(scheme).gt_votes(pc, kc, seg.K)
    return pred, gt, pc, kc


@pytest.mark.parametrize("scheme", ["offset", "radial", "vector"])
def test_fit_recovers_the_oracle_noise(lmo_segments, scheme):
    seg, kps = lmo_segments
    true = OracleConfig(noise_mm=3.0, noise_per_100mm=6.0, outlier_fraction=0.05, seed=1, shared=0.4)
    pred, gt, pc, kc = _votes(seg, kps, scheme, true)
    model, samples = fit_noise_model(scheme, pred, gt, pc, kc, seg.K, seg.obj_ids, seg.visib_fract)
    assert model.noise_per_100mm == pytest.approx(6.0, rel=0.25), model
    assert model.noise_mm == pytest.approx(3.0, abs=2.0), model
    assert model.shared == pytest.approx(0.4, abs=0.12), model
    assert model.outlier_fraction == pytest.approx(0.05, abs=0.025), model
    assert samples.shared.shape == samples.per_voter.shape == (len(seg), 6)
    # the shared part is the larger one per segment at shared = 0.4 ... of sigma^2, per voter: 0.6
    ratio = np.nanmean(samples.shared ** 2) / np.nanmean(samples.shared ** 2 + samples.per_voter ** 2)
    assert ratio == pytest.approx(0.4, abs=0.12)


def test_independent_noise_has_no_shared_part_and_exact_votes_no_error(lmo_segments):
    seg, kps = lmo_segments
    pred, gt, pc, kc = _votes(seg, kps, "offset", OracleConfig(noise_mm=5.0, seed=2))
    model, _ = fit_noise_model("offset", pred, gt, pc, kc, seg.K, seg.obj_ids)
    assert model.shared < 0.03 and model.noise_mm == pytest.approx(5.0, rel=0.1)
    assert model.noise_per_100mm < 0.5 and model.outlier_fraction < 0.002


def test_cross_view_w1_and_the_distance_test(lmo_segments):
    seg, kps = lmo_segments
    pc, kc = segment_points_camera(seg), gt_keypoints_camera(seg, kps)
    w = cross_view_w1(pc, kc, seg.obj_ids)
    assert set(w) == set(seg.object_ids) and all(v.shape == (6,) and np.all(v >= 0) for v in w.values())
    # identical segments (the same view repeated) have identical distance lists: W1 0
    one = seg.subset(np.flatnonzero(seg.obj_ids == seg.obj_ids[0]))
    same = cross_view_w1(segment_points_camera(one), gt_keypoints_camera(one, kps), one.obj_ids)
    assert np.allclose(same[int(one.obj_ids[0])], 0.0)
    pred, gt, _, _ = _votes(seg, kps, "offset", OracleConfig(noise_mm=1.0, noise_per_100mm=10.0, seed=3))
    _, samples = fit_noise_model("offset", pred, gt, pc, kc, seg.K, seg.obj_ids, seg.visib_fract)
    t = w1_beyond_distance(samples, w)
    assert t["n"] == 6 * len(w) and 0.0 <= t["r2_distance"] <= t["r2_distance_w1"] <= 1.0
    assert t["r2_distance"] > 0.5  # the oracle's error is a function of the distance
    rows = binned_table(samples, "distance", bins=3)
    assert len(rows) >= 2 and rows[-1]["per_voter_mm"] > rows[0]["per_voter_mm"]
    assert sum(r["n"] for r in rows) == samples.shared.size


def test_noise_model_file_round_trip_and_checks(tmp_path):
    m = NoiseModel("offset", 2.0, 5.0, 0.3, 0.01, 100, ((0.0, 50.0, 100, 3.0),), "test")
    back = NoiseModel.load(m.save(tmp_path / "n.json"))
    assert back == m
    cfg = back.oracle_config(seed=4)
    assert (cfg.noise_mm, cfg.noise_per_100mm, cfg.shared, cfg.outlier_fraction, cfg.seed) == (2.0, 5.0, 0.3, 0.01, 4)
    bad = m.to_json() | {"shared": 1.5}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(DataError, match="shared"):
        NoiseModel.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"units": "mm"}))
    with pytest.raises(DataError, match="noise model"):
        NoiseModel.load(tmp_path / "other.json")
