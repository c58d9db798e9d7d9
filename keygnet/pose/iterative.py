"""Iterative refinement by a refiner network: votes predicted in the frame of a first pose estimate, voted again.

A refiner is a vote regressor with `frame="pose"` (keygnet.pose.regressor): it sees each segment in the axes of a
pose hypothesis and predicts its votes there, trained on GT rotations perturbed by `pose_noise_deg`. A first
estimate (any vote source) gives the hypothesis; the refiner's votes are voted and fitted by the same scheme
(`estimate_poses`), and the result can be fed back (`iterations`). The estimate stays keypoint voting: only the
frame the network predicts in changes, so the keypoint set still decides how far the votes travel.

With `flips`, the first pass starts from four hypotheses per segment, the first rotation and the same turned by
180 degrees about each model axis (a first network's large errors are mostly such flips), and keeps the one whose
posed model fits the segment's points best (`surface_fit`: the mean distance from each segment point to the nearest
posed model point); the further passes refine that one.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..segments import SegmentSet
from .pipeline import PipelineConfig, PoseResults, estimate_poses
from .vote_targets import segment_points_camera

#: the hypotheses of a flip search: identity and 180 degrees about the model's x, y, z axes (model frame, right-applied)
FLIPS = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])])


def surface_fit(points_cam: np.ndarray, model_points: np.ndarray, R: np.ndarray, t: np.ndarray) -> float:
    """Mean distance (mm) from segment points (N, 3) camera mm to the nearest of the model points (V, 3) model mm
    posed by (R, t): small when the posed model lies on the segment."""
    from scipy.spatial import cKDTree

    posed = model_points @ np.asarray(R).T + np.asarray(t)
    d, _ = cKDTree(posed).query(points_cam, k=1)
    return float(np.mean(d))


def _select(results: list[PoseResults], rows: np.ndarray) -> PoseResults:
    """A PoseResults taking segment i from results[rows[i]] (results of the same segments)."""
    import copy

    out = copy.copy(results[0])
    idx = np.arange(len(rows))
    for name in ("R", "t", "ok", "score", "keypoints_voted", "kp_err_mm", "kp_err_px"):
        stacked = np.stack([getattr(r, name) for r in results])
        setattr(out, name, stacked[rows, idx])
    out.predict_s = np.sum([r.predict_s for r in results], axis=0)
    out.vote_s = np.sum([r.vote_s for r in results], axis=0)
    out.meta = dict(results[0].meta)
    return out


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
                 iterations: int = 2, flips: bool = False) -> PoseResults:
    """Poses after `iterations` refiner passes started from `first` (a PoseResults of the same segments, in order).

    A segment without a first pose starts from the identity rotation. Each pass votes the refiner's votes in the
    previous pass' rotations with `estimate_poses` (same config, model points); keypoint errors and times are those
    of the last pass (predict and vote times summed over the passes and the first estimate). flips: the first pass
    tries the four FLIPS of each hypothesis and keeps the best `surface_fit` (model_points {obj_id: (V, 3) mm}
    required; a failed pose never wins). meta["flip"] (S,) records the flip kept.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1; got {iterations}")
    if len(first) != len(segments) or not np.array_equal(first.gt_ids, segments.gt_ids):
        raise ValueError("first must hold the poses of the same segments, in the same order")
    if flips and model_points is None:
        raise ValueError("flips: pass the model points that score the hypotheses' fit")
    cur = first
    predict_s, vote_s = first.predict_s.copy(), first.vote_s.copy()
    kept = np.zeros(len(segments), np.int64)
    for it in range(int(iterations)):
        R = np.where(cur.ok[:, None, None], cur.R, np.eye(3)[None])
        if flips and it == 0:
            tries = [estimate_poses(segments, keypoints, HypothesisVotes(refiner, R @ F), config,
                                    model_points=model_points) for F in FLIPS]
            pts = segment_points_camera(segments)
            fit = np.full((len(FLIPS), len(segments)), np.inf)
            for j, r in enumerate(tries):
                for s in np.flatnonzero(r.ok):
                    fit[j, s] = surface_fit(pts[s], model_points[int(segments.obj_ids[s])], r.R[s], r.t[s])
            kept = np.argmin(fit, axis=0)
            cur = _select(tries, kept)
        else:
            cur = estimate_poses(segments, keypoints, HypothesisVotes(refiner, R), config, model_points=model_points)
        predict_s += cur.predict_s
        vote_s += cur.vote_s
    cur.predict_s, cur.vote_s = predict_s, vote_s
    cur.meta["refiner_iterations"] = int(iterations)
    if flips:
        cur.meta["flip"] = kept
    return cur
