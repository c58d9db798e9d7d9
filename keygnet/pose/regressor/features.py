"""The regressor's input features: segment frames (camera / normal / pca), point normals, per-point and per-segment
inputs (`network_inputs` -> `Inputs`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .config import RegressorConfig


class Inputs(NamedTuple):
    """Network inputs of a batch: per-point features x (B, N, C), p - c (B, N, 3) mm (camera frame), per-segment
    features (B, 3 or 6), the segment frame F (B, 3, 3) (columns: its axes in camera coordinates) and the image-plane
    rotation (B, 2, 2) of its first axis."""

    x: torch.Tensor
    rel: torch.Tensor
    centroid: torch.Tensor
    frame: torch.Tensor
    rot2: torch.Tensor


def segment_frames(rel: torch.Tensor, normals: torch.Tensor | None, mode: str) -> torch.Tensor:
    """Per-segment frames F (B, 3, 3), columns e1, e2, e3 in camera coordinates, from centred points (B, N, 3) and
    normals (B, N, >= 3): camera = identity; normal: e3 = the mean normal (towards the camera), e1 = the camera x axis
    made orthogonal to it; pca: e3 as normal, e1 = the main axis of the points projected onto the plane normal to
    e3, its sign making the third moment along it positive. e2 = e3 x e1 (right-handed)."""
    B = rel.shape[0]
    eye = torch.eye(3, dtype=rel.dtype, device=rel.device).expand(B, 3, 3)
    if mode == "camera":
        return eye
    if normals is not None:
        e3 = normals[..., :3].mean(1)
    else:  # no normals: towards the camera from the centroid
        e3 = -(rel.mean(1) + 1.0)
    e3 = e3 / e3.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    if mode == "normal":
        a = eye[:, :, 0]
    else:
        q = rel - (rel * e3[:, None]).sum(-1, keepdim=True) * e3[:, None]  # projected onto the plane
        cov = q.transpose(1, 2) @ q / rel.shape[1]
        _, vecs = torch.linalg.eigh(cov.double())
        a = vecs[..., 2].to(rel.dtype)  # the largest
        sgn = torch.sign(((q * a[:, None]).sum(-1) ** 3).sum(-1))
        a = a * torch.where(sgn == 0, torch.ones_like(sgn), sgn)[:, None]
    e1 = a - (a * e3).sum(-1, keepdim=True) * e3
    e1 = e1 / e1.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    e2 = torch.cross(e3, e1, dim=-1)
    return torch.stack([e1, e2, e3], -1)


def image_rotations(frame: torch.Tensor) -> torch.Tensor:
    """2D rotations (B, 2, 2) by the image-plane angle of each frame's first axis (identity for the camera frame)."""
    e = frame[:, :2, 0]
    e = e / e.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    c, s = e[:, 0], e[:, 1]
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


@torch.no_grad()
def segment_normals(points: torch.Tensor, k: int = 16, chunk: int = 256) -> torch.Tensor:
    """Per-point unit normals and curvature (S, N, 4) of camera-frame segments (S, N, 3) mm: the smallest principal
    axis of each point's k nearest neighbours (itself included; a KD-tree per segment), oriented towards the camera
    (n . p < 0), and the surface variation l0 / (l0 + l1 + l2) (0 on a plane)."""
    from scipy.spatial import cKDTree

    S, N, _ = points.shape
    out = torch.zeros(S, N, 4, dtype=points.dtype, device=points.device)
    k = min(k, N)
    pts = points.detach().cpu().numpy().astype(np.float64)
    for s in range(0, S, chunk):
        p = pts[s:s + chunk]
        idx = np.stack([cKDTree(q).query(q, k)[1].reshape(N, k) for q in p])  # (B, N, k)
        nb = p[np.arange(len(p))[:, None, None], idx]  # (B, N, k, 3)
        nb = nb - nb.mean(2, keepdims=True)
        cov = np.matmul(nb.transpose(0, 1, 3, 2), nb) / k  # (B, N, 3, 3)
        evals, evecs = np.linalg.eigh(cov)
        n = evecs[..., 0]
        n = np.where(((n * p).sum(-1, keepdims=True) > 0), -n, n)
        curv = evals[..., 0] / np.clip(evals.sum(-1), 1e-12, None)
        out[s:s + chunk] = torch.as_tensor(np.concatenate([n, curv[..., None]], -1), dtype=points.dtype)
    return out


def network_inputs(points_cam: torch.Tensor, colors: torch.Tensor, config: RegressorConfig,
                   normals: torch.Tensor | None = None, frame: torch.Tensor | None = None) -> Inputs:
    """Inputs from camera-frame points (B, N, 3) mm, colours (B, N, 3) in [0, 1], (use_normals) the
    `segment_normals` (B, N, 4) of the same points and (config.frame "pose") the hypothesis frames (B, 3, 3): the
    columns are a pose hypothesis' object axes in camera coordinates (its rotation matrix)."""
    centre = points_cam.mean(1, keepdim=True)
    rel = points_cam - centre
    if config.use_normals and normals is None:
        raise ValueError("use_normals: pass the segment normals (segment_normals)")
    if config.frame == "pose":
        if frame is None or frame.shape != (points_cam.shape[0], 3, 3):
            raise ValueError("frame 'pose': pass the hypothesis rotations (B, 3, 3)")
        F_ = frame.to(points_cam.dtype)
    else:
        F_ = segment_frames(rel, normals, config.frame)
    parts = [(rel @ F_) / config.scale_mm]  # the points in the segment frame
    if config.use_color:
        parts.append(colors)
    if config.use_rays:
        parts.append(points_cam[..., :2] / points_cam[..., 2:3].clamp_min(1e-6))
    if config.use_normals:
        parts += [normals[..., :3] @ F_, normals[..., 3:]]
    c = centre[:, 0]
    cz = c[:, 2:3].clamp_min(1e-6)
    glob = [c[:, :2] / cz, cz / 1000.0]
    if config.frame != "camera":
        glob.append(F_[:, :, 2])  # the frame's tilt (its normal axis in the camera frame)
    rot2 = image_rotations(F_) if config.frame in ("pca", "pose") else \
        torch.eye(2, dtype=rel.dtype, device=rel.device).expand(rel.shape[0], 2, 2)
    return Inputs(torch.cat(parts, -1), rel, torch.cat(glob, -1), F_, rot2)


def input_channels(config: RegressorConfig) -> int:
    """Per-point input channels: xyz (3) + rgb (3) + ray (2) + normal and curvature (4)."""
    return 3 + (3 if config.use_color else 0) + (2 if config.use_rays else 0) + (4 if config.use_normals else 0)


def segment_channels(config: RegressorConfig) -> int:
    """Per-segment inputs: the centroid's ray and depth (3) + the frame's normal axis (3, frames other than camera)."""
    return 3 + (3 if config.frame != "camera" else 0)

