"""Radial votes (RCVPose): the distance ||k - p|| mm from each point to each keypoint; shell accumulator voting."""

from __future__ import annotations

import numpy as np
import torch

from ... import vote_fields as V
from ..refine import RefineConfig, Refined, refine_radial_pose
from ..vote_accumulation import VotedKeypoints, VotingConfig, vote_radial
from .base import Displacements, Scheme


class RadialScheme(Scheme):
    """RCVPose: 3 keypoints (bbox corners x2), scalar radii; voted in 3D, the mirror tie broken by the model points;
    the Kabsch pose of the voted keypoints refined by a robust least squares on all radii (`refine_pose`)."""

    name = "radial"
    vote_type = "radial"
    anchor = "RCVPose"
    vote_dim = 1
    voted_dim = 3
    adds_centre = False
    num_keypoints = 3
    heuristic = "bbox"
    error_unit = "mm"
    uses_model_points = True
    target_error = 22.0

    def gt_votes_torch(self, points_cam: torch.Tensor, keypoints_cam: torch.Tensor,
                       K: torch.Tensor | None = None) -> torch.Tensor:
        """Radii (B, K, N) mm."""
        return V.radial_votes(points_cam, keypoints_cam)

    def displaced_votes(self, points_cam: np.ndarray, keypoints_disp: np.ndarray, K: np.ndarray | None) -> np.ndarray:
        """||k + e - p|| (S, K, N) mm."""
        return np.linalg.norm(keypoints_disp - points_cam[:, None, :, :], axis=-1)

    def outlier_votes(self, rng: np.random.Generator, points_cam: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """A radius uniform in [0, 2 x the largest radius of the keypoint] (S, K, N) mm."""
        rmax = distances.max(axis=-1, keepdims=True)
        return rng.random(distances.shape) * 2.0 * rmax

    def displacement_residuals(self, pred_votes: np.ndarray, gt: np.ndarray, points_cam: np.ndarray,
                               keypoints_cam: np.ndarray, K: np.ndarray | None) -> Displacements:
        """The radius error (S, K, N, 1) mm; J = the unit direction from the voter to the keypoint (||k + e - p|| -
        ||k - p|| ~ u . e)."""
        r = (np.asarray(pred_votes, np.float64) - np.asarray(gt, np.float64))[..., None]
        d = np.asarray(keypoints_cam, np.float64)[:, :, None, :] - np.asarray(points_cam, np.float64)[:, None, :, :]
        u = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
        return Displacements(r, u[..., None, :])

    def vote(self, points_cam: np.ndarray, votes: np.ndarray, K: np.ndarray, model_keypoints: np.ndarray,
             voting: VotingConfig, model_points: np.ndarray | None = None) -> VotedKeypoints:
        """Shell accumulator + trilateration (keygnet.pose.vote_accumulation.vote_radial); mirror ties broken by the
        model points."""
        return vote_radial(points_cam, votes, model_keypoints, voting.radial, model_points)

    def refine_pose(self, points_cam: np.ndarray, votes: np.ndarray, model_keypoints: np.ndarray, R: np.ndarray,
                    t: np.ndarray, config: RefineConfig = RefineConfig()) -> Refined | None:
        """With config.radial_lsq, the joint robust least squares of the pose on all K x N radii
        (keygnet.pose.refine.refine_radial_pose), started from the voted keypoints' Kabsch pose; else None."""
        if not config.radial_lsq:
            return None
        return refine_radial_pose(points_cam, votes, model_keypoints, R, t, config)
