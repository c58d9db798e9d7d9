"""The voting scheme as one type: everything the pose estimator does differently per scheme.

A `Scheme` says what a vote is (its dimension, the GT vote of a camera-frame point for a keypoint, the oracle's
vote for a displaced keypoint and its random outlier vote), how the regressor sees it (the target in the
network's frame and back), how votes become keypoints (voting) and keypoints a pose (fitting), and how errors are
measured (vote error and its unit, keypoint error). Shapes: points (S, N, 3) mm camera frame, keypoints (S, K, 3)
mm camera frame, intrinsics K (S, 3, 3); votes (S, K, N) when `vote_dim` is 1, else (S, K, N, vote_dim).

Schemes are registered once (`keygnet.pose.schemes.register_scheme`) and looked up by name (`get_scheme`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple, Protocol

import numpy as np
import torch

from ..fitting import PnPConfig, PoseFit, kabsch
from ..refine import RefineConfig, Refined
from ..vote_accumulation import VotedKeypoints, VotingConfig


class Displacements(NamedTuple):
    """Vote errors seen as keypoint displacements (Scheme.displacement_residuals).

    residuals: (S, K, N, C) mm, what each vote says the keypoint's displacement is along C directions
    jacobian: (S, K, N, C, 3) those directions: residual_i = jacobian_i @ e_i to first order, e_i (3,) mm camera frame
    """

    residuals: np.ndarray
    jacobian: np.ndarray


class VoteErrorParts(NamedTuple):
    """A vote error and the part of it shared by a segment's voters, both in the scheme's `error_unit`.

    total: the mean per-voter error (as Scheme.vote_error)
    shared: per segment and keypoint, the size of the voters' mean error (offset: the norm of the mean error vector;
    radial: |mean radius error|; vector: |mean signed angle| between predicted and GT directions), averaged. When
    the errors are common to all voters, shared = total and voting averages nothing out; when they are independent,
    shared is ~ total / sqrt(N).
    """

    total: float
    shared: float


class KeypointErrors(NamedTuple):
    """Per-keypoint errors of voted keypoints: mm (K,) and pixels (K,) (NaN where the scheme votes in 3D)."""

    mm: np.ndarray
    px: np.ndarray


class SegmentFrame(Protocol):
    """What a scheme needs of the regressor's inputs (keygnet.pose.regressor.Inputs) to move votes into its frame:
    rel = p - c (B, N, 3) mm camera frame, frame F (B, 3, 3) (columns: its axes in camera coordinates), rot2 (B, 2, 2)
    the image-plane rotation of the frame's first axis."""

    rel: torch.Tensor
    frame: torch.Tensor
    rot2: torch.Tensor


class Scheme(ABC):
    """One voting scheme (its anchor's way of voting). Subclasses set the class attributes and the abstract methods.

    Attributes:
        name: registry key (the `vote_type` keypoint files name for it).
        vote_type: the KeyGNet vote statistic (keygnet.vote_fields.VOTE_TYPES) its keypoints are learned with, or None.
        anchor: the method it follows (RCVPose, PVN3D, PVNet).
        vote_dim: numbers per vote; 1 means scalar votes (S, K, N).
        voted_dim: coordinates of a voted keypoint: 3 (camera mm) or 2 (pixels).
        adds_centre: the anchor appends the object's bbox centre to its keypoints.
        num_keypoints: the anchor's keypoint count before the centre.
        heuristic: the anchor's keypoint heuristic (keygnet.keypoints.heuristics method name).
        error_unit: unit of `vote_error` ("mm" or "deg").
        standardise_targets: the regressor standardises its targets (False: regressed raw, e.g. unit vectors).
        uses_model_points: voting takes the object's model points (the radial mirror tie-break).
        target_error: the validation vote error (`error_unit`) whose training time the benchmark reports, unless
            the benchmark preset names its own.
    """

    name: str
    vote_type: str | None = None
    anchor: str = ""
    vote_dim: int = 3
    voted_dim: int = 3
    adds_centre: bool = False
    num_keypoints: int = 8
    heuristic: str = "fps"
    error_unit: str = "mm"
    standardise_targets: bool = True
    uses_model_points: bool = False
    target_error: float = 45.0  # validation vote error (error_unit) whose training time the benchmark reports

    def __repr__(self) -> str:
        return f"<scheme {self.name}>"

    # ---------------------------------------------------------------------------------------------- votes

    def vote_shape(self, S: int, K: int, N: int) -> tuple[int, ...]:
        """Shape of the votes of S segments, K keypoints, N points."""
        return (S, K, N) if self.vote_dim == 1 else (S, K, N, self.vote_dim)

    @abstractmethod
    def gt_votes_torch(self, points_cam: torch.Tensor, keypoints_cam: torch.Tensor,
                       K: torch.Tensor | None = None) -> torch.Tensor:
        """GT votes of points (B, N, 3) for keypoints (B, K, 3), both camera mm; K (B, 3, 3) (any dtype/device)."""

    def gt_votes(self, points_cam: np.ndarray, keypoints_cam: np.ndarray, K: np.ndarray | None = None) -> np.ndarray:
        """gt_votes_torch in float64 numpy."""
        p = torch.as_tensor(np.asarray(points_cam, np.float64))
        k = torch.as_tensor(np.asarray(keypoints_cam, np.float64))
        Kt = None if K is None else torch.as_tensor(np.asarray(K, np.float64))
        return self.gt_votes_torch(p, k, Kt).numpy()

    @abstractmethod
    def displaced_votes(self, points_cam: np.ndarray, keypoints_disp: np.ndarray, K: np.ndarray | None) -> np.ndarray:
        """Oracle: votes of points (S, N, 3) for per-vote displaced keypoints (S, K, N, 3), camera mm."""

    @abstractmethod
    def outlier_votes(self, rng: np.random.Generator, points_cam: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """Oracle: random votes (shape of the votes) for points (S, N, 3) mm, voter-keypoint distances (S, K, N) mm."""

    # ------------------------------------------------------------------------------------ regressor targets

    def network_targets(self, votes: torch.Tensor, inp: SegmentFrame, residual: bool) -> torch.Tensor:
        """GT votes (B, K, N[, D]) -> the regressor's unstandardised targets (B, K, N[, D]) in the segment's frame."""
        return votes

    def network_votes(self, v: torch.Tensor, inp: SegmentFrame, residual: bool) -> torch.Tensor:
        """Inverse of network_targets: (B, K, N, D) destandardised outputs -> votes (B, K, N[, D])."""
        return v[..., 0] if self.vote_dim == 1 else v

    def vote_error(self, pred_votes: np.ndarray, gt: np.ndarray) -> float:
        """Mean vote error in `error_unit` (default: Euclidean, |difference| for scalar votes)."""
        if self.vote_dim == 1:
            return float(np.mean(np.abs(pred_votes - gt)))
        return float(np.mean(np.linalg.norm(pred_votes - gt, axis=-1)))

    def vote_error_parts(self, pred_votes: np.ndarray, gt: np.ndarray) -> VoteErrorParts:
        """The vote error of predicted votes (S, K, N[, D]) against GT votes and its part shared by each segment's
        voters (VoteErrorParts; default: Euclidean / absolute differences, the mean over axis 2 = the voters)."""
        e = pred_votes - gt
        if self.vote_dim == 1:
            return VoteErrorParts(float(np.mean(np.abs(e))), float(np.mean(np.abs(e.mean(axis=2)))))
        return VoteErrorParts(float(np.mean(np.linalg.norm(e, axis=-1))),
                              float(np.mean(np.linalg.norm(e.mean(axis=2), axis=-1))))

    def displacement_residuals(self, pred_votes: np.ndarray, gt: np.ndarray, points_cam: np.ndarray,
                               keypoints_cam: np.ndarray, K: np.ndarray | None) -> Displacements:
        """The vote errors as displacements of the keypoint, in the oracle's noise model (keygnet.pose.oracle: voter
        i votes exactly for k + e_i, e_i ~ N(0, sigma_i^2 I_3)): residuals r_i = J_i e_i to first order, with the
        observation Jacobian J_i (Displacements). Default (the vote is the offset itself): r = pred - gt, J = I.
        pred / gt votes (S, K, N[, D]); points (S, N, 3), keypoints (S, K, 3) camera mm."""
        e = np.asarray(pred_votes, np.float64) - np.asarray(gt, np.float64)
        if self.vote_dim != 3:
            raise NotImplementedError(f"scheme {self.name!r}: no displacement model for {self.vote_dim}-D votes")
        return Displacements(e, np.broadcast_to(np.eye(3), (*e.shape, 3)))

    def constant_vote(self, train_votes: np.ndarray) -> np.ndarray:
        """The best constant vote per keypoint (K[, D]) of training votes (S, K, N[, D]): the median."""
        return np.median(train_votes, axis=(0, 2))

    # ------------------------------------------------------------------------------------- voting, pose

    @abstractmethod
    def vote(self, points_cam: np.ndarray, votes: np.ndarray, K: np.ndarray, model_keypoints: np.ndarray,
             voting: VotingConfig, model_points: np.ndarray | None = None) -> VotedKeypoints:
        """Voted keypoints (K, voted_dim) of one segment: points (N, 3) camera mm, votes (K, N[, D]), K (3, 3),
        model keypoints (K, 3) model mm, model points (V, 3) model mm (only when uses_model_points)."""

    def fit_pose(self, voted: np.ndarray, model_keypoints: np.ndarray, K: np.ndarray,
                 pnp: PnPConfig = PnPConfig()) -> PoseFit:
        """Pose from voted keypoints (K, 3) camera mm and model keypoints (K, 3) mm: Kabsch on the finite ones."""
        voted = np.asarray(voted, np.float64)
        good = np.all(np.isfinite(voted), axis=1)
        if good.sum() < 3:
            return PoseFit(np.eye(3), np.zeros(3), False)
        R, t = kabsch(model_keypoints[good], voted[good])
        return PoseFit(R, t, True)

    def refine_pose(self, points_cam: np.ndarray, votes: np.ndarray, model_keypoints: np.ndarray, R: np.ndarray,
                    t: np.ndarray, config: RefineConfig = RefineConfig()) -> Refined | None:
        """The scheme's own refinement of the fitted pose R (3, 3), t (3,) mm from its votes (K, N[, D]) of the
        points (N, 3) camera mm and the model keypoints (K, 3) mm, or None (the default: the fitted pose stands).
        Point-to-plane ICP is not a scheme's: the pipeline runs it after this for any scheme."""
        return None

    def keypoint_errors(self, voted: np.ndarray, gt_cam: np.ndarray, K: np.ndarray) -> KeypointErrors:
        """Per-keypoint errors of voted keypoints (K, voted_dim) against the GT-posed ones (K, 3) camera mm."""
        return KeypointErrors(np.linalg.norm(voted - gt_cam, axis=-1), np.full(len(voted), np.nan))
