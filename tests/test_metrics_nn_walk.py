"""Delaunay-walk nearest neighbours: exact against scipy's KD-tree, on real, duplicated and degenerate points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from keygnet.metrics import ModelPoints, adi
from keygnet.metrics import errors as E
from keygnet.metrics import nn_walk


@pytest.fixture(scope="module")
def ref(bop_reference_path):
    d = np.load(bop_reference_path)
    return {k: d[k] for k in d.files}


def _motions(rng, n, max_deg, shift_mm):
    R = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.radians(max_deg) / np.sqrt(3)).as_matrix()
    t = rng.normal(0, shift_mm, (n, 3))
    return R, t


def _kd_mean(pts, R, t):
    tree = cKDTree(pts)
    return np.array([tree.query(pts @ R[i].T + t[i], k=1)[0].mean() for i in range(len(R))])


def _walk_mean(pts, R, t):
    g = nn_walk.delaunay_graph(pts)
    assert g is not None
    return nn_walk.mean_nn_distance(g, nn_walk.coherent_order(pts), R, t)


@pytest.mark.parametrize("obj_id", [1, 10, 11])
@pytest.mark.parametrize("max_deg,shift_mm", [(15.0, 10.0), (180.0, 300.0)])
def test_walk_matches_the_kd_tree_on_real_models(ref, obj_id, max_deg, shift_mm):
    pts = ref[f"pts_obj{obj_id}"].astype(np.float64)
    R, t = _motions(np.random.default_rng(obj_id), 6, max_deg, shift_mm)  # near the model and far outside it
    np.testing.assert_allclose(_walk_mean(pts, R, t), _kd_mean(pts, R, t), rtol=1e-12)


def test_walk_is_exact_on_degenerate_and_duplicated_points():
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 10  # cospherical everywhere
    dup = np.concatenate([g, g[::3], g[::7]])  # repeated vertices, as meshes with split vertices have
    R, t = _motions(rng, 5, 40.0, 8.0)
    for pts in (g, dup):
        np.testing.assert_allclose(_walk_mean(pts, R, t), _kd_mean(pts, R, t), rtol=1e-12)
    assert len(nn_walk.delaunay_graph(dup).points) == len(g)


def test_degenerate_inputs_have_no_graph_and_adi_stays_exact():
    rng = np.random.default_rng(1)
    flat = np.column_stack([rng.uniform(-50, 50, (300, 2)), np.zeros(300)])  # all coplanar: Qhull cannot triangulate
    assert nn_walk.delaunay_graph(flat) is None
    assert nn_walk.delaunay_graph(flat[:4] + [0, 0, 1]) is None  # under 5 points
    R, t = _motions(rng, 20, 30.0, 5.0)
    I, z = np.repeat(np.eye(3)[None], 20, 0), np.zeros((20, 3))
    np.testing.assert_allclose(adi(R, t, I, z, flat), _kd_mean(flat, np.transpose(R, (0, 2, 1)),
                                                                np.einsum("pji,pj->pi", R, -t)), rtol=1e-12)


def test_adi_takes_the_walk_for_many_poses_and_agrees_with_the_kd_tree(ref, monkeypatch):
    pts = ref["pts_obj10"]
    rng = np.random.default_rng(2)
    Rg = Rotation.random(40, random_state=3).as_matrix()
    tg = rng.normal(0, 50, (40, 3)) + [0, 0, 800]
    dR, te_off = _motions(rng, 40, 20.0, 10.0)
    Re, te = dR @ Rg, tg + te_off
    few = ModelPoints(pts)
    adi(Re[:E._WALK_MIN_POSES - 1], te[:E._WALK_MIN_POSES - 1], Rg[:E._WALK_MIN_POSES - 1],
        tg[:E._WALK_MIN_POSES - 1], few)
    assert "delaunay" not in few.__dict__  # a few poses: not worth the graph, the KD-tree answers
    many = ModelPoints(pts)
    walked = adi(Re, te, Rg, tg, many)
    assert many.__dict__.get("delaunay") is not None  # built and used
    monkeypatch.setattr(nn_walk, "available", lambda: False)  # as without numba
    kd = adi(Re, te, Rg, tg, ModelPoints(pts))
    np.testing.assert_allclose(walked, kd, rtol=1e-12)
    loop = [cKDTree(pts @ Re[i].T + te[i]).query(pts @ Rg[i].T + tg[i], k=1)[0].mean() for i in range(40)]
    np.testing.assert_allclose(walked, loop, rtol=1e-9)  # BOP's own per-pose tree (rigid rewrite: ~1e-15 here)
