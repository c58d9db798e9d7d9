"""Vote regressor: training reduces the loss, SISO/MIMO shapes, units, checkpoints, resume, save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from keygnet.errors import ConfigError
from keygnet.geometry import random_rotations
from keygnet.pose.regressor import (PointVoteNet, RegressorConfig, VoteRegressor, dataset_scale, denormalise_votes,
                                    normalise_votes, train_regressor)
from keygnet.pose.targets import gt_keypoints_camera, gt_votes, segment_points_camera
from keygnet.segments import SegmentSet

N_PTS = 64


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny tensors: torch's intra-op threads only spin (badly so under `pytest -n 2` on 2 cores)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_segments(n=12, seed=0):
    """Segments of two procedural objects (a sphere cap, a box face), posed in front of the camera."""
    rng = np.random.default_rng(seed)
    pts, cols = [], []
    obj_ids = np.array([1, 2] * (n // 2), np.int32)
    for o in obj_ids:
        if o == 1:
            d = rng.normal(size=(N_PTS, 3))
            d[:, 2] = -np.abs(d[:, 2])
            p = 40.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
            c = np.tile([0.8, 0.2, 0.2], (N_PTS, 1))
        else:
            p = np.column_stack([rng.uniform(-30, 30, (N_PTS, 2)), np.full(N_PTS, -20.0)])
            c = np.tile([0.2, 0.2, 0.8], (N_PTS, 1))
        pts.append(p)
        cols.append(c)
    R = random_rotations(n, rng) * 0.0
    for i in range(n):  # mild rotations so the visible side faces the camera
        a = rng.normal(size=3) * 0.3
        from keygnet.geometry import axis_angle_to_matrix
        R[i] = axis_angle_to_matrix(a / np.linalg.norm(a), np.linalg.norm(a))
    t = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(500, 700, n)])
    K = np.repeat(np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])[None], n, 0)
    return SegmentSet(np.array(pts, np.float32), np.array(cols, np.float32), obj_ids, np.zeros(n, np.int32),
                      np.arange(n, dtype=np.int32), np.zeros(n, np.int32), R, t, K, np.full(n, N_PTS, np.int32),
                      np.full(n, 0.5, np.float32))


KEYPOINTS = {1: np.array([[0.0, 0, 40], [30, 0, 0], [0, 30, 0], [0.0, 0, 0]]),
             2: np.array([[30.0, 30, 0], [-30, 30, 0], [0, -30, 20], [0.0, 0, 0]])}


def cfg(**kw):
    base = dict(scheme="offset", num_keypoints=4, scale_mm=40.0, widths=(16, 16), global_width=32, head_widths=(32,),
                embed_dim=4, k=8, train_points=32, batch_size=4, epochs=6, lr=3e-3, lr_schedule="constant")
    base.update(kw)
    return RegressorConfig(**base)


def test_vote_normalisation_roundtrip():
    seg = tiny_segments(4)
    pc = segment_points_camera(seg)
    kc = gt_keypoints_camera(seg, KEYPOINTS)
    for scheme in ("radial", "offset", "vector"):
        c = cfg(scheme=scheme)
        v = torch.as_tensor(gt_votes(scheme, pc, kc, seg.K), dtype=torch.float32)
        back = denormalise_votes(normalise_votes(v, c), c)
        np.testing.assert_allclose(back.numpy(), v.numpy(), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("scheme", ["radial", "offset", "vector"])
def test_a_few_training_steps_reduce_the_loss(scheme):
    seg = tiny_segments(12)
    res = train_regressor(seg, KEYPOINTS, cfg(scheme=scheme, epochs=10), val=seg, progress=False)
    h = res.history["mimo"]
    assert len(h) == 10 and h[-1]["step"] == 30
    assert h[-1]["train_loss"] < 0.7 * h[0]["train_loss"]
    assert h[-1]["val_err"] < h[0]["val_err"]  # mm (radial, offset) or degrees (vector)


def test_siso_and_mimo_shapes_and_units():
    seg = tiny_segments(8)
    for mode, head, nets in (("siso", "shared", {"obj_000001", "obj_000002"}), ("mimo", "shared", {"mimo"}),
                             ("mimo", "per_object", {"mimo"})):
        for scheme, tail in (("radial", ()), ("offset", (3,)), ("vector", (2,))):
            reg = train_regressor(seg, KEYPOINTS, cfg(scheme=scheme, mode=mode, head=head, epochs=1),
                                  progress=False).regressor
            assert set(reg.nets) == nets
            v = reg.predict(seg, KEYPOINTS)
            assert v.shape == (8, 4, N_PTS, *tail)
            if scheme == "vector":
                np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-5)
    # same architecture in both modes: SISO nets and the MIMO net with a shared head have the same parameter count
    s = PointVoteNet(cfg(mode="siso"), 1)
    m = PointVoteNet(cfg(mode="mimo"), 1)
    assert sum(p.numel() for p in s.parameters()) == sum(p.numel() for p in m.parameters())
    mp = PointVoteNet(cfg(mode="mimo", head="per_object"), 2)
    out = mp(torch.randn(3, 20, 8), torch.tensor([0, 1, 1]))
    assert out.shape == (3, 20, 4 * 3)


def test_prediction_ignores_the_pose_beyond_the_observation():
    seg = tiny_segments(4)
    reg = train_regressor(seg, KEYPOINTS, cfg(epochs=1), progress=False).regressor
    a = reg.predict(seg)
    # the same camera-frame observation from a different (object frame, pose) split gives the same votes
    other = seg.subset(np.arange(4))
    other.points = (other.points.astype(np.float64) @ np.diag([-1.0, -1, 1]).T).astype(np.float32)  # rotate 180 about z
    other.R_m2c = other.R_m2c @ np.diag([-1.0, -1, 1])
    np.testing.assert_allclose(reg.predict(other), a, atol=1e-3)


def test_checkpoint_resume_reproduces_an_uninterrupted_run(tmp_path):
    seg = tiny_segments(8)
    c = cfg(epochs=3)
    straight = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "a", progress=False)
    part = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "b", progress=False, max_epochs_this_call=1)
    assert len(part.history["mimo"]) == 1 and (tmp_path / "b" / "mimo" / "checkpoint.pt").is_file()
    resumed = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "b", progress=False, resume=True)
    assert [r["epoch"] for r in resumed.history["mimo"]] == [1, 2, 3]
    sa = straight.regressor.nets["mimo"].state_dict()
    sb = resumed.regressor.nets["mimo"].state_dict()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k])
    with pytest.raises(ConfigError, match="other settings"):
        train_regressor(seg, KEYPOINTS, cfg(epochs=3, lr=1e-2), out_dir=tmp_path / "b", progress=False, resume=True)
    fresh = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "b", progress=False)  # no resume: starts over
    assert [r["epoch"] for r in fresh.history["mimo"]] == [1, 2, 3]


def test_save_load_roundtrip(tmp_path):
    seg = tiny_segments(6)
    reg = train_regressor(seg, KEYPOINTS, cfg(scheme="radial", mode="siso", epochs=1), out_dir=tmp_path,
                          progress=False).regressor
    loaded = VoteRegressor.load(tmp_path / "regressor.pt")
    assert loaded.config == reg.config and loaded.obj_ids == [1, 2]
    np.testing.assert_allclose(loaded.predict(seg), reg.predict(seg), atol=1e-6)
    np.testing.assert_array_equal(loaded.keypoints[2], KEYPOINTS[2])


def test_config_errors_are_clear():
    with pytest.raises(ConfigError):
        RegressorConfig(mode="both")
    with pytest.raises(ValueError):
        RegressorConfig(scheme="heatmap")
    seg = tiny_segments(4)
    with pytest.raises(ConfigError, match="num_keypoints"):
        train_regressor(seg, KEYPOINTS, cfg(num_keypoints=5), progress=False)


def test_dataset_scale_is_the_largest_half_extent(lmo_root):
    from keygnet.bop.dataset import BopDataset

    info = BopDataset(lmo_root).models_info
    assert dataset_scale(info) == pytest.approx(max(float(np.max(i.size_xyz)) for i in info.values()) / 2)
