"""Keypoint-voting 6DoF pose estimation with the three anchors' schemes (see docs/pose.md).

Modules, in the order data flows through them:

- `schemes`: the voting schemes, one `Scheme` each (radial, offset, vector) in one registry (`get_scheme`);
- `vote_targets`: the scheme's keypoints (+ centre where the anchor adds it), GT camera-frame keypoints and GT votes;
- `regressor`: the per-point vote network (SISO / MIMO), its training, checkpoints and resume;
- `oracle`: GT votes + distance-dependent noise + outliers, in place of the network;
- `vote_accumulation`: votes -> keypoints: radial shell accumulator + trilateration, offset MeanShift, vector RANSAC;
- `fitting`: Kabsch/Horn and PnP;
- `pnp_batch`: PnP for many segments at once (OpenCV's EPnP start, a batched Levenberg-Marquardt refinement);
- `refine`: pose refinement: the radial robust least squares on all radii, point-to-plane ICP;
- `pipeline`: segments + vote source + voting -> poses, keypoint errors, BOP results CSV.

The main names are importable from here (lazily, so `keygnet.pose.fitting` does not pull in torch).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "kabsch": "fitting", "solve_pnp": "fitting", "PnPConfig": "fitting", "nearest_rotation": "fitting",
    "RigidFit": "fitting", "PoseFit": "fitting",
    "solve_pnp_batch": "pnp_batch", "refine_pnp_lm": "pnp_batch", "PoseFits": "pnp_batch",
    "RadialConfig": "vote_accumulation", "OffsetConfig": "vote_accumulation", "VectorConfig": "vote_accumulation",
    "VotingConfig": "vote_accumulation", "VotedKeypoints": "vote_accumulation", "vote_radial": "vote_accumulation",
    "vote_offset": "vote_accumulation", "vote_vector": "vote_accumulation",
    "Trilateration": "vote_accumulation", "RadialCandidates": "vote_accumulation",
    "ConsistentKeypoints": "vote_accumulation", "MeanShiftModes": "vote_accumulation",
    "Scheme": "schemes", "SCHEMES": "schemes", "get_scheme": "schemes", "register_scheme": "schemes",
    "OracleConfig": "oracle", "OracleVotes": "oracle",
    "RegressorConfig": "regressor", "VoteRegressor": "regressor", "train_regressor": "regressor",
    "dataset_scale": "regressor", "regressor_preset": "regressor", "PRESETS": "regressor",
    "RegressorTrainResult": "regressor",
    "time_to_error": "regressor", "constant_baseline_error": "regressor",
    "scheme_keypoints": "vote_targets", "model_centres": "vote_targets",
    "PipelineConfig": "pipeline", "PoseResults": "pipeline", "estimate_poses": "pipeline",
    "tiebreak_model_points": "pipeline", "icp_model_points": "pipeline",
    "RefineConfig": "refine", "Refined": "refine", "refine_radial_pose": "refine", "icp_point_to_plane": "refine",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
