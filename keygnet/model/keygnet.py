"""KeyGNet: the DGCNN backbone with an N_K x 3 keypoint head, one network for all objects of a dataset.

Input: a segment's object-frame xyz (mm) divided by ONE dataset-level scale (the largest absolute model-box
coordinate of the dataset, so inputs lie in [-1, 1]; not centred, since where the visible part lies in the object
frame is information), plus its rgb in [0, 1]. Output: N_K keypoints per segment in mm in the object frame.

The head's raw output u (N_K, 3) is mapped to keypoints by the bound (`keypoints_from_raw`):
- "sphere" (default): k = c_o + R_o tanh(|u|) u / |u|, with c_o the centre of object o's model box and R_o =
  bound_radius x its half-diagonal: every keypoint lies strictly inside the ball on which RCVPose's x2 box corners lie
  (for bound_radius 2 and a model whose origin is its box centre). Smooth everywhere, no dead gradient.
- "box": k = c_o + bound_radius x (size_o / 2) * tanh(u), per axis: inside the model box scaled by bound_radius about
  its centre (RCVPose's x2 corners are this box's corners when the model origin is the box centre).
- "none": k = s u, s the dataset scale (the paper taken literally: "normalised keypoints", unbounded).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from .dgcnn import DGCNN, DGCNNConfig

BOUNDS: tuple[str, ...] = ("sphere", "box", "none")


@dataclass
class ObjectFrames:
    """Per-object geometry (mm) used by the bound, the loss units and the read-out, in obj_ids order."""

    obj_ids: list[int]
    centers: np.ndarray  # (O, 3) model-box centres
    half_diagonals: np.ndarray  # (O,) half the model-box diagonal
    diameters: np.ndarray  # (O,) models_info diameters
    max_abs: np.ndarray  # (O,) largest absolute model-box coordinate
    half_sizes: np.ndarray | None = None  # (O, 3) half the model-box size per axis

    @classmethod
    def from_models_info(cls, infos: Mapping[int, object], obj_ids: Sequence[int] | None = None) -> ObjectFrames:
        """From {obj_id: ModelInfo} (keygnet.bop.models), for obj_ids (default: all, sorted)."""
        ids = sorted(int(i) for i in (obj_ids if obj_ids is not None else infos))
        c, h, d, m, hs = [], [], [], [], []
        for i in ids:
            info = infos[i]
            lo, size = np.asarray(info.min_xyz, float), np.asarray(info.size_xyz, float)
            c.append(lo + 0.5 * size)
            hs.append(0.5 * size)
            h.append(0.5 * float(np.linalg.norm(size)))
            d.append(float(info.diameter))
            m.append(float(np.max(np.abs(np.concatenate([lo, lo + size])))))
        return cls(ids, np.array(c).reshape(-1, 3), np.array(h), np.array(d), np.array(m),
                   np.array(hs).reshape(-1, 3))

    def index(self, obj_ids: np.ndarray | Sequence[int]) -> np.ndarray:
        """Row of each object id (S,) in this table; unknown ids raise KeyError."""
        pos = {o: i for i, o in enumerate(self.obj_ids)}
        return np.array([pos[int(o)] for o in np.asarray(obj_ids).reshape(-1)], dtype=np.int64)

    @property
    def dataset_scale(self) -> float:
        """The one input scale (mm): the largest absolute model-box coordinate over all objects."""
        return float(np.max(self.max_abs))

    def to_json(self) -> dict:
        return {"obj_ids": list(self.obj_ids), "centers": self.centers.tolist(),
                "half_diagonals": self.half_diagonals.tolist(), "diameters": self.diameters.tolist(),
                "max_abs": self.max_abs.tolist(),
                "half_sizes": None if self.half_sizes is None else self.half_sizes.tolist()}

    @classmethod
    def from_json(cls, d: Mapping) -> ObjectFrames:
        return cls([int(i) for i in d["obj_ids"]], np.asarray(d["centers"], float).reshape(-1, 3),
                   np.asarray(d["half_diagonals"], float), np.asarray(d["diameters"], float),
                   np.asarray(d["max_abs"], float),
                   None if d.get("half_sizes") is None else np.asarray(d["half_sizes"], float).reshape(-1, 3))

    def bound_scales(self, bound: str, bound_radius: float) -> np.ndarray:
        """(O, 3) mm per-axis scale of the bound: the sphere's radius three times, or the scaled box half-sizes."""
        if bound == "box":
            if self.half_sizes is None:
                raise ValueError("a box bound needs the model-box sizes")
            return bound_radius * self.half_sizes
        return np.repeat((bound_radius * self.half_diagonals)[:, None], 3, axis=1)


def keypoints_from_raw(raw: torch.Tensor, bound: str, centers: torch.Tensor, scales: torch.Tensor,
                       scale: float) -> torch.Tensor:
    """Raw outputs (B, K, 3) -> keypoints (B, K, 3) mm; centers (B, 3) mm, scales (B, 3) mm (ObjectFrames.bound_scales)."""
    if bound == "sphere":
        r = torch.sqrt((raw * raw).sum(-1, keepdim=True) + 1e-12)
        return centers[:, None, :] + scales[:, None, :] * (torch.tanh(r) / r) * raw
    if bound == "box":
        return centers[:, None, :] + scales[:, None, :] * torch.tanh(raw)
    if bound == "none":
        return raw * scale
    raise ValueError(f"unknown bound {bound!r}; expected one of {', '.join(BOUNDS)}")


def raw_from_keypoints(kps: torch.Tensor, bound: str, centers: torch.Tensor, scales: torch.Tensor,
                       scale: float, max_fraction: float = 0.999) -> torch.Tensor:
    """Inverse of keypoints_from_raw (keypoints outside the bound are pulled to max_fraction of it)."""
    if bound == "none":
        return kps / scale
    v = (kps - centers[:, None, :]) / scales[:, None, :]
    if bound == "box":
        return torch.atanh(v.clamp(-max_fraction, max_fraction))
    n = torch.sqrt((v * v).sum(-1, keepdim=True) + 1e-12)
    m = n.clamp(max=max_fraction)
    return v / n * torch.atanh(m)


class KeyGNet(nn.Module):
    """Segments (B, N, 3) mm + rgb (B, N, 3) + object rows (B,) -> keypoints (B, N_K, 3) mm in the object frame."""

    def __init__(self, num_keypoints: int, backbone: DGCNNConfig, frames: ObjectFrames, bound: str = "sphere",
                 bound_radius: float = 2.0, start: np.ndarray | None = None):
        """start (O, N_K, 3) mm, in frames.obj_ids order: optional start keypoints per object; the network then
        predicts a change of them (its raw output is added to the start's raw value, its last layer starts at zero,
        so an untrained network returns the start)."""
        super().__init__()
        if num_keypoints < 3:
            raise ValueError("at least 3 keypoints are needed to recover a pose")
        if bound not in BOUNDS:
            raise ValueError(f"unknown bound {bound!r}; expected one of {', '.join(BOUNDS)}")
        self.num_keypoints = int(num_keypoints)
        self.frames = frames
        self.bound = bound
        self.bound_radius = float(bound_radius)
        self.scale = frames.dataset_scale
        self.net = DGCNN(backbone, 3 * self.num_keypoints)
        self.register_buffer("centers", torch.as_tensor(frames.centers, dtype=torch.float32))
        self.register_buffer("bound_scales", torch.as_tensor(
            frames.bound_scales(bound, self.bound_radius) if bound != "none" else np.ones((len(frames.obj_ids), 3)),
            dtype=torch.float32))
        self.has_start = start is not None
        if start is not None:
            st = torch.as_tensor(np.asarray(start, dtype=np.float32))
            if st.shape != (len(frames.obj_ids), self.num_keypoints, 3) or not bool(torch.isfinite(st).all()):
                raise ValueError(f"start keypoints must be finite, ({len(frames.obj_ids)}, {self.num_keypoints}, 3) mm; "
                                 f"got {tuple(st.shape)}")
            self.register_buffer("start_raw", raw_from_keypoints(st, bound, self.centers, self.bound_scales,
                                                                 self.scale))
            nn.init.zeros_(self.net.head.weight)
            nn.init.zeros_(self.net.head.bias)

    @property
    def dropout_width(self) -> int:
        return self.net.dropout_width

    def raw(self, points_mm: torch.Tensor, colors: torch.Tensor | None,
            dropout_noise: torch.Tensor | None = None) -> torch.Tensor:
        """The head's raw output (B, N_K, 3) for segments in mm."""
        out = self.net(points_mm / self.scale, colors, dropout_noise)
        return out.view(-1, self.num_keypoints, 3)

    def to_keypoints(self, raw: torch.Tensor, obj_rows: torch.Tensor) -> torch.Tensor:
        """Raw outputs (B, N_K, 3) of segments of objects at rows obj_rows (B,) -> keypoints (B, N_K, 3) mm."""
        if self.has_start:
            raw = raw + self.start_raw[obj_rows]
        return keypoints_from_raw(raw, self.bound, self.centers[obj_rows], self.bound_scales[obj_rows], self.scale)

    def forward(self, points_mm: torch.Tensor, colors: torch.Tensor | None, obj_rows: torch.Tensor,
                dropout_noise: torch.Tensor | None = None) -> torch.Tensor:
        return self.to_keypoints(self.raw(points_mm, colors, dropout_noise), obj_rows)
