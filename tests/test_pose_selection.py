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
from keygnet.pose.selection import (SelectConfig, _fit, _object_data, _rows, add_s_errors, holdout_rows,
                                    objective_value, select_subsets, selection_params, subset_errors, vote_bank)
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


def test_holdout_rows_partition_deterministically():
    a, b = holdout_rows(20, 0.3, 0, 5)
    assert len(b) == 6 and len(a) == 14 and sorted({*a, *b}) == list(range(20))
    assert np.all(np.diff(a) > 0) and np.all(np.diff(b) > 0)
    a2, b2 = holdout_rows(20, 0.3, 0, 5)
    assert np.array_equal(a, a2) and np.array_equal(b, b2)
    assert not np.array_equal(b, holdout_rows(20, 0.3, 1, 5)[1])  # another seed, another split
    assert not np.array_equal(b, holdout_rows(20, 0.3, 0, 6)[1])  # and per object
    assert len(holdout_rows(5, 0.01, 0, 1)[1]) == 1  # at least one held out
    a0, b0 = holdout_rows(7, 0.0, 0, 1)
    assert np.array_equal(a0, np.arange(7)) and len(b0) == 0
    with pytest.raises(ConfigError, match="object 3 has 1 validation"):
        holdout_rows(1, 0.5, 0, 3)
    with pytest.raises(ConfigError, match="holdout"):
        SelectConfig(holdout=1.0)
    with pytest.raises(ConfigError, match="holdout"):
        SelectConfig(holdout=-0.1)


def test_baselines_start_the_swaps_and_win_the_holdout_unless_beaten(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank)
    M = len(bank.families)
    objs = [int(o) for o in seg.object_ids]
    dia = {o: ds.models_info[o].diameter for o in objs}
    far = [int(i) for i in bank.indices("shell_1.5")]
    near = [int(i) for i in bank.indices("fps")[:3]]
    cfg = SelectConfig(num_keypoints=3, beam=1, init_pool=4, swap_passes=0, seed=2)
    plain = select_subsets(bv, pts, dia, {}, cfg)
    # without a holdout, the result is never worse than a baseline on the searched segments
    with_base = select_subsets(bv, pts, dia, {}, cfg, baselines={"far": far, "near": near})
    for o in objs:
        d = _object_data(bv, o, pts[o], dia[o], False)
        for b in (far, near):
            assert with_base[o].value <= objective_value("offset", d, np.array([*b, M]), cfg) + 1e-12
        assert with_base[o].value <= plain[o].value + 1e-12 and with_base[o].kept == "search"
    # with a holdout: the kept subset is the contender with the best held-out value, a baseline on a tie
    hcfg = SelectConfig(num_keypoints=3, beam=1, init_pool=4, swap_passes=1, holdout=0.4, seed=2)
    sel = select_subsets(bv, pts, dia, {}, hcfg, baselines={"far": far, "near": near})
    for o in objs:
        hv = sel[o].holdout_values
        assert set(hv) == {"search", "far", "near"}
        assert sel[o].holdout_value == min(hv.values())
        assert sel[o].kept == min(["far", "near", "search"], key=lambda k: (hv[k], ["far", "near", "search"].index(k)))
        if sel[o].kept != "search":
            assert sel[o].indices.tolist() == sorted({"far": far, "near": near}[sel[o].kept])
        else:
            assert sel[o].search_indices.tolist() == sel[o].indices.tolist()
        # the search's own subset is recorded whichever is kept; its held-out value is the "search" contender's
        d_all = _object_data(bv, o, pts[o], dia[o], False)
        _, held = holdout_rows(len(d_all.R), 0.4, 2, o)
        own_ref = objective_value("offset", _rows(d_all, held), np.array([*sel[o].search_indices, M]), hcfg)
        assert hv["search"] == pytest.approx(own_ref, abs=1e-12)
        # the held-out value is the objective on exactly the held-out rows
        d_all = _object_data(bv, o, pts[o], dia[o], False)
        _, held = holdout_rows(len(d_all.R), 0.4, 2, o)
        ref = objective_value("offset", _rows(d_all, held), np.array([*sel[o].indices, M]), hcfg)
        assert sel[o].holdout_value == pytest.approx(ref, abs=1e-12)
    # a baseline equal to the search's own result is kept on the tie
    own = {o: sel[o].indices.tolist() for o in objs if sel[o].kept == "search"}
    assert own  # this data has objects where the search's subset wins, and ones where a baseline does
    for o, idx in own.items():
        again = select_subsets(bv, pts, dia, {}, hcfg, obj_ids=[o], baselines={"same": idx})
        assert again[o].kept == "same" and again[o].indices.tolist() == idx
    rec = selection_params(bank.families, sel, hcfg)
    assert rec["holdout"] == 0.4 and set(rec["kept"]) == {str(o) for o in objs}
    assert rec["holdout_values"][str(objs[0])] == dict(sel[objs[0]].holdout_values)
    assert rec["search_indices"] == {str(o): sel[o].search_indices.tolist() for o in objs}
    assert any(rec["search_indices"][str(o)] != rec["indices"][str(o)] for o in objs)
    assert "holdout_values" not in selection_params(bank.families, plain, cfg)


def test_baselines_are_checked(lmo_bank):
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank)
    M = len(bank.families)
    dia = {o: 1.0 for o in seg.object_ids}
    cfg = SelectConfig(num_keypoints=3, beam=1, init_pool=4)
    for bad in ([0, 1], [0, 1, 1], [0, 1, M]):  # wrong count, repeated, a fixed column (the centre)
        with pytest.raises(ConfigError, match="baseline 'b' must be 3 distinct"):
            select_subsets(bv, pts, dia, {}, cfg, baselines={"b": bad})


def test_vector_fit_is_the_schemes_pnp_batched(lmo_bank):
    """The search's batched PnP (keygnet.pose.pnp_batch) against the scheme's per-segment fit (OpenCV's EPnP + LM):
    the same failures, and the same ADD(S) wherever the pose is near (a badly posed problem may end in another local
    minimum of the reprojection error from the same start)."""
    ds, seg, bank, pts = lmo_bank
    bv = _voted(lmo_bank, "vector")
    sch = get_scheme("vector")
    rng = np.random.default_rng(0)
    e_b, e_r = [], []
    for o in seg.object_ids:
        d = _object_data(bv, int(o), pts[o], ds.models_info[o].diameter, False)
        for _ in range(4):
            cols = np.sort(rng.choice(bv.voted.shape[1], size=5, replace=False))
            R, t, ok = _fit("vector", d, cols)
            fits = [sch.fit_pose(d.voted[s, cols], d.model_kp[cols], d.K[s]) for s in range(len(d.R))]
            np.testing.assert_array_equal(ok, [f.ok for f in fits])
            e_b.append(add_s_errors(d, R, t, ok))
            e_r.append(add_s_errors(d, np.stack([f.R for f in fits]), np.stack([f.t for f in fits]), ok))
    e_b, e_r = np.concatenate(e_b), np.concatenate(e_r)
    fin = np.isfinite(e_r)
    np.testing.assert_array_equal(fin, np.isfinite(e_b))
    near = fin & (np.minimum(e_b, e_r) < 0.5)
    assert near.sum() >= 5
    np.testing.assert_allclose(e_b[near], e_r[near], rtol=1e-3, atol=1e-4)
    assert np.isclose(e_b[fin], e_r[fin], rtol=1e-3, atol=1e-4).mean() >= 0.9
