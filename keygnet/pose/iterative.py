"""Iterative refinement by a refiner network: votes predicted in the frame of a first pose estimate, voted again.

A refiner is a vote regressor with `frame="pose"` (keygnet.pose.regressor): it sees each segment in the axes of a
pose hypothesis and predicts its votes there, trained on GT rotations perturbed by `pose_noise_deg`. A first
estimate (any vote source) gives the hypothesis; the refiner's votes are voted and fitted by the same scheme
(`estimate_poses`), and the result can be fed back (`iterations`). The estimate stays keypoint voting: only the
frame the network predicts in changes, so the keypoint set still decides how far the votes travel.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..segments import SegmentSet
from .pipeline import PipelineConfig, PoseResults, estimate_poses


class HypothesisVotes:
    """A refiner as a VoteSource: its votes in the frames of given pose hypotheses (S, 3, 3) model -> camera."""

    def __init__(self, refiner: Any, rotations: np.ndarray):
        if refiner.config.frame != "pose":
            raise ValueError(f"a refiner has frame 'pose'; this regressor's frame is {refiner.config.frame!r}")
        self.refiner = refiner
        self.rotations = np.asarray(rotations, np.float64)
        self.scheme = refiner.scheme

    def predict(self, segments: SegmentSet, keypoints: Mapping[int, np.ndarray] | None = None) -> np.ndarray:
        """Votes (S, K, N[, D]) of the refiner in each segment's hypothesis frame (camera frame out)."""
        return self.refiner.predict(segments, keypoints, frames=self.rotations)


def refine_poses(segments: SegmentSet, keypoints: Mapping[int, np.ndarray], refiner: Any, first: PoseResults,
                 config: PipelineConfig = PipelineConfig(), model_points: Mapping[int, np.ndarray] | None = None,
                 iterations: int = 2) -> PoseResults:
    """Poses after `iterations` refiner passes started from `first` (a PoseResults of the same segments, in order).

    A segment without a first pose starts from the identity rotation. Each pass votes the refiner's votes in the
    previous pass' rotations with `estimate_poses` (same config, model points); keypoint errors and times are those
    of the last pass (predict and vote times summed over the passes and the first estimate).
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1; got {iterations}")
    if len(first) != len(segments) or not np.array_equal(first.gt_ids, segments.gt_ids):
        raise ValueError("first must hold the poses of the same segments, in the same order")
    cur = first
    predict_s, vote_s = first.predict_s.copy(), first.vote_s.copy()
    for _ in range(int(iterations)):
        R = np.where(cur.ok[:, None, None], cur.R, np.eye(3)[None])
        cur = estimate_poses(segments, keypoints, HypothesisVotes(refiner, R), config, model_points=model_points)
        predict_s += cur.predict_s
        vote_s += cur.vote_s
    cur.predict_s, cur.vote_s = predict_s, vote_s
    cur.meta["refiner_iterations"] = int(iterations)
    return cur
