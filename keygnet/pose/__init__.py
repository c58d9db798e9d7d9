"""Keypoint-voting 6DoF pose estimation with the three anchors' schemes (see docs/pose.md).

Modules, in the order data flows through them:

- `targets`: the scheme's keypoints (+ centre where the anchor adds it), GT camera-frame keypoints and GT votes;
- `regressor`: the per-point vote network (SISO / MIMO), its training, checkpoints and resume;
- `oracle`: GT votes + distance-dependent noise + outliers, in place of the network;
- `voting`: radial shell accumulator + trilateration, offset MeanShift, vector RANSAC;
- `fitting`: Kabsch/Horn and PnP;
- `pipeline`: segments + vote source + voting -> poses, keypoint errors, BOP results CSV.

The main names are importable from here (lazily, so `keygnet.pose.fitting` does not pull in torch).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "kabsch": "fitting", "solve_pnp": "fitting", "PnPConfig": "fitting", "nearest_rotation": "fitting",
    "RadialConfig": "voting", "OffsetConfig": "voting", "VectorConfig": "voting", "VotingConfig": "voting",
    "VotedKeypoints": "voting", "vote_radial": "voting", "vote_offset": "voting", "vote_vector": "voting",
    "OracleConfig": "oracle", "OracleVotes": "oracle",
    "RegressorConfig": "regressor", "VoteRegressor": "regressor", "train_regressor": "regressor",
    "dataset_scale": "regressor", "regressor_preset": "regressor", "PRESETS": "regressor", "TrainResult": "regressor",
    "time_to_error": "regressor", "constant_baseline_error": "regressor",
    "scheme_keypoints": "targets", "model_centres": "targets",
    "PipelineConfig": "pipeline", "PoseResults": "pipeline", "estimate_poses": "pipeline",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
