"""Refiner (regressor frame "pose") and iterative refinement: the hypothesis frame follows the GT rotation (rolled
with the segment, perturbed by the sampled noise), its targets do not depend on the camera pose, a refiner needs its
hypotheses, and refine_poses votes in the previous pass' rotations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from keygnet.geometry import axis_angle_to_matrix
from keygnet.pose.augment import random_rotations, sample_augmentation
from keygnet.pose.iterative import HypothesisVotes, refine_poses
from keygnet.pose.oracle import OracleConfig, OracleVotes
from keygnet.pose.pipeline import PipelineConfig, estimate_poses
from keygnet.pose.regressor import PointVoteNet, VoteRegressor, make_batch, prepare_data, train_regressor
from keygnet.pose.vote_targets import gt_rotations
from test_pose_regressor import CPU, KEYPOINTS, cfg, tiny_segments


def test_random_rotations_are_rotations_with_the_angle_scale():
    R = random_rotations(np.random.default_rng(0), 4000, 20.0)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    # |N(0, 20)|: mean 20 sqrt(2 / pi)
    assert ang.mean() == pytest.approx(20.0 * np.sqrt(2 / np.pi), rel=0.05)
    assert np.array_equal(random_rotations(np.random.default_rng(3), 5, 20.0),
                          random_rotations(np.random.default_rng(3), 5, 20.0))


def test_pose_frame_is_the_perturbed_gt_rotation_and_rolls_with_the_segment():
    seg = tiny_segments(4)
    c = cfg(frame="pose", augment_roll_deg=90.0, color_jitter=0.0)
    data = prepare_data(seg, KEYPOINTS, [1, 2], CPU, c)
    assert torch.allclose(data.rotations, torch.as_tensor(gt_rotations(seg), dtype=torch.float32))
    inp, _, _ = make_batch(data, np.arange(4), None, c)  # no augmentation: the GT rotation itself
    assert torch.allclose(inp.frame, data.rotations, atol=1e-6)
    aug = sample_augmentation(np.random.default_rng(1), 4, 90.0, 0.0, c.pose_noise_deg)
    inp, _, _ = make_batch(data, np.arange(4), None, c, aug)
    from keygnet.pose.augment import roll_matrices

    want = roll_matrices(torch.as_tensor(aug["roll"])) @ data.rotations @ torch.as_tensor(aug["hypothesis"])
    assert torch.allclose(inp.frame, want, atol=1e-5)


def test_pose_frame_targets_do_not_depend_on_the_camera_pose():
    """The same object points seen under two GT poses: in the GT frame the offset targets are the same."""
    seg = tiny_segments(2)
    seg2 = tiny_segments(2)
    R2 = axis_angle_to_matrix(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 0.7)
    seg2.R_m2c[:] = R2 @ seg.R_m2c
    c = cfg(frame="pose", augment_roll_deg=0.0, color_jitter=0.0, use_normals=False, use_rays=False)
    net = PointVoteNet(c, 2)
    batches = [make_batch(prepare_data(s, KEYPOINTS, [1, 2], CPU, c), np.arange(2), None, c) for s in (seg, seg2)]
    t = [net.raw_targets(b.votes, b.inputs) for b in batches]
    assert torch.allclose(t[0], t[1], atol=1e-3)
    assert torch.allclose(batches[0].inputs.x[..., :3], batches[1].inputs.x[..., :3], atol=1e-4)  # and so do the network's point coordinates


def test_refiner_trains_predicts_with_hypotheses_only_and_refines():
    seg = tiny_segments(12)
    c = cfg(frame="pose", epochs=3, use_normals=False)
    reg = train_regressor(seg, KEYPOINTS, c, progress=False).regressor
    with pytest.raises(ValueError, match="hypotheses"):
        reg.predict(seg, KEYPOINTS)
    R = gt_rotations(seg)
    v = reg.predict(seg, KEYPOINTS, frames=R)
    assert v.shape == (12, 4, seg.num_points, 3) and np.isfinite(v).all()
    assert np.array_equal(HypothesisVotes(reg, R).predict(seg, KEYPOINTS), v)
    plain = VoteRegressor(cfg(use_normals=False), [1, 2], {})
    with pytest.raises(ValueError, match="frames|hypotheses"):
        plain.predict(seg, KEYPOINTS, frames=R)
    with pytest.raises(ValueError, match="frame 'pose'"):
        HypothesisVotes(plain, R)
    first = estimate_poses(seg, KEYPOINTS, OracleVotes("offset", OracleConfig(noise_mm=5.0, seed=1)),
                           PipelineConfig(scheme="offset"))
    out = refine_poses(seg, KEYPOINTS, reg, first, PipelineConfig(scheme="offset"), iterations=2)
    assert len(out) == 12 and out.meta["refiner_iterations"] == 2
    assert np.all(out.predict_s >= first.predict_s)


class _SpyRefiner:
    """Oracle votes that record the hypotheses they were given (a stand-in refiner)."""

    def __init__(self):
        self.config = type("C", (), {"frame": "pose"})()
        self.scheme = "offset"
        self.seen = []
        self.oracle = OracleVotes("offset", OracleConfig(noise_mm=0.0, noise_per_100mm=0.0, outlier_fraction=0.0))

    def predict(self, segments, keypoints, frames=None):
        self.seen.append(np.array(frames))
        return self.oracle.predict(segments, keypoints)


def test_refine_poses_votes_in_the_previous_rotations():
    seg = tiny_segments(6)
    cfgp = PipelineConfig(scheme="offset")
    first = estimate_poses(seg, KEYPOINTS, OracleVotes("offset", OracleConfig(noise_mm=8.0, seed=2)), cfgp)
    first.ok[0] = False
    spy = _SpyRefiner()
    out = refine_poses(seg, KEYPOINTS, spy, first, cfgp, iterations=2)
    assert len(spy.seen) == 2
    assert np.allclose(spy.seen[0][1:], first.R[1:]) and np.allclose(spy.seen[0][0], np.eye(3))
    assert np.allclose(out.R, gt_rotations(seg), atol=1e-6)  # noise-free votes: the GT pose
    assert np.allclose(spy.seen[1], gt_rotations(seg), atol=1e-6)
    with pytest.raises(ValueError, match="iterations"):
        refine_poses(seg, KEYPOINTS, spy, first, cfgp, iterations=0)


class _FrameFollower:
    """A stand-in refiner whose votes put the keypoints at the hypothesis' rotation and the GT translation: voting
    returns the hypothesis, so only the flip search can correct a flipped start."""

    def __init__(self):
        self.config = type("C", (), {"frame": "pose"})()
        self.scheme = "offset"

    def predict(self, segments, keypoints, frames=None):
        from keygnet.pose.vote_targets import segment_points_camera, stack_keypoints

        kp = stack_keypoints(keypoints, segments.obj_ids)
        cam = np.einsum("sij,skj->ski", frames, kp) + segments.t_m2c[:, None, :]
        return cam[:, :, None, :] - segment_points_camera(segments)[:, None, :, :]


def test_flip_search_recovers_a_flipped_start_by_the_surface_fit():
    from keygnet.pose.iterative import FLIPS, surface_fit

    seg = tiny_segments(6)
    # model points: the objects' own (object-frame) segment points stand in for the model surface
    model = {1: seg.points[seg.obj_ids == 1].reshape(-1, 3).astype(float),
             2: seg.points[seg.obj_ids == 2].reshape(-1, 3).astype(float)}
    cfgp = PipelineConfig(scheme="offset")
    Rg = gt_rotations(seg)
    first = estimate_poses(seg, KEYPOINTS, OracleVotes("offset", OracleConfig()), cfgp)
    first.R = Rg @ FLIPS[3]  # every start turned 180 degrees about the model z axis
    plain = refine_poses(seg, KEYPOINTS, _FrameFollower(), first, cfgp, model_points=model, iterations=2)
    assert np.allclose(plain.R, Rg @ FLIPS[3], atol=1e-6)  # without the search the flip stays
    out = refine_poses(seg, KEYPOINTS, _FrameFollower(), first, cfgp, model_points=model, iterations=2, flips=True)
    assert np.allclose(out.R, Rg, atol=1e-6) and np.all(out.meta["flip"] == 3)
    pts = seg.points[0].astype(float) @ Rg[0].T + seg.t_m2c[0]
    assert surface_fit(pts, model[int(seg.obj_ids[0])], Rg[0], seg.t_m2c[0]) < 1e-6
    assert surface_fit(pts, model[int(seg.obj_ids[0])], Rg[0] @ FLIPS[1], seg.t_m2c[0]) > 1.0
    with pytest.raises(ValueError, match="model points"):
        refine_poses(seg, KEYPOINTS, _FrameFollower(), first, cfgp, flips=True)
