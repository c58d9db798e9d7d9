"""keygnet.pose.selection: subsets of a voted bank against exhaustive search, the batched fit against the pipeline's,
ADD(S) against keygnet.metrics, determinism, and the checks."""

from __future__ import annotations

import itertools
import shutil

import numpy as np
import pytest

from keygnet.bop.dataset import BopDataset
from keygnet.errors import ConfigError
from keygnet.keypoints.bank import BankConfig, build_bank
from keygnet.metrics.errors import add, adi
from keygnet.pose.oracle import OracleConfig, OracleVotes
from keygnet.pose.pipeline import PipelineConfig
from keygnet.pose.schemes import get_scheme
from keygnet.pose.selection import (SelectConfig, _fit, _object_data, add_s_errors, objective_value,
                                    select_subsets, subset_errors, vote_bank)
from keygnet.pose.vote_targets import gt_keypoints_camera, model_centres, scheme_keypoints


@pytest.fixture(scope="module")
def lmo_bank(lmo_root, tmp_path_factory):
    """The real LM-O frame's segments, each repeated 6 times as other GT instances (other oracle noise), and a small
    bank (FPS 4, shells at 0.5 and 1.5 diameters x 3) + the centre."""
    from keygnet.bop.masks import derive_masks
    from keygnet.segments import SegmentConfig, extract_segments

    root = tmp_path_factory.mktemp("lmo") / "lmo"
    shutil.copytree(lmo_root, root)
    derive_masks(root, "test", progress=False)
    seg = extract_segments(root, "test", SegmentConfig(num_points=256), progress=False)
    seg = seg.subset(np.repeat(np.arange(len(seg)), 6))
    seg.gt_ids[:] = np.arange(len(seg))
    ds = BopDataset(root)
    objs = seg.object_ids[:3]
    seg = seg.subset(np.flatnonzero(np.isin(seg.obj_ids, objs)))
    bank = build_bank(ds, objs, BankConfig(fps=4, shells=(0.5, 1.5), per_shell=3, box_scales=(), samples=3000))
    pts = {o: ds.model(o, eval=True).vertices[::20] for o in objs}
    return ds, seg, bank, pts


def _voted(lmo_bank, scheme="offset"):
    ds, seg, bank, pts = lmo_bank
    kps = scheme_keypoints(bank.keypoints, model_centres(ds.models_info), scheme)
    src = OracleVotes(scheme, OracleConfig(noise_mm=2.0, noise_per_100mm=6.0, outlier_fraction=0.1, seed=0, shared=0.5))
    m = len(bank.families)
    fixed = (m,) if len(next(iter(kps.values()))) > m else ()
    return vote_bank(seg, kps, src, PipelineConfig(scheme=scheme), fixed=fixed)


def test_batched_fit_and_add_match_the_pipeline_and_metrics(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank)
    # the keypoint errors are the voted keypoints' distances to the GT-posed ones
    kps = scheme_keypoints(bank.keypoints, model_centres(ds.models_info), "offset")
    np.testing.assert_allclose(bv.errors, np.linalg.norm(bv.voted - gt_keypoints_camera(seg, kps), axis=-1),
                               rtol=1e-9)
    o = int(seg.object_ids[0])
    for sym in (False, True):
        d = _object_data(bv, o, pts[o], ds.models_info[o].diameter, sym)
        cols = np.array([0, 2, 5, 7, len(bank.families)])
        R, t, ok = _fit("offset", d, cols)
        sch = get_scheme("offset")
        for s in range(len(d.voted)):
            f = sch.fit_pose(d.voted[s, cols], d.model_kp[cols], d.K[s])
            np.testing.assert_allclose(R[s], f.R, atol=1e-9)
            np.testing.assert_allclose(t[s], f.t, atol=1e-6)
        e = add_s_errors(d, R, t, ok)
        ref = (adi if sym else add)(R, t, d.R, d.t, pts[o]) / ds.models_info[o].diameter
        np.testing.assert_allclose(e, ref, rtol=1e-9)


def test_subset_errors_are_each_objects_fit_with_the_fixed_columns(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank)
    objs = [int(o) for o in seg.object_ids]
    info = ds.models_info
    cols = {objs[0]: [0, 2, 5], objs[1]: [1, 3, 4, 6]}
    e = subset_errors(bv, cols, pts, {o: info[o].diameter for o in objs}, {objs[1]: True})
    for o, c in cols.items():
        m = seg.obj_ids == o
        d = _object_data(bv, o, pts[o], info[o].diameter, o == objs[1])
        ref = add_s_errors(d, *_fit("offset", d, np.array([*c, len(bank.families)])))
        np.testing.assert_array_equal(e[m], ref)
    assert np.all(np.isnan(e[seg.obj_ids == objs[2]]))


@pytest.mark.parametrize("objective", ["add_s", "add_s_auc", "kp_err"])
def test_wide_beam_finds_the_exhaustive_optimum(lmo_bank, objective):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank)
    M = len(bank.families)
    objs = seg.object_ids
    cfg = SelectConfig(num_keypoints=4, objective=objective, beam=1000, init_pool=M, swap_passes=0)
    sel = select_subsets(bv, pts, {o: ds.models_info[o].diameter for o in objs}, {}, cfg)
    for o in objs:
        d = _object_data(bv, o, pts[o], ds.models_info[o].diameter, False)
        brute = min(objective_value("offset", d, np.array([*c, M]), cfg) for c in itertools.combinations(range(M), 4))
        assert sel[o].value == pytest.approx(brute, abs=1e-12), o
        assert len(sel[o].indices) == 4 and np.all(np.diff(sel[o].indices) > 0) and sel[o].indices.max() < M


def test_greedy_is_deterministic_and_not_worse_than_its_start(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank)
    dia = {o: ds.models_info[o].diameter for o in seg.object_ids}
    cfg = SelectConfig(num_keypoints=5, beam=2, init_pool=6, seed=1)
    a = select_subsets(bv, pts, dia, {}, cfg)
    b = select_subsets(bv, pts, dia, {}, cfg)
    for o in a:
        assert np.array_equal(a[o].indices, b[o].indices) and a[o].value == b[o].value
        assert a[o].evaluated > 1
    # kp_err picks the candidates with the smallest voted-keypoint errors: with distance-growing noise, near ones
    k = select_subsets(bv, pts, dia, {}, SelectConfig(num_keypoints=3, objective="kp_err"))
    far = set(bank.indices("shell_1.5"))
    assert all(not (set(k[o].indices) & far) for o in k)


def test_vector_subsets_use_pnp(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank, "vector")
    assert bv.voted.shape[-1] == 2
    sel = select_subsets(bv, pts, {o: ds.models_info[o].diameter for o in seg.object_ids}, {},
                         SelectConfig(num_keypoints=3, beam=1, init_pool=4, swap_passes=0))
    assert all(-1.0 <= s.value <= 0.01 for s in sel.values())


def test_checks(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    with pytest.raises(ConfigError, match="objective"):
        SelectConfig(objective="ar")
    with pytest.raises(ConfigError, match="num_keypoints"):
        SelectConfig(num_keypoints=0)
    bv = _voted(lmo_bank)
    with pytest.raises(ConfigError, match="candidates"):
        select_subsets(bv, pts, {o: 1.0 for o in seg.object_ids}, {}, SelectConfig(num_keypoints=99))
    with pytest.raises(ConfigError, match="no voted segments"):
        select_subsets(bv, pts, {o: 1.0 for o in seg.object_ids}, {}, SelectConfig(num_keypoints=3), obj_ids=[999])
