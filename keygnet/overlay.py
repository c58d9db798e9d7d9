"""Image overlays (numpy + OpenCV, uint8 RGB): visible masks, projected model points and poses, keypoints."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .geometry import project, transform_points

#: Distinct colours (RGB) for instances.
PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
                    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [170, 110, 40]],
                   dtype=np.uint8)


def overlay_masks(rgb: np.ndarray, masks: Sequence[np.ndarray], alpha: float = 0.5,
                  colors: np.ndarray | None = None, outline: bool = True) -> np.ndarray:
    """Blend binary masks (H, W) onto an RGB image (H, W, 3) uint8, one colour each, with outlines."""
    out = rgb.astype(np.float32).copy()
    colors = PALETTE if colors is None else colors
    for i, m in enumerate(masks):
        c = colors[i % len(colors)].astype(np.float32)
        out[m] = (1 - alpha) * out[m] + alpha * c
    out = out.clip(0, 255).astype(np.uint8)
    if outline:
        for i, m in enumerate(masks):
            contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, contours, -1, tuple(int(v) for v in colors[i % len(colors)]), 1)
    return out


def draw_points(rgb: np.ndarray, uv: np.ndarray, color: Sequence[int], radius: int = 1) -> np.ndarray:
    """Draw pixel positions uv (M, 2) as filled dots on a copy of an RGB image (H, W, 3) uint8."""
    out = np.ascontiguousarray(rgb.copy())
    h, w = out.shape[:2]
    col = tuple(int(c) for c in color)
    for u, v in np.round(uv).astype(int):
        if 0 <= u < w and 0 <= v < h:
            cv2.circle(out, (int(u), int(v)), radius, col, -1, lineType=cv2.LINE_AA)
    return out


def draw_pose(rgb: np.ndarray, model_points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
              color: Sequence[int], radius: int = 1) -> np.ndarray:
    """Project model points (M, 3) mm under pose (R, t mm) with K and draw them on a copy of rgb."""
    uv = project(transform_points(model_points, R, t), K)
    return draw_points(rgb, uv, color, radius)


def draw_keypoints(rgb: np.ndarray, keypoints: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                   color: Sequence[int], marker: int = cv2.MARKER_CROSS, size: int = 10) -> np.ndarray:
    """Project keypoints (K, 3) mm under pose (R, t) with K and draw them as markers on a copy of rgb."""
    out = np.ascontiguousarray(rgb.copy())
    uv = project(transform_points(keypoints, R, t), K)
    for u, v in np.round(uv).astype(int):
        cv2.drawMarker(out, (int(u), int(v)), tuple(int(c) for c in color), marker, size, 2)
    return out
