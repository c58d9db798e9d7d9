"""Training data of one network on the device (`TrainingData`), its augmented batches (`make_batch`) and the target
standardisation fitted on them (`fit_target_stats`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch

from ...segments import SegmentSet
from ..augment import jitter_colors, point_subsets, roll_about_optical_axis, roll_matrices, sample_augmentation
from ..vote_targets import gt_keypoints_camera, gt_rotations, gt_votes_torch, segment_points_camera
from .config import RegressorConfig
from .features import Inputs, network_inputs, segment_normals
from .network import PointVoteNet


@dataclass
class TrainingData:
    """Training arrays of one network (float32 torch, on the device)."""

    points: torch.Tensor  # (S, N, 3) camera mm
    colors: torch.Tensor  # (S, N, 3)
    keypoints: torch.Tensor  # (S, K, 3) camera mm (GT-posed)
    K: torch.Tensor  # (S, 3, 3)
    obj_index: torch.Tensor  # (S,)
    normals: torch.Tensor | None = None  # (S, N, 4) normal + curvature, camera frame
    rotations: torch.Tensor | None = None  # (S, 3, 3) GT model -> camera rotations (frame "pose" only)


class Batch(NamedTuple):
    """One batch: network inputs, GT votes (B, K, P[, D]) camera frame (mm / unit vectors), object index (B,) long."""

    inputs: Inputs
    votes: torch.Tensor
    obj_index: torch.Tensor


def prepare_data(segments: SegmentSet, keypoints: Mapping[int, np.ndarray], obj_ids: Sequence[int],
                 device: torch.device, config: RegressorConfig) -> TrainingData:
    """The training arrays of segments on a device: camera-frame points, colours, GT-posed keypoints, K, the index of
    each segment's object into obj_ids (the network's objects) and, with use_normals, the point normals."""
    lut = {int(o): i for i, o in enumerate(obj_ids)}
    idx = np.array([lut[int(o)] for o in segments.obj_ids], np.int64)
    f = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=device)  # noqa: E731
    pts = f(segment_points_camera(segments))
    nrm = segment_normals(pts, config.normal_k) if config.use_normals else None
    rot = f(gt_rotations(segments)) if config.frame == "pose" else None
    return TrainingData(pts, f(segments.colors), f(gt_keypoints_camera(segments, keypoints)), f(segments.K),
                        torch.as_tensor(idx, device=device), nrm, rot)


def make_batch(data: TrainingData, rows: np.ndarray, cols: np.ndarray | None, config: RegressorConfig,
               aug: Mapping[str, np.ndarray] | None = None) -> Batch:
    """Inputs, GT votes (B, K, P[, D]) and object index (B,) of segments `rows`, points `cols` (B, P), augmented.

    Frame "pose": the hypothesis is the GT rotation (rolled with the segment) times aug["hypothesis"] (B, 3, 3), an
    object-frame perturbation; without it the GT rotation itself."""
    dev = data.points.device
    r = torch.as_tensor(rows, device=dev)
    hyp = None
    if config.frame == "pose":
        if data.rotations is None:
            raise ValueError("frame 'pose': the training data hold no GT rotations (prepare_data with this config)")
        hyp = data.rotations[r]
        if aug is not None and "hypothesis" in aug:
            hyp = hyp @ torch.as_tensor(aug["hypothesis"], device=dev, dtype=hyp.dtype)
    nrm = None
    if cols is None:
        pts, col = data.points[r], data.colors[r]
        if data.normals is not None:
            nrm = data.normals[r]
    else:
        c = torch.as_tensor(cols, device=dev)
        pts, col = data.points[r[:, None], c], data.colors[r[:, None], c]
        if data.normals is not None:
            nrm = data.normals[r[:, None], c]
    kp = data.keypoints[r]
    if aug is not None:
        if np.any(aug["roll"] != 0):
            roll = torch.as_tensor(aug["roll"], device=dev)
            if nrm is not None:
                n3, _ = roll_about_optical_axis(nrm[..., :3], kp[:, :0], roll)
                nrm = torch.cat([n3, nrm[..., 3:]], -1)
            pts, kp = roll_about_optical_axis(pts, kp, roll)
            if hyp is not None:
                hyp = roll_matrices(roll.to(hyp.dtype)) @ hyp
        if "gain" in aug:
            col = jitter_colors(col, torch.as_tensor(aug["gain"], device=dev), torch.as_tensor(aug["offset"], device=dev))
    with torch.no_grad():
        v = gt_votes_torch(config.scheme, pts, kp, data.K[r])
    return Batch(network_inputs(pts, col, config, nrm, hyp), v, data.obj_index[r])


def pose_noise(config: RegressorConfig) -> float | None:
    """The hypothesis noise (degrees) to sample for a refiner (frame "pose"); None for the other frames."""
    return config.pose_noise_deg if config.frame == "pose" else None


@torch.no_grad()
def fit_target_stats(net: PointVoteNet, data: TrainingData, config: RegressorConfig, max_segments: int = 1024,
                     points: int = 128) -> None:
    """Set net.target_mean / target_std from the (augmented) training targets of each object; vectors stay (0, 1).

    Uses up to max_segments segments per object and `points` points of each, augmented as in training, seeded.
    """
    if not config.scheme_type.standardise_targets:
        return
    rng = np.random.default_rng([config.seed, 7919])
    K, D = config.num_keypoints, config.vote_dim
    oi_all = data.obj_index.cpu().numpy()
    N = data.points.shape[1]
    for o in range(net.num_objects):
        rows = np.flatnonzero(oi_all == o)[:max_segments]
        if rows.size == 0:
            continue
        cols = point_subsets(rng, len(rows), N, min(points, N))
        aug = sample_augmentation(rng, len(rows), config.augment_roll_deg, 0.0, pose_noise(config))
        inp, v, _ = make_batch(data, rows, cols, config, aug)
        y = net.raw_targets(v, inp).reshape(-1, K, D)
        mean = y.mean(0)  # (K, D)
        if config.target_norm == "scale":
            std = torch.full((K,), config.scale_mm, device=y.device)
        else:
            std = ((y - mean) ** 2).mean(dim=(0, 2)).sqrt().clamp_min(1e-3 * config.scale_mm)
        net.target_mean[o] = mean.reshape(-1)
        net.target_std[o] = std

