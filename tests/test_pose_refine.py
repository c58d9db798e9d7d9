"""Pose refinement (keygnet.pose.refine): the radial joint least squares recovers exact poses, beats trilateration +
Kabsch under noise and outliers, and agrees with scipy's solver; point-to-plane ICP recovers a pose on a box, a thin
plate and an LM-O model, lowers its cost monotonically and ends at a fixed point; the pipeline and the CLI wire
them in, and leave the poses untouched when refinement is off."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from keygnet.errors import ConfigError
from keygnet.geometry import random_rotations
from keygnet.pose.refine import (RefineConfig, icp_point_to_plane, refine_radial_pose, robust_loss, so3_exp,
                                 so3_left_jacobian)


def _rot_err_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def _add(R, t, Rg, tg, pts):
    return float(np.mean(np.linalg.norm(pts @ (R - Rg).T + (t - tg), axis=1)))


def _perturbed(R, t, deg, mm, seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    d = rng.normal(size=3)
    return so3_exp(np.radians(deg) * axis / np.linalg.norm(axis)) @ R, t + mm * d / np.linalg.norm(d)


def _visible_surface(mesh, R, t, n, seed):
    """Camera-facing surface samples (M, 3) camera mm of a convex mesh posed by R, t (all of them are visible)."""
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    cam = pts @ R.T + t
    facing = np.einsum("ni,ni->n", mesh.face_normals[face] @ R.T, cam) < 0
    return cam[facing]


def _scene(seed, extents=(60.0, 40.0, 30.0), n=2000):
    rng = np.random.default_rng(seed)
    R = random_rotations(1, rng)[0]
    t = np.array([rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(600, 900)])
    box = trimesh.creation.box(extents=extents)
    return box, R, t, _visible_surface(box, R, t, n, seed + 100)


# ----------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize("field,value", [("radial_lsq", 1), ("icp", "yes"), ("lsq_loss", "l2"),
                                         ("lsq_f_scale_mm", 0.0), ("lsq_max_nfev", 0), ("lsq_max_nfev", 2.5),
                                         ("lsq_tol", 0.0), ("icp_iterations", 0), ("icp_max_dist_mm", -1.0),
                                         ("icp_min_dist_mm", 50.0), ("icp_dist_decay", 1.5), ("icp_trim", 0.0),
                                         ("icp_huber_mm", float("nan")), ("icp_tol_mm", 0.0), ("icp_min_points", 3)])
def test_refine_config_names_the_bad_field(field, value):
    with pytest.raises(ConfigError, match=f"RefineConfig.{field} = "):
        RefineConfig(**{field: value})


def test_refine_config_defaults_and_pipeline_slot():
    from keygnet.pose.pipeline import PipelineConfig

    c = RefineConfig()
    assert not c.radial_lsq and not c.icp
    assert PipelineConfig().refine == c
    with pytest.raises(ConfigError, match="PipelineConfig.refine"):
        PipelineConfig(refine={"icp": True})  # type: ignore[arg-type]


def test_so3_left_jacobian_linearises_exp():
    rng = np.random.default_rng(0)
    for w in (rng.normal(size=3) * 0.8, np.array([1e-9, 0, 0])):
        d = rng.normal(size=3) * 1e-6
        np.testing.assert_allclose(so3_exp(w + d), so3_exp(so3_left_jacobian(w) @ d) @ so3_exp(w), atol=1e-11)
    np.testing.assert_allclose(so3_exp(np.array([0, 0, np.pi / 2])) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


# ----------------------------------------------------------------------------------------- radial LSQ


def _radial_case(seed, noise_mm=0.0, outliers=0.0):
    box, R, t, pts = _scene(seed)
    pts = pts[:800]
    lo, hi = box.bounds
    kp = 2.0 * np.array([[lo[0], lo[1], lo[2]], [lo[0], hi[1], hi[2]], [hi[0], lo[1], hi[2]]])  # RCVPose-like
    radii = np.linalg.norm(kp @ R.T + t - pts[:, None], axis=-1).T  # (K, N)
    rng = np.random.default_rng(seed + 7)
    if noise_mm:
        radii = radii + rng.normal(0, noise_mm, radii.shape)
    if outliers:
        out = rng.random(radii.shape) < outliers
        radii = np.where(out, rng.random(radii.shape) * 2 * radii.max(1, keepdims=True), radii)
    return box, R, t, pts, kp, radii


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_radial_lsq_recovers_the_exact_pose(seed):
    box, R, t, pts, kp, radii = _radial_case(seed)
    R0, t0 = _perturbed(R, t, 10.0, 30.0, seed)
    out = refine_radial_pose(pts, radii, kp, R0, t0)
    assert out.ok and out.iterations > 1
    np.testing.assert_allclose(out.R, R, atol=1e-6)
    np.testing.assert_allclose(out.t, t, atol=1e-6)
    assert out.cost < 1e-12
    assert out.R.shape == (3, 3) and abs(np.linalg.det(out.R) - 1) < 1e-12


def _robust_cost(R, t, pts, radii, kp, f=5.0):
    """An independent soft-L1 cost: 0.5 sum f^2 * 2 (sqrt(1 + (e / f)^2) - 1)."""
    e = np.linalg.norm(kp @ R.T + t - pts[:, None], axis=-1).T - radii
    return float(np.sum(f * f * (np.sqrt(1 + (e / f) ** 2) - 1)))


def test_radial_lsq_is_a_local_minimum_and_agrees_with_scipy():
    from scipy.optimize import least_squares

    box, R, t, pts, kp, radii = _radial_case(3, noise_mm=3.0, outliers=0.2)
    R0, t0 = _perturbed(R, t, 5.0, 10.0, 3)
    out = refine_radial_pose(pts, radii, kp, R0, t0, RefineConfig(lsq_loss="soft_l1", lsq_f_scale_mm=5.0))
    assert out.ok
    best = _robust_cost(out.R, out.t, pts, radii, kp)
    assert out.cost == pytest.approx(best, rel=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(30):  # no small perturbation lowers the cost
        Rp, tp = _perturbed(out.R, out.t, rng.uniform(0.001, 0.1), rng.uniform(0.001, 0.5), int(rng.integers(1 << 30)))
        assert _robust_cost(Rp, tp, pts, radii, kp) > best
    # scipy's trust-region solver, finite-difference Jacobian, on the same cost from the same start

    def fun(x):
        Rx = so3_exp(x[:3]) @ R0
        return np.linalg.norm(kp @ Rx.T + (t0 + x[3:]) - pts[:, None], axis=-1).T.ravel() - radii.ravel()

    ref = least_squares(fun, np.zeros(6), loss="soft_l1", f_scale=5.0, x_scale=[1e-2] * 3 + [1.0] * 3,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    np.testing.assert_allclose(so3_exp(ref.x[:3]) @ R0, out.R, atol=1e-5)  # the optimum is flat: 1e-3 mm apart
    np.testing.assert_allclose(t0 + ref.x[3:], out.t, atol=1e-3)
    assert ref.cost == pytest.approx(out.cost, rel=1e-8)


def test_radial_lsq_beats_trilateration_and_kabsch_with_outliers():
    from keygnet.pose.schemes import get_scheme
    from keygnet.pose.vote_accumulation import vote_radial

    e_tri, e_lsq = [], []
    for seed in (4, 5, 6):
        box, R, t, pts, kp, radii = _radial_case(seed, noise_mm=3.0, outliers=0.2)
        model = np.asarray(box.vertices, float)
        vk = vote_radial(pts, radii, kp, model_points=trimesh.sample.sample_surface(box, 2000, seed=1)[0])
        fit = get_scheme("radial").fit_pose(vk.keypoints, kp, np.eye(3))
        out = refine_radial_pose(pts, radii, kp, fit.R, fit.t)  # defaults: cauchy, 5 mm
        assert fit.ok and out.ok
        e_tri.append(_add(fit.R, fit.t, R, t, model))
        e_lsq.append(_add(out.R, out.t, R, t, model))
    assert np.mean(e_lsq) < 0.75 * np.mean(e_tri) and max(e_lsq) < 1.0, (e_tri, e_lsq)


def test_radial_lsq_refuses_too_few_votes_and_skips_non_finite_radii():
    box, R, t, pts, kp, radii = _radial_case(0)
    out = refine_radial_pose(pts[:1], radii[:, :1], kp, R, t)
    assert not out.ok and np.array_equal(out.R, R) and np.array_equal(out.t, t)
    bad = radii.copy()
    bad[:, ::3] = np.nan
    R0, t0 = _perturbed(R, t, 5.0, 10.0, 0)
    out = refine_radial_pose(pts, bad, kp, R0, t0)
    assert out.ok and np.abs(out.t - t).max() < 1e-6
    with pytest.raises(ValueError, match="radii must be"):
        refine_radial_pose(pts, radii.T, kp, R, t)


def test_robust_loss_matches_scipy():
    from scipy.optimize._lsq.least_squares import IMPLEMENTED_LOSSES  # scipy's own definitions

    z = np.linspace(0, 9, 19)
    for name in ("soft_l1", "huber", "cauchy", "linear"):
        rho, drho = robust_loss(z, name)
        ref = np.empty((3, len(z)))
        if IMPLEMENTED_LOSSES[name] is None:
            ref[0], ref[1] = z, 1.0
        else:
            IMPLEMENTED_LOSSES[name](z, ref, cost_only=False)
        np.testing.assert_allclose(rho, ref[0], rtol=1e-12)
        np.testing.assert_allclose(drho, ref[1], rtol=1e-12)


# ------------------------------------------------------------------------------------------------- ICP


def _icp_model(mesh, n=3000, seed=2):
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals)[face]


@pytest.mark.parametrize("extents", [(60.0, 40.0, 30.0), (30.0, 30.0, 90.0)], ids=["box", "tall-box"])
@pytest.mark.parametrize("seed", [0, 1])
def test_icp_recovers_the_pose_monotonically_to_a_fixed_point(extents, seed):
    box, R, t, seg = _scene(seed, extents, n=3000)
    mp, mn = _icp_model(box)
    R0, t0 = _perturbed(R, t, 5.0, 15.0, seed)
    verts = np.asarray(box.vertices)
    assert _add(R0, t0, R, t, verts) > 10.0
    out = icp_point_to_plane(seg, mp, mn, R0, t0)
    assert out.ok and out.iterations >= 2
    assert _add(out.R, out.t, R, t, verts) < 1.0
    assert _rot_err_deg(out.R, R) < 0.2
    assert len(out.costs) == out.iterations + 1 and out.cost == out.costs[-1]
    assert np.all(np.diff(out.costs) <= 1e-12), out.costs  # the cost never rises
    again = icp_point_to_plane(seg, mp, mn, out.R, out.t)  # a fixed point: ICP from its result stays there
    np.testing.assert_allclose(again.R, out.R, atol=1e-6)
    np.testing.assert_allclose(again.t, out.t, atol=1e-4)


def test_icp_matches_only_the_camera_facing_side():
    box, R, t, seg = _scene(6, n=3000)
    mp, mn = _icp_model(box)
    facing = np.einsum("ni,ni->n", mn @ R.T, mp @ R.T + t) < 0
    out = icp_point_to_plane(seg, mp[facing], mn[facing], *_perturbed(R, t, 1.0, 1.5, 6))
    assert out.ok and _add(out.R, out.t, R, t, np.asarray(box.vertices)) < 0.3
    # the model's far side alone (its normals point away from the camera) has nothing to match
    fail = icp_point_to_plane(seg, mp[~facing], mn[~facing], R, t)
    assert not fail.ok and np.array_equal(fail.t, t) and fail.iterations == 0


def test_icp_on_an_lmo_model(lmo_root):
    from keygnet.bop.dataset import BopDataset
    from keygnet.pose.pipeline import icp_model_points

    ds = BopDataset(lmo_root)
    oid = 5
    model = icp_model_points(ds, [oid], n=3000, seed=0)[oid]
    seg_model = icp_model_points(ds, [oid], n=6000, seed=1)[oid]  # other samples as the "depth" points
    rng = np.random.default_rng(0)
    R = random_rotations(1, rng)[0]
    t = np.array([30.0, -20.0, 800.0])
    cam = seg_model[:, :3] @ R.T + t
    seg = cam[np.einsum("ni,ni->n", seg_model[:, 3:] @ R.T, cam) < 0][:1024]
    R0, t0 = _perturbed(R, t, 5.0, 15.0, 0)
    out = icp_point_to_plane(seg, model[:, :3], model[:, 3:], R0, t0)
    verts = ds.model(oid, eval=True).vertices
    assert out.ok and _add(R0, t0, R, t, verts) > 10 and _add(out.R, out.t, R, t, verts) < 1.0


def test_icp_model_points_are_seeded_surface_samples_with_unit_normals(lmo_root):
    from keygnet.bop.dataset import BopDataset
    from keygnet.pose.pipeline import icp_model_points

    ds = BopDataset(lmo_root)
    a = icp_model_points(ds, [1, 5], n=500, seed=3)
    b = icp_model_points(ds, [1, 5], n=500, seed=3)
    c = icp_model_points(ds, [1, 5], n=500, seed=4)
    assert set(a) == {1, 5} and a[1].shape == (500, 6)
    assert np.array_equal(a[1], b[1]) and not np.array_equal(a[1], c[1]) and not np.array_equal(a[1], a[5])
    np.testing.assert_allclose(np.linalg.norm(a[5][:, 3:], axis=1), 1.0, atol=1e-9)
    m = ds.model(5, eval=True)
    tri = np.asarray(m.vertices, float)[np.asarray(m.faces)]  # (F, 3, 3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    for p, n in zip(a[5][:20, :3], a[5][:20, 3:]):  # on a face (in its plane, inside it) with that face's normal
        on_plane = np.abs(np.einsum("fi,fi->f", fn, p - tri[:, 0])) < 1e-6
        e0, e1, d = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], p - tri[:, 0]
        inside = (np.einsum("fi,fi->f", np.cross(e0, d), fn) >= -1e-9) & \
            (np.einsum("fi,fi->f", np.cross(d, e1), fn) >= -1e-9) & \
            (np.einsum("fi,fi->f", np.cross(tri[:, 2] - tri[:, 1], p - tri[:, 1]), fn) >= -1e-9)
        hit = np.flatnonzero(on_plane & inside)
        assert len(hit) and np.abs(fn[hit] @ n).max() > 1 - 1e-9
    with pytest.raises(ConfigError, match="ICP model points"):
        icp_model_points(ds, [1], n=0)


# ------------------------------------------------------------------------------------- pipeline, CLI


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from keygnet_tiny import make_dataset, make_segments

    from keygnet.bop.dataset import BopDataset

    root = make_dataset(tmp_path_factory.mktemp("refine") / "ds")
    seg = make_segments(root, per_object=3, points=128, seed=5)
    return root, BopDataset(root), seg


def _radial_keypoints(ds, obj_ids):
    out = {}
    for o in obj_ids:
        mn, mx = ds.models_info[o].min_xyz, ds.models_info[o].max_xyz
        out[o] = 2.0 * np.array([[mn[0], mn[1], mn[2]], [mn[0], mx[1], mx[2]], [mx[0], mn[1], mx[2]]])
    return out


def test_pipeline_radial_refines_on_request_and_keeps_the_voted_keypoints(tiny):
    from keygnet.pose.oracle import OracleConfig, OracleVotes
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses, tiebreak_model_points
    from keygnet.pose.schemes import get_scheme

    root, ds, seg = tiny
    kps = _radial_keypoints(ds, seg.object_ids)
    mp = tiebreak_model_points(ds, seg.object_ids)
    src = OracleVotes("radial", OracleConfig(1.0, 2.0, 0.1, seed=2))
    on = estimate_poses(seg, kps, src, PipelineConfig(scheme="radial", refine=RefineConfig(radial_lsq=True)),
                        model_points=mp)
    assert np.array_equal(estimate_poses(seg, kps, src, PipelineConfig(scheme="radial"), model_points=mp).R, off_R := \
        estimate_poses(seg, kps, src, PipelineConfig(scheme="radial", refine=RefineConfig(radial_lsq=False)),
                       model_points=mp).R)  # the default: no refinement
    del off_R
    off = estimate_poses(seg, kps, src, PipelineConfig(scheme="radial", refine=RefineConfig(radial_lsq=False)),
                         model_points=mp)
    assert on.refined["scheme"].all() and not on.refined["icp"].any() and not off.refined["scheme"].any()
    np.testing.assert_array_equal(on.kp_err_mm, off.kp_err_mm)  # the voted keypoints' errors either way
    np.testing.assert_array_equal(on.keypoints_voted, off.keypoints_voted)
    sch = get_scheme("radial")
    for s in range(len(seg)):  # off: exactly the Kabsch pose of the voted keypoints, as before refinement existed
        fit = sch.fit_pose(off.keypoints_voted[s], np.asarray(kps[int(seg.obj_ids[s])]), seg.K[s])
        assert np.array_equal(fit.R, off.R[s]) and np.array_equal(fit.t, off.t[s])
    verts = {o: ds.model(o, eval=True).vertices for o in seg.object_ids}
    err = lambda r: np.mean([_add(r.R[s], r.t[s], seg.R_m2c[s], seg.t_m2c[s], verts[int(seg.obj_ids[s])])
                             for s in range(len(seg))])
    assert err(on) < err(off)


def test_pipeline_icp_for_any_scheme_needs_models(tiny):
    from keygnet.pose.oracle import OracleConfig, OracleVotes
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses, icp_model_points
    from keygnet.pose.vote_targets import model_centres, scheme_keypoints

    root, ds, seg = tiny
    rng = np.random.default_rng(0)
    kps = scheme_keypoints({o: ds.models_info[o].bbox_center + rng.uniform(-30, 30, (8, 3)) for o in seg.object_ids},
                           model_centres(ds.models_info), "offset")
    src = OracleVotes("offset", OracleConfig(2.0, 3.0, 0.1, seed=1, shared=0.5))
    cfg = PipelineConfig(scheme="offset", refine=RefineConfig(icp=True))
    with pytest.raises(ConfigError, match="needs icp_models"):
        estimate_poses(seg, kps, src, cfg)
    with pytest.raises(ConfigError, match=r"no ICP model points for objects \[2\]"):
        estimate_poses(seg, kps, src, cfg, icp_models=icp_model_points(ds, [1]))
    plain = estimate_poses(seg, kps, src, PipelineConfig(scheme="offset"))
    icp = estimate_poses(seg, kps, src, cfg, icp_models=icp_model_points(ds, seg.object_ids))
    assert not plain.refined["scheme"].any() and not plain.refined["icp"].any()
    assert icp.refined["icp"].sum() >= len(seg) - 1 and not icp.refined["scheme"].any()
    assert not np.array_equal(icp.t, plain.t)
    np.testing.assert_array_equal(icp.kp_err_mm, plain.kp_err_mm)


def test_cli_pose_estimate_refinement_flags(tiny, tmp_path):
    from keygnet.cli import main
    from keygnet.fileio import read_json
    from keygnet.keypoints.io import KeypointSet, save_keypoints
    from keygnet.metrics.results import read_results

    root, ds, seg = tiny
    seg_path = seg.save(tmp_path / "seg.npz")
    kp_path = save_keypoints(tmp_path / "kp.json", KeypointSet(_radial_keypoints(ds, seg.object_ids), "bbox",
                                                               vote_type="radial"))
    runs = {"default": [], "lsq": ["--radial-lsq"], "icp": ["--icp"]}
    for name, flags in runs.items():
        out = tmp_path / f"{name}.csv"
        assert main(["pose-estimate", "--segments", str(seg_path), "--dataset", str(root), "--keypoints",
                     str(kp_path), "--oracle", "--noise-mm", "1", "--out", str(out), "--no-progress", *flags]) == 0
        assert len(read_results(out)) == len(seg)
        runs[name] = read_json(out.with_suffix(".json"))["refined_segments"]
    assert runs["default"] == {"scheme": 0, "icp": 0}
    assert runs["lsq"] == {"scheme": len(seg), "icp": 0}
    assert runs["icp"]["scheme"] == 0 and runs["icp"]["icp"] > 0


def test_refined_is_a_namedtuple_with_costs():
    from keygnet.pose.refine import Refined

    r = Refined(np.eye(3), np.zeros(3), True, 0.0, 0)
    assert r.costs == () and r._fields == ("R", "t", "ok", "cost", "iterations", "costs")
    assert dataclasses.is_dataclass(RefineConfig) and RefineConfig.__dataclass_params__.frozen


def test_icp_refined_equals_icp_inside_the_pipeline(tiny):
    """ICP applied to finished poses (icp_refined) gives the poses estimate_poses gives with ICP on; the input stays."""
    from keygnet.pose.oracle import OracleConfig, OracleVotes
    from keygnet.pose.pipeline import PipelineConfig, estimate_poses, icp_model_points, icp_refined
    from keygnet.pose.vote_targets import model_centres, scheme_keypoints

    root, ds, seg = tiny
    rng = np.random.default_rng(0)
    kps = scheme_keypoints({o: ds.models_info[o].bbox_center + rng.uniform(-30, 30, (8, 3)) for o in seg.object_ids},
                           model_centres(ds.models_info), "offset")
    src = OracleVotes("offset", OracleConfig(2.0, 3.0, 0.1, seed=1, shared=0.5))
    models = icp_model_points(ds, seg.object_ids)
    plain = estimate_poses(seg, kps, src, PipelineConfig(scheme="offset"))
    inside = estimate_poses(seg, kps, src, PipelineConfig(scheme="offset", refine=RefineConfig(icp=True)),
                            icp_models=models)
    R0 = plain.R.copy()
    after = icp_refined(seg, plain, models)
    np.testing.assert_array_equal(after.R, inside.R)
    np.testing.assert_array_equal(after.t, inside.t)
    np.testing.assert_array_equal(after.refined["icp"], inside.refined["icp"])
    assert after.refined["icp"].any() and np.array_equal(plain.R, R0) and not plain.refined["icp"].any()
    np.testing.assert_array_equal(after.kp_err_mm, plain.kp_err_mm)
