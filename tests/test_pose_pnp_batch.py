"""keygnet.pose.pnp_batch: the batched PnP against OpenCV's per-problem EPnP + LM (keygnet.pose.fitting.solve_pnp),
exact recovery of noise-free poses, its masks and failures, and the selection's vector fit against the scheme's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from keygnet.geometry import project, random_rotations, rotation_angle_deg
from keygnet.pose.fitting import solve_pnp
from keygnet.pose.pnp_batch import refine_pnp_lm, so3_exp, solve_pnp_batch

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _problems(S=60, N=9, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(S, N, 3)) * 50.0
    R = random_rotations(S, rng)
    t = np.c_[rng.normal(size=(S, 2)) * 60.0, rng.uniform(500.0, 1200.0, S)]
    cam = np.einsum("sij,snj->sni", R, X) + t[:, None]
    u = project(cam.reshape(-1, 3), K).reshape(S, N, 2) + rng.normal(size=(S, N, 2)) * noise
    return X, u, R, t


def _cost(X, u, R, t):
    cam = np.einsum("sij,snj->sni", R, X) + t[:, None]
    return ((project(cam.reshape(-1, 3), K).reshape(u.shape) - u) ** 2).sum((1, 2))


def test_so3_exp_matches_scipy_and_the_series_near_zero():
    rng = np.random.default_rng(0)
    w = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(5, 3)) * 1e-10, np.zeros((1, 3))])
    np.testing.assert_allclose(so3_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_noise_free_poses_are_recovered_exactly():
    X, u, R, t = _problems()
    f = solve_pnp_batch(X, u, K)
    assert f.ok.all()
    np.testing.assert_allclose(f.R, R, atol=1e-9)
    np.testing.assert_allclose(f.t, t, atol=1e-6)


@pytest.mark.parametrize("noise", [0.5, 3.0])
def test_noisy_poses_reach_opencvs_minimum(noise):
    X, u, _, _ = _problems(noise=noise, seed=1)
    f = solve_pnp_batch(X, u, K)
    ref = [solve_pnp(X[s], u[s], K) for s in range(len(X))]
    Rr, tr = np.stack([r.R for r in ref]), np.stack([r.t for r in ref])
    assert f.ok.all() and all(r.ok for r in ref)
    cb, cr = _cost(X, u, f.R, f.t), _cost(X, u, Rr, tr)
    # the same start (OpenCV's EPnP); the refinement ends at the same or a lower cost, at the same pose
    assert np.all(cb <= cr * (1 + 1e-9))
    assert np.all((cr - cb) / cr < 1e-5)
    assert rotation_angle_deg(f.R, Rr).max() < 0.05
    assert np.abs(f.t - tr).max() < 0.5


@pytest.mark.parametrize("impl", ["numba", "numpy"])
def test_refinement_converges_from_a_perturbed_start(impl):
    if impl == "numba":
        pytest.importorskip("numba")
    X, u, R, t = _problems(S=20, seed=2)
    # per-problem intrinsics, one with skew: pixels made with each problem's own K
    Ks = np.repeat(K[None], 20, 0)
    Ks[3, 0, 1] = 2.5
    Ks[7, :2, :] *= 1.3
    cam = np.einsum("sij,snj->sni", R, X) + t[:, None]
    u = np.stack([project(cam[s], Ks[s]) for s in range(20)])
    rng = np.random.default_rng(3)
    R0 = so3_exp(rng.normal(size=(20, 3)) * 0.05) @ R
    t0 = t + rng.normal(size=(20, 3)) * 10.0
    Rf, tf = refine_pnp_lm(X, u, Ks, R0, t0, iterations=50, impl=impl)
    np.testing.assert_allclose(Rf, R, atol=1e-9)
    np.testing.assert_allclose(tf, t, atol=1e-6)


def test_masks_nans_and_too_few_points():
    X, u, R, t = _problems(S=4, seed=4)
    u = u.copy()
    u[0, 2] += 300.0  # a gross outlier in problem 0, masked out below
    valid = np.ones(u.shape[:2], bool)
    valid[0, 2] = False
    u[1, :6] = np.nan  # problem 1: 3 finite points left
    u[2, 0] = np.nan  # problem 2: one NaN, 8 points used
    f = solve_pnp_batch(X, u, K, valid=valid)
    assert f.ok.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(f.R[1], np.eye(3))
    np.testing.assert_array_equal(f.t[1], np.zeros(3))
    np.testing.assert_allclose(f.R[[0, 2, 3]], R[[0, 2, 3]], atol=1e-9)
    # shared object points (N, 3) broadcast to every problem
    g = solve_pnp_batch(X[3], u[3:4].repeat(3, 0), K)
    assert g.ok.all()
    np.testing.assert_allclose(g.R, R[3:4].repeat(3, 0), atol=1e-9)


def test_checks():
    X, u, R, t = _problems(S=2)
    with pytest.raises(ValueError, match="image_points"):
        solve_pnp_batch(X, u[0], K)
    Kbad = K.copy()
    Kbad[1, 0] = 1.0
    with pytest.raises(ValueError, match="upper triangular"):
        refine_pnp_lm(X, u, Kbad, R, t)
    assert solve_pnp_batch(X[:0], u[:0], K).ok.shape == (0,)


@pytest.mark.parametrize("noise", [1.0, 10.0])
def test_compiled_refinement_equals_the_numpy_reference(noise):
    pytest.importorskip("numba")
    X, u, R, t = _problems(S=40, noise=noise, seed=5)
    rng = np.random.default_rng(6)
    R0 = so3_exp(rng.normal(size=(40, 3)) * 0.1) @ R
    t0 = t + rng.normal(size=(40, 3)) * 20.0
    valid = rng.random(u.shape[:2]) > 0.1
    Ra, ta = refine_pnp_lm(X, u, K, R0, t0, valid, impl="numba")
    Rb, tb = refine_pnp_lm(X, u, K, R0, t0, valid, impl="numpy")
    np.testing.assert_allclose(Ra, Rb, atol=1e-8)
    np.testing.assert_allclose(ta, tb, atol=1e-5)
    ca, cb = _cost_masked(X, u, Ra, ta, valid), _cost_masked(X, u, Rb, tb, valid)
    np.testing.assert_allclose(ca, cb, rtol=1e-9)
    assert np.all(ca < _cost_masked(X, u, R0, t0, valid))
    with pytest.raises(ValueError, match="impl"):
        refine_pnp_lm(X, u, K, R0, t0, impl="cuda")


def _cost_masked(X, u, R, t, valid):
    cam = np.einsum("sij,snj->sni", R, X) + t[:, None]
    r = project(cam.reshape(-1, 3), K).reshape(u.shape) - u
    return ((r ** 2).sum(-1) * valid).sum(1)
