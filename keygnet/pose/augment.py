"""Training-time augmentation of camera-frame segments that keeps the vote targets consistent.

The targets are computed after the augmentation from the augmented points and GT keypoints, so any rigid motion
applied to both is consistent by construction. The one used here is a *roll about the camera's optical axis*
(a rotation of the whole segment and its keypoints about the camera z axis, through the camera centre): it is
the same scene seen by a camera rolled about its axis, so visibility, occlusion and the perspective stay physical,
and the three vote types (radius, camera-frame offset, image direction via K) are recomputed exactly. Colour
jitter (a per-sample gain per channel and a brightness offset) changes no target. Point subsets are drawn without
replacement. All randomness comes from a numpy Generator the caller seeds.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class RolledSegment(NamedTuple):
    """A camera-frame segment and its keypoints after a roll about the optical axis.

    points: (B, N, 3) mm, camera frame
    keypoints: (B, K, 3) mm, camera frame
    """

    points: torch.Tensor
    keypoints: torch.Tensor


def roll_matrices(angles: torch.Tensor) -> torch.Tensor:
    """Rotations (B, 3, 3) about the camera z axis by angles (B,) rad (x towards y)."""
    c, s = torch.cos(angles), torch.sin(angles)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def roll_about_optical_axis(points: torch.Tensor, keypoints: torch.Tensor, angles: torch.Tensor) -> RolledSegment:
    """Camera-frame points (B, N, 3) and keypoints (B, K, 3) mm rolled by angles (B,) rad about the camera z axis."""
    R = roll_matrices(angles.to(points.dtype)).transpose(1, 2)  # row vectors: p @ R^T
    return RolledSegment(points @ R, keypoints @ R)


def jitter_colors(colors: torch.Tensor, gain: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Colours (B, N, 3) in [0, 1] times a gain (B, 3) plus an offset (B,), clipped to [0, 1]."""
    return (colors * gain[:, None, :] + offset[:, None, None]).clamp(0.0, 1.0)


def point_subsets(rng: np.random.Generator, batch: int, n: int, p: int) -> np.ndarray:
    """Indices (batch, p) int64: for each row, p distinct points of n, uniformly (p <= n)."""
    if p >= n:
        return np.argsort(rng.random((batch, n)), axis=1)
    return np.argpartition(rng.random((batch, n)), p, axis=1)[:, :p]


def random_rotations(rng: np.random.Generator, batch: int, scale_deg: float) -> np.ndarray:
    """Rotations (batch, 3, 3) float64 about uniformly random axes by angles |N(0, scale_deg)| (clipped to 180°)."""
    axis = rng.normal(size=(batch, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True).clip(1e-12)
    angle = np.radians(np.minimum(np.abs(rng.normal(0.0, scale_deg, batch)), 180.0))
    k = np.zeros((batch, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= k.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3)[None] + s * k + (1 - c) * (k @ k)  # Rodrigues


def sample_augmentation(rng: np.random.Generator, batch: int, roll_deg: float, color_jitter: float,
                        pose_noise_deg: float | None = None) -> dict[str, np.ndarray]:
    """Per-sample augmentation parameters: roll angle (rad), colour gain (3,), brightness offset; float32; with
    pose_noise_deg (a refiner's training), "hypothesis": object-frame rotations (B, 3, 3) that perturb the GT
    rotation (`random_rotations`)."""
    out = {"roll": np.radians(rng.uniform(-roll_deg, roll_deg, batch)).astype(np.float32) if roll_deg > 0
           else np.zeros(batch, np.float32)}
    if color_jitter > 0:
        out["gain"] = (1.0 + rng.uniform(-color_jitter, color_jitter, (batch, 3))).astype(np.float32)
        out["offset"] = rng.uniform(-color_jitter / 2, color_jitter / 2, batch).astype(np.float32)
    if pose_noise_deg is not None:
        out["hypothesis"] = random_rotations(rng, batch, pose_noise_deg).astype(np.float32)
    return out
