"""Voting: each scheme recovers exact keypoints from exact votes, survives outliers, and the radial mirror ambiguity
of a near-planar patch is resolved."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from keygnet.geometry import project, random_rotations
from keygnet.pose.vote_accumulation import (OffsetConfig, RadialConfig, VectorConfig, least_squares_intersection,
                                            meanshift_modes, radial_candidates, select_consistent, trilaterate,
                                            vote_offset, vote_radial, vote_vector)

K_CAM = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])


def curved_patch(n=400, seed=0, radius=60.0, extent=50.0, centre=(0.0, 0.0, 700.0)):
    """Points (n, 3) of a sphere cap (a visibly curved patch) facing the camera."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-extent, extent, size=(n, 2))
    z = -np.sqrt(np.maximum(radius ** 2 * 4 - (xy ** 2).sum(1), 0)) + 2 * radius
    return np.column_stack([xy, z]) + np.asarray(centre)


def near_planar_patch(n=500, seed=0, extent=50.0, sphere_radius=1500.0, z0=700.0):
    """Points (n, 3) of a very flat cap (sagitta < 1 mm over +-50 mm) at depth z0, normal along z."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-extent, extent, size=(n, 2))
    z = z0 + (xy ** 2).sum(1) / (2 * sphere_radius)
    return np.column_stack([xy, z])


def keypoints_around(points, seed=1, k=4, spread=80.0):
    rng = np.random.default_rng(seed)
    return points.mean(0) + rng.uniform(-spread, spread, size=(k, 3))


def radii_of(points, kps):
    return np.linalg.norm(kps[:, None, :] - points[None], axis=-1)  # (K, N)


def to_model_frame(kps_cam, seed=2):
    """Model-frame keypoints and the pose that maps them to kps_cam."""
    rng = np.random.default_rng(seed)
    R = random_rotations(1, rng)[0]
    t = rng.normal(size=3) * 20
    return (kps_cam - t) @ R, R, t  # R^T (k - t)


# --------------------------------------------------------------------------- radial


def test_trilaterate_matches_scipy_least_squares():
    pts = curved_patch(200, seed=3)
    k = pts.mean(0) + np.array([20.0, -30.0, 60.0])
    r = np.linalg.norm(k - pts, axis=1) + np.random.default_rng(4).normal(size=len(pts)) * 1.0
    x, inl = trilaterate(pts, r, k + 5.0, min_inlier_mm=100.0)  # everything an inlier: plain least squares
    ref = least_squares(lambda q: np.linalg.norm(q - pts, axis=1) - r, k + 5.0).x
    assert inl.all()
    np.testing.assert_allclose(x, ref, atol=1e-4)


def test_radial_recovers_exact_keypoints_from_exact_radii():
    pts = curved_patch(seed=5)
    kps = keypoints_around(pts, k=3)
    model, _, _ = to_model_frame(kps)
    vk = vote_radial(pts, radii_of(pts, kps), model)
    np.testing.assert_allclose(vk.keypoints, kps, atol=1e-4)
    assert np.all(vk.support > 0.99)


def test_radial_full_resolution_grid_agrees_with_coarse_to_fine():
    pts = curved_patch(200, seed=6)
    kps = keypoints_around(pts, k=1, spread=40.0)
    r = radii_of(pts, kps)[0]
    a, _ = radial_candidates(pts, r, RadialConfig(coarse_factor=1, refine=False, resolution_mm=5.0))
    b, _ = radial_candidates(pts, r, RadialConfig(coarse_factor=4, refine=False, resolution_mm=5.0))
    assert np.linalg.norm(a[0] - kps[0]) <= 5.0 and np.linalg.norm(b[0] - kps[0]) <= 5.0


def test_radial_robust_to_outlying_radii():
    pts = curved_patch(seed=7)
    kps = keypoints_around(pts, k=3, seed=8)
    r = radii_of(pts, kps)
    rng = np.random.default_rng(9)
    out = rng.random(r.shape) < 0.3
    r = np.where(out, rng.uniform(0, 2 * r.max(), size=r.shape), r)
    model, _, _ = to_model_frame(kps)
    vk = vote_radial(pts, r, model)
    assert np.abs(vk.keypoints - kps).max() < 0.1


def test_radial_mirror_ambiguity_resolved_by_keypoint_distances():
    pts = near_planar_patch(seed=10)
    kps = pts.mean(0) + np.array([[30.0, 20.0, 70.0], [-40.0, 10.0, -60.0], [10.0, -45.0, 90.0], [35.0, 30.0, -80.0]])
    model, _, _ = to_model_frame(kps, seed=11)
    r = radii_of(pts, kps)
    mirror = kps.copy()
    mirror[:, 2] = 2 * pts[:, 2].mean() - kps[:, 2]  # reflection about the patch
    alone = vote_radial(pts, r)  # each keypoint on its own: some land on their mirror image
    assert np.any(np.linalg.norm(alone.keypoints - mirror, axis=1) < 1.0)
    vk = vote_radial(pts, r, model)
    # the ambiguity is real: most keypoints keep a candidate near their mirror image, with high support
    near_mirror = [np.min(np.linalg.norm(c - m, axis=1)) < 10.0 for c, m in zip(vk.info["candidates"], mirror)]
    assert sum(near_mirror) >= 3
    np.testing.assert_allclose(vk.keypoints, kps, atol=0.5)


def test_radial_mirror_of_three_keypoints_resolved_by_the_surface():
    # 3 keypoints: their all-mirrored set is congruent to the model's, so distances cannot decide; the segment can
    pts = near_planar_patch(seed=30)
    kps = pts.mean(0) + np.random.default_rng(0).uniform(-60, 60, (3, 3)) + np.array([0.0, 0.0, 80.0])
    model_kp, R, t = to_model_frame(kps, seed=13)
    without = vote_radial(pts, radii_of(pts, kps), model_kp)
    assert np.linalg.norm(without.keypoints - kps, axis=1).max() > 10.0  # distances alone pick the mirror here
    dense = near_planar_patch(4000, seed=14, extent=60.0)
    dense = np.vstack([dense, dense[:1000] + np.array([0.0, 0.0, 1.0]) * np.linspace(5, 60, 1000)[:, None]
                       + np.array([60.0, 0, 0])])  # a wall on one side: the model is not mirror-symmetric
    model_pts = (dense - t) @ R
    vk = vote_radial(pts, radii_of(pts, kps), model_kp, model_points=model_pts)
    np.testing.assert_allclose(vk.keypoints, kps, atol=0.5)


# --------------------------------------------------------------------------- offset


def slow_meanshift(a, bw, seeds, iters=300):
    out = []
    for c in seeds:
        c = c.copy()
        for _ in range(iters):
            w = np.exp(-np.sum((a - c) ** 2, 1) / (2 * bw * bw))
            new = (w[:, None] * a).sum(0) / w.sum()
            if np.linalg.norm(new - c) < 1e-3 * bw:
                c = new
                break
            c = new
        out.append(c)
    return np.array(out)


def test_meanshift_matches_a_slow_loop():
    rng = np.random.default_rng(15)
    a = np.vstack([rng.normal(size=(60, 3)) * 5 + 100, rng.normal(size=(25, 3)) * 5 - 50])
    mode, inl = meanshift_modes(a[None], 20.0, max_seeds=len(a), rng=np.random.default_rng(0))
    modes = slow_meanshift(a, 20.0, a)
    counts = [(np.linalg.norm(a - m, axis=1) < 20.0).sum() for m in modes]
    np.testing.assert_allclose(mode[0], modes[int(np.argmax(counts))], atol=0.05)
    assert inl[0, :60].all() and not inl[0, 60:].any()


def test_offset_exact_and_robust():
    pts = curved_patch(seed=16)
    kps = keypoints_around(pts, k=9, seed=17)
    off = kps[:, None, :] - pts[None]
    vk = vote_offset(pts, off)
    np.testing.assert_allclose(vk.keypoints, kps, atol=1e-6)
    rng = np.random.default_rng(18)
    bad = rng.random(off.shape[:2]) < 0.3
    noisy = np.where(bad[..., None], rng.uniform(-300, 300, size=off.shape), off + rng.normal(size=off.shape))
    vk = vote_offset(pts, noisy, OffsetConfig(bandwidth_mm=40.0))
    assert np.abs(vk.keypoints - kps).max() < 1.0


# --------------------------------------------------------------------------- vector


def vector_field(pts, kps):
    px, kpx = project(pts, K_CAM), project(kps, K_CAM)
    d = kpx[:, None, :] - px[None]
    return px, kpx, d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_least_squares_intersection_matches_lstsq():
    rng = np.random.default_rng(19)
    x = rng.uniform(0, 100, size=(30, 2))
    h = np.array([40.0, 70.0])
    v = h - x + rng.normal(size=(30, 2))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    n = np.stack([v[:, 1], -v[:, 0]], 1)
    ref = np.linalg.lstsq(n, (n * x).sum(1), rcond=None)[0]
    np.testing.assert_allclose(least_squares_intersection(x, v[None], np.ones((1, 30)))[0], ref, atol=1e-6)


def test_vector_exact_and_robust_to_outliers():
    pts = curved_patch(seed=20)
    kps = keypoints_around(pts, k=9, seed=21)
    px, kpx, v = vector_field(pts, kps)
    vk = vote_vector(px, v)
    np.testing.assert_allclose(vk.keypoints, kpx, atol=1e-6)
    rng = np.random.default_rng(22)
    bad = rng.random(v.shape[:2]) < 0.4
    ang = rng.uniform(0, 2 * np.pi, size=v.shape[:2])
    vn = np.where(bad[..., None], np.stack([np.cos(ang), np.sin(ang)], -1), v)
    vk = vote_vector(px, vn, VectorConfig(seed=3))
    # most outliers fail cos > 0.99; the few that pass (~4.5%) pull the least squares a little
    assert np.linalg.norm(vk.keypoints - kpx, axis=1).max() < 0.5
    np.testing.assert_allclose(vk.support, 1 - bad.mean(1) + 0.045 * bad.mean(1), atol=0.03)


def test_voting_is_seeded():
    pts = curved_patch(seed=23)
    kps = keypoints_around(pts, k=3, seed=24)
    px, _, v = vector_field(pts, kps)
    rng = np.random.default_rng(25)
    v = v + rng.normal(size=v.shape) * 0.05
    a = vote_vector(px, v, VectorConfig(seed=7)).keypoints
    b = vote_vector(px, v, VectorConfig(seed=7)).keypoints
    np.testing.assert_array_equal(a, b)
    r = radii_of(pts, kps) + rng.normal(size=(3, len(pts)))
    np.testing.assert_array_equal(vote_radial(pts, r).keypoints, vote_radial(pts, r).keypoints)


@pytest.mark.parametrize("scheme", ["radial", "offset", "vector"])
def test_too_few_voters_give_nan_not_errors(scheme):
    pts = curved_patch(3, seed=26)
    kps = keypoints_around(pts, k=3)
    if scheme == "radial":
        vk = vote_radial(pts, radii_of(pts, kps))
        assert np.isnan(vk.keypoints).all()
    elif scheme == "offset":
        vk = vote_offset(pts[:0], np.zeros((3, 0, 3)))
        assert np.isnan(vk.keypoints).all()
    else:
        vk = vote_vector(project(pts[:1], K_CAM), np.ones((3, 1, 2)))
        assert np.isnan(vk.keypoints).all()


def test_accumulation_results_name_their_fields():
    pts = curved_patch(200, seed=3)
    k = pts.mean(0) + np.array([20.0, -30.0, 60.0])
    r = np.linalg.norm(k - pts, axis=1)
    tri = trilaterate(pts, r, k + 5.0)
    assert tri.position == pytest.approx(k, abs=1e-3) and tri.inliers.shape == (200,) and tri.inliers.all()
    cands = radial_candidates(pts, r, RadialConfig(resolution_mm=5.0))
    assert cands.positions.shape == (len(cands.support), 3) and (cands.support <= 1).all()
    assert np.linalg.norm(cands.positions - k, axis=1).min() < 1.0
    model = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0]])
    decoy = [np.array([[500.0, 500, 500]]), np.array([[-400.0, 0, 0]]), np.array([[0.0, -300, 0]])]
    picked = select_consistent([np.vstack([d, m[None]]) for d, m in zip(decoy, model)], [np.ones(2)] * 3, model)
    assert picked.chosen.tolist() == [1, 1, 1] and picked.keypoints == pytest.approx(model)
    a = np.random.default_rng(15).normal(size=(40, 3)) * 5 + 100
    ms = meanshift_modes(a[None], 20.0, rng=np.random.default_rng(0))
    assert ms.modes.shape == (1, 3) and ms.inliers.shape == (1, 40) and ms.modes[0] == pytest.approx(a.mean(0), abs=2.0)


def test_select_consistent_scales_to_a_keypoint_bank():
    """65 keypoints with 3 candidates each (3^65 combinations, 2^65 of the two best): the pick is the rigid set
    (posed model keypoints), found by coordinate descent even where the decoy has the higher support, in a
    fraction of a second and without building the combinations."""
    import time

    from keygnet.geometry import random_rotations

    rng = np.random.default_rng(4)
    model = rng.normal(size=(65, 3)) * 80.0
    R = random_rotations(1, rng)[0]
    posed = model @ R.T + np.array([10.0, -20.0, 600.0])
    cands, sups, truth = [], [], []
    for j in range(65):
        decoys = posed[j] + rng.normal(size=(2, 3)) * 150.0
        order = rng.permutation(3)
        c = np.vstack([posed[j][None], decoys])[order]
        s = np.array([1.0, 0.9, 0.8])[order] if j % 5 else np.array([0.5, 1.0, 0.9])[order]  # every 5th: decoy first
        cands.append(c)
        sups.append(s)
        truth.append(int(np.flatnonzero(order == 0)[0]))
    t0 = time.perf_counter()
    picked = select_consistent(cands, sups, model)
    assert time.perf_counter() - t0 < 5.0
    assert picked.chosen.tolist() == truth
    assert picked.keypoints == pytest.approx(posed)
