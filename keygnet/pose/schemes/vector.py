"""Vector votes (PVNet): the 2D unit vector from each point's pixel to the keypoint's pixel; RANSAC voting, PnP."""

from __future__ import annotations

import numpy as np
import torch

from ... import vote_fields as V
from ...geometry import project
from ..fitting import PnPConfig, solve_pnp
from ..vote_accumulation import VotedKeypoints, VotingConfig, vote_vector
from .base import Displacements, KeypointErrors, PoseFit, Scheme, SegmentFrame, VoteErrorParts


class VectorScheme(Scheme):
    """PVNet: 8 FPS keypoints + the centre, unit image vectors (B, K, N, 2); keypoints voted in pixels."""

    name = "vector"
    vote_type = "vector"
    anchor = "PVNet"
    vote_dim = 2
    voted_dim = 2
    adds_centre = True
    num_keypoints = 8
    heuristic = "fps"
    error_unit = "deg"
    target_error = 45.0
    standardise_targets = False  # unit vectors are regressed raw, returned normalised

    def gt_votes_torch(self, points_cam: torch.Tensor, keypoints_cam: torch.Tensor,
                       K: torch.Tensor | None = None) -> torch.Tensor:
        """Unit vectors (B, K, N, 2) between pixels of camera-frame points and keypoints (identity pose)."""
        if K is None:
            raise ValueError("vector votes need the intrinsics K (S, 3, 3)")
        B = points_cam.shape[0]
        eye = torch.eye(3, dtype=points_cam.dtype, device=points_cam.device).expand(B, 3, 3)
        zero = torch.zeros(B, 3, dtype=points_cam.dtype, device=points_cam.device)
        return V.vector_votes(points_cam, keypoints_cam, eye, zero, K.to(points_cam.dtype))

    def displaced_votes(self, points_cam: np.ndarray, keypoints_disp: np.ndarray, K: np.ndarray | None) -> np.ndarray:
        """Unit image vectors (S, K, N, 2) from each point's pixel to its displaced keypoint's pixel."""
        if K is None:
            raise ValueError("vector votes need the intrinsics K (S, 3, 3)")
        p_uv = project(points_cam, K)  # (S, N, 2)
        S, Kn, N, _ = keypoints_disp.shape
        k_uv = project(keypoints_disp.reshape(S, Kn * N, 3), K).reshape(S, Kn, N, 2)
        d = k_uv - p_uv[:, None, :, :]
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)

    def displacement_residuals(self, pred_votes: np.ndarray, gt: np.ndarray, points_cam: np.ndarray,
                               keypoints_cam: np.ndarray, K: np.ndarray | None) -> Displacements:
        """The displacement across the ray (S, K, N, 1) mm at the keypoint's depth that turns the GT direction g into
        the predicted one: signed angle x pixel distance to the keypoint x depth / focal length; J = (n_x, n_y, 0)
        with n = (-g_y, g_x), the image-plane direction that displacement is along."""
        if K is None:
            raise ValueError("vector votes need the intrinsics K (S, 3, 3)")
        p = np.asarray(pred_votes, np.float64)
        g = np.asarray(gt, np.float64)
        ang = np.arctan2(g[..., 0] * p[..., 1] - g[..., 1] * p[..., 0], np.sum(g * p, axis=-1))  # (S, K, N)
        K = np.asarray(K, np.float64)
        kc = np.asarray(keypoints_cam, np.float64)
        p_uv = project(np.asarray(points_cam, np.float64), K)  # (S, N, 2)
        k_uv = project(kc, K)  # (S, K, 2)
        dist_px = np.linalg.norm(k_uv[:, :, None, :] - p_uv[:, None, :, :], axis=-1)
        f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])  # (S,)
        lateral = ang * dist_px * (kc[..., 2] / f[:, None])[:, :, None]
        J = np.stack([-g[..., 1], g[..., 0], np.zeros_like(ang)], -1)[..., None, :]  # (S, K, N, 1, 3)
        return Displacements(lateral[..., None], J)

    def outlier_votes(self, rng: np.random.Generator, points_cam: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """A uniformly random direction (S, K, N, 2)."""
        ang = rng.random(distances.shape) * 2.0 * np.pi
        return np.stack([np.cos(ang), np.sin(ang)], -1)

    def network_targets(self, votes: torch.Tensor, inp: SegmentFrame, residual: bool) -> torch.Tensor:
        """Vectors in the frame's image rotation."""
        return votes @ inp.rot2[:, None]

    def network_votes(self, v: torch.Tensor, inp: SegmentFrame, residual: bool) -> torch.Tensor:
        v = v @ inp.rot2.transpose(1, 2)[:, None]
        return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)

    def vote_error(self, pred_votes: np.ndarray, gt: np.ndarray) -> float:
        """Mean angle (degrees) between predicted and GT unit vectors."""
        cos = np.clip((pred_votes * gt).sum(-1), -1.0, 1.0)
        return float(np.degrees(np.mean(np.arccos(cos))))

    def vote_error_parts(self, pred_votes: np.ndarray, gt: np.ndarray) -> VoteErrorParts:
        """Mean angle (degrees) and the voters' mean signed angle (GT -> predicted), in absolute value, averaged."""
        cross = gt[..., 0] * pred_votes[..., 1] - gt[..., 1] * pred_votes[..., 0]
        signed = np.degrees(np.arctan2(cross, (pred_votes * gt).sum(-1)))
        return VoteErrorParts(self.vote_error(pred_votes, gt), float(np.mean(np.abs(signed.mean(axis=2)))))

    def constant_vote(self, train_votes: np.ndarray) -> np.ndarray:
        """The normalised mean direction per keypoint (K, 2)."""
        m = train_votes.mean(axis=(0, 2))
        m /= np.linalg.norm(m, axis=-1, keepdims=True).clip(1e-12)
        return m

    def vote(self, points_cam: np.ndarray, votes: np.ndarray, K: np.ndarray, model_keypoints: np.ndarray,
             voting: VotingConfig, model_points: np.ndarray | None = None) -> VotedKeypoints:
        """RANSAC over pairs of image rays (keygnet.pose.vote_accumulation.vote_vector) -> keypoints (K, 2) pixels."""
        return vote_vector(project(points_cam, K), votes, voting.vector)

    def fit_pose(self, voted: np.ndarray, model_keypoints: np.ndarray, K: np.ndarray,
                 pnp: PnPConfig = PnPConfig()) -> PoseFit:
        """PnP (keygnet.pose.fitting.solve_pnp) on the finite voted pixels (K, 2)."""
        voted = np.asarray(voted, np.float64)
        good = np.all(np.isfinite(voted), axis=1)
        return solve_pnp(model_keypoints[good], voted[good], K, pnp)

    def keypoint_errors(self, voted: np.ndarray, gt_cam: np.ndarray, K: np.ndarray) -> KeypointErrors:
        """Pixel error, and in mm the lateral error at the GT keypoint's depth (the voted pixel's ray point there)."""
        gt_px = project(gt_cam, K)
        err_px = np.linalg.norm(voted - gt_px, axis=-1)
        z = gt_cam[:, 2]
        ray = np.concatenate([voted, np.ones((len(voted), 1))], 1) @ np.linalg.inv(K).T
        err_mm = np.linalg.norm(ray * z[:, None] - gt_cam, axis=-1)
        return KeypointErrors(err_mm, err_px)
