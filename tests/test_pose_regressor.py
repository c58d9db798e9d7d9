"""Vote regressor: training reduces the loss, SISO/MIMO shapes, units, target standardisation, augmentation,
normals, schedule, checkpoints, resume, save/load, presets, time to a validation error."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from keygnet.errors import ConfigError
from keygnet.geometry import axis_angle_to_matrix
from keygnet.pose.augment import point_subsets, roll_about_optical_axis, roll_matrices
from keygnet.pose.regressor import (PRESETS, PointVoteNet, RegressorConfig, VoteRegressor, constant_baseline_error,
                                    dataset_scale, fit_target_stats, lr_factor, make_batch, network_inputs,
                                    prepare_data, regressor_preset, segment_normals, time_to_error, train_regressor,
                                    vote_error)
from keygnet.pose.vote_targets import gt_keypoints_camera, gt_votes, segment_points_camera
from keygnet.segments import SegmentSet

N_PTS = 64
CPU = torch.device("cpu")


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny tensors: torch's intra-op threads only spin (badly so under `pytest -n 2` on 2 cores)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_segments(n=12, seed=0):
    """Segments of two procedural objects (a textured sphere cap, a box face), posed in front of the camera."""
    rng = np.random.default_rng(seed)
    pts, cols = [], []
    obj_ids = np.array([1, 2] * (n // 2), np.int32)
    for o in obj_ids:
        if o == 1:
            d = rng.normal(size=(N_PTS, 3))
            d[:, 2] = -np.abs(d[:, 2])
            p = 40.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
        else:
            p = np.column_stack([rng.uniform(-30, 30, (N_PTS, 2)), np.full(N_PTS, -20.0)])
        c = np.clip(0.5 + p / 80.0, 0, 1)  # a texture: the colour tells where on the object a point is
        pts.append(p)
        cols.append(c)
    R = np.zeros((n, 3, 3))
    for i in range(n):  # mild rotations so the visible side faces the camera
        a = rng.normal(size=3) * 0.3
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
                embed_dim=4, k=8, normal_k=8, train_points=32, batch_size=4, epochs=6, lr=3e-3,
                lr_schedule="constant", augment_roll_deg=0.0)  # (the sphere cap's roll is unobservable)
    base.update(kw)
    return RegressorConfig(**base)


@pytest.mark.parametrize("scheme", ["radial", "offset", "vector"])
@pytest.mark.parametrize("target_norm,frame", [("keypoint", "camera"), ("scale", "camera"), ("keypoint", "pca"),
                                               ("scale", "normal")])
def test_encode_decode_roundtrip(scheme, target_norm, frame):
    seg = tiny_segments(4)
    c = cfg(scheme=scheme, target_norm=target_norm, frame=frame, augment_roll_deg=0.0, color_jitter=0.0)
    data = prepare_data(seg, KEYPOINTS, [1, 2], CPU, c)
    net = PointVoteNet(c, 2)
    fit_target_stats(net, data, c)
    inp, v, oi = make_batch(data, np.arange(4), None, c)
    back = net.decode(net.encode(v, oi, inp), oi, inp)
    np.testing.assert_allclose(back.numpy(), v.numpy(), rtol=1e-5, atol=1e-3)
    # the GT votes of make_batch are vote_targets.gt_votes of the camera-frame segment
    ref = gt_votes(scheme, segment_points_camera(seg), gt_keypoints_camera(seg, KEYPOINTS), seg.K)
    np.testing.assert_allclose(v.numpy(), ref, rtol=1e-4, atol=1e-3)


def test_target_stats_are_the_per_object_keypoint_mean_and_std():
    seg = tiny_segments(8)
    for scheme, residual in (("radial", False), ("offset", True), ("offset", False)):
        c = cfg(scheme=scheme, offset_residual=residual, augment_roll_deg=0.0)
        data = prepare_data(seg, KEYPOINTS, [1, 2], CPU, c)
        net = PointVoteNet(c, 2)
        fit_target_stats(net, data, c)  # all 64 points (stats use up to 128), no roll: exact
        pc, kc = segment_points_camera(seg), gt_keypoints_camera(seg, KEYPOINTS)
        for o in (0, 1):
            m = seg.obj_ids == (o + 1)
            g = gt_votes(scheme, pc[m], kc[m], seg.K[m])  # (S, K, N[, 3])
            if scheme == "radial":
                g = g[..., None]
            elif residual:  # k - c: the keypoint relative to the segment centroid
                g = kc[m][:, :, None, :] - pc[m].mean(1)[:, None, None, :] + 0 * g
            mean = g.mean(axis=(0, 2))  # (K, D)
            std = np.sqrt(((g - mean[None, :, None]) ** 2).mean(axis=(0, 2, 3)))
            std = np.maximum(std, 1e-3 * c.scale_mm)  # the floor (a keypoint at a constant place)
            np.testing.assert_allclose(net.target_mean[o].numpy(), mean.reshape(-1), rtol=1e-4, atol=1e-3)
            np.testing.assert_allclose(net.target_std[o].numpy(), std, rtol=1e-4, atol=1e-3)
    # vectors are regressed raw
    c = cfg(scheme="vector")
    net = PointVoteNet(c, 2)
    fit_target_stats(net, prepare_data(seg, KEYPOINTS, [1, 2], CPU, c), c)
    assert float(net.target_mean.abs().max()) == 0.0 and float((net.target_std - 1).abs().max()) == 0.0


def test_roll_augmentation_equals_the_rolled_scene():
    """Rolling points and keypoints about the optical axis gives the votes of the same scene with the pose Rz (R, t)."""
    seg = tiny_segments(4)
    pc = torch.as_tensor(segment_points_camera(seg))
    kc = torch.as_tensor(gt_keypoints_camera(seg, KEYPOINTS))
    ang = torch.tensor([0.3, -1.2, 2.5, 3.1], dtype=torch.float64)
    p2, k2 = roll_about_optical_axis(pc, kc, ang)
    Rz = roll_matrices(ang).numpy()
    np.testing.assert_allclose(Rz @ Rz.transpose(0, 2, 1), np.repeat(np.eye(3)[None], 4, 0), atol=1e-12)
    rolled = seg.subset(np.arange(4))
    rolled.R_m2c = Rz @ seg.R_m2c
    rolled.t_m2c = np.einsum("sij,sj->si", Rz, seg.t_m2c)
    np.testing.assert_allclose(p2.numpy(), segment_points_camera(rolled), atol=1e-9)
    for scheme in ("radial", "offset", "vector"):
        a = gt_votes(scheme, p2.numpy(), k2.numpy(), seg.K)
        b = gt_votes(scheme, segment_points_camera(rolled), gt_keypoints_camera(rolled, KEYPOINTS), seg.K)
        np.testing.assert_allclose(a, b, atol=1e-7)
    np.testing.assert_allclose(gt_votes("radial", p2.numpy(), k2.numpy()), gt_votes("radial", pc.numpy(), kc.numpy()),
                               atol=1e-9)  # radii do not change


def test_segment_normals_of_a_sphere_and_a_plane():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(1000, 3))
    d[:, 2] = -np.abs(d[:, 2])  # the half facing a camera at the origin
    centre = np.array([20.0, -10.0, 600.0])
    sphere = centre + 80.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    sphere = sphere[((sphere - centre) * sphere).sum(-1) < -0.2 * 80 * 600][:300]  # the visible cap, off the rim
    plane = np.column_stack([rng.uniform(-50, 50, (300, 2)), np.full(300, 500.0)])
    nc = segment_normals(torch.as_tensor(np.stack([sphere, plane]), dtype=torch.float32), k=12).numpy()
    expect = (sphere - centre) / 80.0
    assert np.degrees(np.arccos(np.clip((nc[0, :, :3] * expect).sum(-1), -1, 1))).max() < 10.0
    np.testing.assert_allclose(nc[1, :, :3], np.tile([0, 0, -1.0], (300, 1)), atol=1e-4)  # towards the camera
    assert nc[1, :, 3].max() < 1e-5 and nc[0, :, 3].mean() > 10 * nc[1, :, 3].mean()  # curvature


def test_point_subsets_are_distinct_and_seeded():
    a = point_subsets(np.random.default_rng(3), 5, 50, 20)
    b = point_subsets(np.random.default_rng(3), 5, 50, 20)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (5, 20) and a.min() >= 0 and a.max() < 50
    assert all(len(set(r)) == 20 for r in a)
    full = point_subsets(np.random.default_rng(3), 2, 10, 10)
    assert all(sorted(r) == list(range(10)) for r in full)


@pytest.mark.parametrize("scheme", ["radial", "offset", "vector"])
def test_a_few_training_steps_reduce_the_loss(scheme):
    seg = tiny_segments(12)
    epochs = 20 if scheme == "offset" else 10  # (offsets need the rotation of each segment: slower to learn)
    res = train_regressor(seg, KEYPOINTS, cfg(scheme=scheme, epochs=epochs), val=seg, progress=False)
    h = res.history["mimo"]
    assert len(h) == epochs and h[-1]["step"] == 3 * epochs
    assert h[-1]["train_loss"] < 0.8 * h[0]["train_loss"]
    assert h[-1]["val_err"] < h[0]["val_err"]  # mm (radial, offset) or degrees (vector)
    assert all(r["elapsed_s"] > 0 and r["cpu_s"] >= 0 for r in h)


def test_dgcnn_architecture_trains_too():
    seg = tiny_segments(8)
    res = train_regressor(seg, KEYPOINTS, cfg(scheme="vector", arch="dgcnn", norm="layer", epochs=8), val=seg,
                          progress=False)
    h = res.history["mimo"]
    assert h[-1]["train_loss"] < h[0]["train_loss"]
    assert res.regressor.predict(seg).shape == (8, 4, N_PTS, 2)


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
            else:  # a barely trained net predicts about the standardisation mean: votes of the right size (mm)
                gt = gt_votes(scheme, segment_points_camera(seg), gt_keypoints_camera(seg, KEYPOINTS), seg.K)
                assert vote_error(v, gt, scheme) < 2.0 * np.abs(gt).mean() * (3 if scheme == "offset" else 1)
    # same architecture in both modes: SISO nets and the MIMO net with a shared head have the same parameter count
    s = PointVoteNet(cfg(mode="siso"), 1)
    m = PointVoteNet(cfg(mode="mimo"), 1)
    assert sum(p.numel() for p in s.parameters()) == sum(p.numel() for p in m.parameters())
    mp = PointVoteNet(cfg(mode="mimo", head="per_object"), 2)
    c_in = 3 + 3 + 2 + 4
    out = mp(torch.randn(3, 20, c_in), torch.tensor([0, 1, 1]), torch.randn(3, 3))
    assert out.shape == (3, 20, 4 * 3)
    mp = PointVoteNet(cfg(mode="mimo", head="per_object", frame="pca"), 2)  # + the frame's normal axis
    out = mp(torch.randn(3, 20, c_in), torch.tensor([0, 1, 1]), torch.randn(3, 6))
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
    # and a segment's votes do not depend on the other segments of the call
    np.testing.assert_allclose(reg.predict(seg.subset(np.array([2]))), a[2:3], atol=1e-4)


def test_checkpoint_resume_reproduces_an_uninterrupted_run(tmp_path):
    seg = tiny_segments(8)
    c = cfg(epochs=3, lr_schedule="onecycle")
    straight = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "a", progress=False)
    part = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "b", progress=False, max_epochs_this_call=1)
    assert len(part.history["mimo"]) == 1 and (tmp_path / "b" / "mimo" / "checkpoint.pt").is_file()
    resumed = train_regressor(seg, KEYPOINTS, replace_threads(c), out_dir=tmp_path / "b", progress=False, resume=True)
    assert [r["epoch"] for r in resumed.history["mimo"]] == [1, 2, 3]
    sa = straight.regressor.nets["mimo"].state_dict()
    sb = resumed.regressor.nets["mimo"].state_dict()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0)
    with pytest.raises(ConfigError, match="other settings"):
        train_regressor(seg, KEYPOINTS, cfg(epochs=3, lr=1e-2), out_dir=tmp_path / "b", progress=False, resume=True)
    fresh = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "b", progress=False)  # no resume: starts over
    assert [r["epoch"] for r in fresh.history["mimo"]] == [1, 2, 3]
    # a resume on other segments, or for other keypoints, is refused: it would silently mix two trainings
    train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "c", progress=False, max_epochs_this_call=1)
    with pytest.raises(ConfigError, match="other segments or keypoints"):
        train_regressor(seg.subset(np.arange(7)), KEYPOINTS, c, out_dir=tmp_path / "c", progress=False, resume=True)
    moved = {o: v + 1.0 for o, v in KEYPOINTS.items()}
    with pytest.raises(ConfigError, match="other segments or keypoints"):
        train_regressor(seg, moved, c, out_dir=tmp_path / "c", progress=False, resume=True)


def test_siso_networks_of_shared_keypoints_are_copied_not_retrained(tmp_path):
    from keygnet.pose.regressor import reused_networks

    seg = tiny_segments(8)
    c = cfg(mode="siso", epochs=2)
    a = train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "a", progress=False)
    other = {1: KEYPOINTS[1], 2: KEYPOINTS[2] + 5.0}  # object 1's keypoints as a's, object 2's not
    b = train_regressor(seg, other, c, out_dir=tmp_path / "b", progress=False, resume=True, reuse=[tmp_path / "a"])
    src = str(tmp_path / "a" / "obj_000001" / "checkpoint.pt")
    assert b.reused == {"obj_000001": src} and reused_networks(tmp_path / "b") == {"obj_000001": src}
    fresh = train_regressor(seg, other, c, out_dir=tmp_path / "c", progress=False)  # what training would give
    for name in ("obj_000001", "obj_000002"):
        sb, sc = b.regressor.nets[name].state_dict(), fresh.regressor.nets[name].state_dict()
        for k in sb:
            torch.testing.assert_close(sb[k], sc[k], rtol=0, atol=0)
    assert b.history["obj_000001"] == a.history["obj_000001"]  # the source's history, its training seconds
    np.testing.assert_allclose(b.regressor.predict(seg), fresh.regressor.predict(seg), rtol=0, atol=0)
    # nothing to copy: other settings (the seed), an unfinished source, other training segments, no out_dir
    assert train_regressor(seg, other, cfg(mode="siso", epochs=2, seed=1), out_dir=tmp_path / "d", progress=False,
                           reuse=[tmp_path / "a"]).reused == {}
    train_regressor(seg, KEYPOINTS, c, out_dir=tmp_path / "e", progress=False, max_epochs_this_call=1)
    assert train_regressor(seg, other, c, out_dir=tmp_path / "f", progress=False, reuse=[tmp_path / "e"]).reused == {}
    assert train_regressor(seg.subset(np.arange(6)), other, c, out_dir=tmp_path / "g", progress=False,
                           reuse=[tmp_path / "a"]).reused == {}
    with pytest.raises(ConfigError, match="reuse needs out_dir"):
        train_regressor(seg, other, c, progress=False, reuse=[tmp_path / "a"])
    # the folder's own finished network is resumed, not recopied; a run that starts over forgets the copy
    assert train_regressor(seg, other, c, out_dir=tmp_path / "b", progress=False, resume=True,
                           reuse=[tmp_path / "a"]).reused == {"obj_000001": src}
    (tmp_path / "a" / "obj_000001" / "checkpoint.pt").unlink()
    assert train_regressor(seg, other, c, out_dir=tmp_path / "b", progress=False, reuse=[tmp_path / "a"]).reused == {}
    assert reused_networks(tmp_path / "b") == {}


def replace_threads(c):
    """The same run with a runtime-only setting changed (threads), which resume accepts."""
    from dataclasses import replace

    return replace(c, num_threads=1)


def test_save_load_roundtrip(tmp_path):
    seg = tiny_segments(6)
    reg = train_regressor(seg, KEYPOINTS, cfg(scheme="radial", mode="siso", epochs=1), out_dir=tmp_path,
                          progress=False).regressor
    with pytest.raises(ConfigError, match="votes for 4 keypoints per object; the keypoints given have 3"):
        reg.predict(seg, {o: k[:3] for o, k in KEYPOINTS.items()})  # pose-estimate: exit 2, not a traceback
    loaded = VoteRegressor.load(tmp_path / "regressor.pt")
    assert loaded.config == reg.config and loaded.obj_ids == [1, 2]
    np.testing.assert_allclose(loaded.predict(seg), reg.predict(seg), atol=1e-6)
    np.testing.assert_array_equal(loaded.keypoints[2], KEYPOINTS[2])
    # the standardisation travels with the weights
    torch.testing.assert_close(loaded.nets["obj_000002"].target_mean, reg.nets["obj_000002"].target_mean)


def test_config_errors_and_presets():
    with pytest.raises(ConfigError):
        RegressorConfig(mode="both")
    with pytest.raises(ConfigError):
        RegressorConfig(arch="transformer")
    with pytest.raises(ConfigError, match="radial, offset, vector"):
        RegressorConfig(scheme="heatmap")
    seg = tiny_segments(4)
    with pytest.raises(ConfigError, match="num_keypoints"):
        train_regressor(seg, KEYPOINTS, cfg(num_keypoints=5), progress=False)
    assert set(PRESETS) == {"tiny", "small", "paper"}
    p = regressor_preset("small", scheme="radial", num_keypoints=3, scale_mm=120.0)
    assert p.scheme == "radial" and p.train_points == PRESETS["small"]["train_points"] and p.scale_mm == 120.0
    with pytest.raises(ConfigError, match="preset"):
        regressor_preset("huge")
    assert RegressorConfig.from_json(p.to_json()) == p


def test_dataset_scale_is_the_largest_half_extent(lmo_root):
    from keygnet.bop.dataset import BopDataset

    info = BopDataset(lmo_root).models_info
    assert dataset_scale(info) == pytest.approx(max(float(np.max(i.size_xyz)) for i in info.values()) / 2)


def test_onecycle_schedule():
    c = cfg(lr_schedule="onecycle", warmup=0.1)
    f = [lr_factor(c, s, 100, 0) for s in range(101)]
    assert f[0] == pytest.approx(1 / 25) and f[10] == pytest.approx(1.0) and f[100] == pytest.approx(1e-3)
    assert np.all(np.diff(f[:11]) > 0) and np.all(np.diff(f[10:]) < 0)
    assert lr_factor(cfg(lr_schedule="cosine"), 50, 100, 0) == pytest.approx(0.5)


def test_time_to_error_and_constant_baseline():
    hist = [{"epoch": 1, "step": 10, "elapsed_s": 1.0, "cpu_s": 1.5, "val_err": 9.0},
            {"epoch": 2, "step": 20, "elapsed_s": 2.0, "cpu_s": 3.0, "val_err": 4.0},
            {"epoch": 3, "step": 30, "elapsed_s": 3.0, "cpu_s": 4.5, "val_err": 5.0}]
    assert time_to_error(hist, 5.0) == {"epoch": 2.0, "step": 20.0, "elapsed_s": 2.0, "cpu_s": 3.0, "val_err": 4.0}
    assert time_to_error(hist, 1.0) is None
    seg = tiny_segments(8)
    for scheme in ("radial", "offset", "vector"):
        base = constant_baseline_error(seg, seg, KEYPOINTS, scheme)
        gt = gt_votes(scheme, segment_points_camera(seg), gt_keypoints_camera(seg, KEYPOINTS), seg.K)
        # the median / mean-direction constant beats a constant of zero offset / zero radius / a fixed direction
        zero = np.zeros_like(gt) if scheme != "vector" else np.broadcast_to(np.array([1.0, 0.0]), gt.shape)
        assert 0 < base < vote_error(zero, gt, scheme)


def test_network_inputs_are_translation_invariant_in_xyz():
    seg = tiny_segments(2)
    c = cfg()
    p = torch.as_tensor(segment_points_camera(seg), dtype=torch.float32)
    col = torch.as_tensor(seg.colors)
    nrm = segment_normals(p, 8)
    a = network_inputs(p, col, c, nrm)
    b = network_inputs(p + torch.tensor([5.0, -3.0, 2.0]), col, c, nrm)
    torch.testing.assert_close(a.x[..., :3], b.x[..., :3], atol=1e-4, rtol=0)  # centred xyz (float32 rounding)
    torch.testing.assert_close(a.rel, b.rel, atol=1e-4, rtol=0)
    torch.testing.assert_close(a.frame, torch.eye(3).expand(2, 3, 3))  # the camera frame
    assert a.x.shape == (2, N_PTS, 12) and a.centroid.shape == (2, 3)


@pytest.mark.parametrize("mode", ["normal", "pca"])
def test_segment_frames_are_rotations_that_follow_the_segment(mode):
    """The frame is a proper rotation; rotating a segment (points and normals) rotates its frame with it, so the
    points seen in the frame do not change (pca: exactly; normal: up to the camera x axis it starts from)."""
    from keygnet.pose.regressor import segment_frames

    seg = tiny_segments(4)
    p = torch.as_tensor(segment_points_camera(seg))
    n = segment_normals(p, 8)
    rel = p - p.mean(1, keepdim=True)
    F = segment_frames(rel, n, mode)
    np.testing.assert_allclose((F.transpose(1, 2) @ F).numpy(), np.repeat(np.eye(3)[None], 4, 0), atol=1e-9)
    np.testing.assert_allclose(torch.linalg.det(F).numpy(), 1.0, atol=1e-9)
    assert torch.all((F[:, :, 2] * p.mean(1)).sum(-1) < 0)  # the normal axis faces the camera
    R = torch.as_tensor(axis_angle_to_matrix(np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9]), 0.4))
    F2 = segment_frames(rel @ R.T, torch.cat([n[..., :3] @ R.T, n[..., 3:]], -1), mode)
    np.testing.assert_allclose(F2[:, :, 2].numpy(), (F[:, :, 2] @ R.T).numpy(), atol=1e-9)
    if mode == "pca":
        np.testing.assert_allclose(F2.numpy(), (R @ F).numpy(), atol=1e-6)
        np.testing.assert_allclose(((rel @ R.T) @ F2).numpy(), (rel @ F).numpy(), atol=1e-5)


@pytest.mark.parametrize("field,value,allowed", [
    ("scale_mm", 0.0, "> 0"), ("scale_mm", -5.0, "> 0"), ("epochs", 0, ">= 1"), ("batch_size", 0, ">= 1"),
    ("train_points", 4, ">= 8"), ("lr", 0.0, "> 0"), ("max_steps", 0, ">= 1"), ("warmup", 1.0, "in [0, 1)"),
    ("augment_roll_deg", 270.0, "in [0, 180]"), ("color_jitter", -0.1, "in [0, 1)"), ("normal_k", 2, ">= 3"),
    ("num_keypoints", 0, ">= 1"), ("lr_gamma", 0.0, "> 0"), ("grad_clip", -1.0, ">= 0"), ("num_threads", -1, ">= 0"),
    ("max_time_s", 0.0, "> 0"), ("embed_dim", -1, ">= 0"), ("scale_mm", float("nan"), "> 0")])
def test_config_numeric_ranges_name_field_value_and_range(field, value, allowed):
    with pytest.raises(ConfigError) as e:
        RegressorConfig(**{field: value})
    msg = str(e.value)
    assert msg.startswith(f"{field} must be {allowed}; got "), msg
    RegressorConfig(max_steps=None, max_time_s=None)  # optional limits may be unset
    with pytest.raises(ConfigError, match=r"widths must all be >= 1; got \[16, 0\]"):
        RegressorConfig(widths=(16, 0))


@pytest.mark.parametrize("flag,value,field", [("--scale-mm", "0", "scale_mm"), ("--epochs", "0", "epochs")])
def test_pose_train_refuses_a_zero_scale_or_epochs(tmp_path, capsys, flag, value, field):
    from keygnet_tiny import make_dataset, make_segments

    from keygnet.cli import main
    from keygnet.keypoints.io import KeypointSet, save_keypoints

    root = make_dataset(tmp_path / "ds")
    seg_path = make_segments(root, per_object=4, points=32).save(tmp_path / "seg.npz")
    kp = save_keypoints(tmp_path / "kp.json", KeypointSet(KEYPOINTS, "random", vote_type="offset"))
    rc = main(["pose-train", "--segments", str(seg_path), "--keypoints", str(kp), "--out", str(tmp_path / "run"),
               "--preset", "tiny", "--no-progress", flag, value])
    err = capsys.readouterr().err
    assert rc == 2 and f"{field} must be" in err and "Traceback" not in err, err
    assert not (tmp_path / "run" / "regressor.pt").exists()


def test_roll_and_serving_net_name_their_fields():
    seg = tiny_segments(4)
    pc = torch.as_tensor(segment_points_camera(seg))
    kc = torch.as_tensor(gt_keypoints_camera(seg, KEYPOINTS))
    rolled = roll_about_optical_axis(pc, kc, torch.zeros(4, dtype=torch.float64))
    assert torch.equal(rolled.points, pc) and torch.equal(rolled.keypoints, kc)
    reg = train_regressor(seg, KEYPOINTS, cfg(mode="mimo", epochs=1), progress=False).regressor
    serving = reg.net_for(2)
    assert serving.name == "mimo" and serving.net is reg.nets["mimo"] and serving.index == reg.obj_ids.index(2)
