"""A structured-light depth-sensor model (Kinect v1 / Primesense kind) for synthetic depth images.

`apply_sensor` turns a clean rendered depth image (H, W) mm into what such a sensor would store:

1. optional lateral jitter: every pixel takes the depth of a neighbour offset by a Gaussian (std `lateral_px`
   pixels, rounded to whole pixels), so silhouettes wobble (off by default);
2. axial noise: Gaussian with std sigma(z) = a + b z^2 (z the depth in mm). The quadratic growth is that of a
   triangulating sensor, whose random depth error grows with z^2 (Khoshelham & Oude Elberink 2012, "Accuracy and
   resolution of Kinect depth data for indoor mapping applications", Sensors 12(2)); the default constants
   (a = 1.5 mm, b = 2.5e-6 / mm: 2.4 mm at 0.6 m, 4.0 mm at 1 m, 5.1 mm at 1.2 m) are a choice of this module,
   in the range reported for a Kinect v1, not a fit;
3. disparity quantisation: the sensor measures disparity in whole steps, so depth takes only the levels
   z_k = 1 / (q k), k = 1, 2, ... (k = round(1 / (q z))); neighbouring levels lie q z^2 apart (q = 2.85e-6 / mm
   by default: 2.85 mm at 1 m; the ~7 cm step at 5 m reported by Khoshelham & Oude Elberink is q = 2.8e-6 / mm).
   q = 0 turns it off;
4. missing depth (stored as 0), decided on the clean depth:
   (a) at depth discontinuities: pixels within `edge_px` pixels of a jump larger than `edge_jump_mm` between
       4-neighbours (or between a pixel with depth and one without), each dropped with probability `edge_drop`;
   (b) on grazing surfaces: where the surface normal (from the clean depth by finite differences over neighbours
       that are not across a jump) makes an angle larger than `grazing_deg` with the viewing ray,
       |n . v| < cos(grazing_deg); always dropped;
   (c) on dark surfaces: RGB luminance (Rec. 601 weights, 0-255) below `dark_threshold`, each dropped with
       probability `dark_drop` (a dark surface returns little of the projected pattern).

Every random choice comes from the Generator passed in, in a fixed order (jitter when on, noise, edge draws, dark
draws, each a full (H, W) field), so the same seed gives the same bytes. Pure numpy, vectorised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Rec. 601 luma weights of R, G, B.
LUMA_WEIGHTS = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class SensorConfig:
    """A depth sensor's noise, quantisation and missing depth (lengths in mm; see the module docstring)."""

    noise_a_mm: float = 1.5  # sigma(z) = a + b z^2: constant part, mm
    noise_b_per_mm: float = 2.5e-6  # quadratic part, 1/mm (sigma(1000 mm) = 1.5 + 2.5 = 4 mm)
    lateral_px: float = 0.0  # std of the lateral jitter, pixels (0: off)
    quant_q_per_mm: float = 2.85e-6  # disparity quantisation: levels 1/(q k), step ~ q z^2, 1/mm (0: off)
    edge_px: int = 2  # pixels within this many pixels of a depth jump may lose their depth (0: off)
    edge_jump_mm: float = 25.0  # a jump between 4-neighbours larger than this is a discontinuity, mm
    edge_drop: float = 0.5  # probability that a pixel near a jump loses its depth
    grazing_deg: float = 75.0  # surfaces seen at more than this angle from their normal lose their depth (90: off)
    dark_threshold: float = 20.0  # luminance (0-255) below which a pixel is dark (0: off)
    dark_drop: float = 0.5  # probability that a dark pixel loses its depth

    def __post_init__(self) -> None:
        from ..validation import check_number

        o = "SensorConfig"
        check_number(o, "noise_a_mm", self.noise_a_mm, 0)
        check_number(o, "noise_b_per_mm", self.noise_b_per_mm, 0)
        check_number(o, "lateral_px", self.lateral_px, 0, 10)
        check_number(o, "quant_q_per_mm", self.quant_q_per_mm, 0, 1e-3)
        check_number(o, "edge_px", self.edge_px, 0, 50, integer=True)
        check_number(o, "edge_jump_mm", self.edge_jump_mm, 0, lo_open=True)
        check_number(o, "edge_drop", self.edge_drop, 0, 1)
        check_number(o, "grazing_deg", self.grazing_deg, 0, 90, lo_open=True)
        check_number(o, "dark_threshold", self.dark_threshold, 0, 255)
        check_number(o, "dark_drop", self.dark_drop, 0, 1)

    def sigma(self, z_mm: np.ndarray | float) -> np.ndarray:
        """Axial noise std (mm) at depth z (mm): a + b z^2."""
        z = np.asarray(z_mm, dtype=np.float64)
        return self.noise_a_mm + self.noise_b_per_mm * z * z

    def quantise(self, z_mm: np.ndarray) -> np.ndarray:
        """Depth (mm) snapped to the nearest disparity level 1 / (q k), k >= 1 (unchanged when q = 0); 0 stays 0."""
        z = np.asarray(z_mm, dtype=np.float64)
        q = self.quant_q_per_mm
        if q <= 0:
            return z.copy()
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.maximum(np.round(1.0 / (q * z)), 1.0)
            out = 1.0 / (q * k)
        return np.where(z > 0, out, 0.0)


def depth_edges(depth_mm: np.ndarray, jump_mm: float, px: int) -> np.ndarray:
    """Pixels (H, W) bool within `px` pixels of a depth discontinuity (0 px: none).

    A discontinuity lies between two 4-neighbours whose depths differ by more than jump_mm, or of which one has
    depth (> 0) and the other not; both pixels of such a pair are at distance 1 from it, so px = 1 marks them and
    each further pixel widens the band by one (a (2 px - 1)-square dilation)."""
    z = np.asarray(depth_mm, dtype=np.float64)
    h, w = z.shape
    near = np.zeros((h, w), dtype=bool)
    if px <= 0:
        return near
    valid = z > 0
    jx = (valid[:, 1:] != valid[:, :-1]) | (valid[:, 1:] & valid[:, :-1] & (np.abs(z[:, 1:] - z[:, :-1]) > jump_mm))
    jy = (valid[1:] != valid[:-1]) | (valid[1:] & valid[:-1] & (np.abs(z[1:] - z[:-1]) > jump_mm))
    near[:, 1:] |= jx
    near[:, :-1] |= jx
    near[1:] |= jy
    near[:-1] |= jy
    for axis in (1, 0):  # a square dilation, separable: px - 1 shifts each way along columns, then rows
        grown = near.copy()
        for step in range(1, px):
            if axis == 1:
                grown[:, step:] |= near[:, :-step]
                grown[:, :-step] |= near[:, step:]
            else:
                grown[step:] |= near[:-step]
                grown[:-step] |= near[step:]
        near = grown
    return near


def _slope(z: np.ndarray, ok: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth slope (H, W) mm per pixel along image axis 0 (rows) or 1 (columns), and where it exists: central
    where both neighbour pairs are usable (ok: (H, W-1) or (H-1, W), the pairs not across a jump), else one-sided."""
    h, w = z.shape
    d = np.diff(z, axis=axis)
    fwd = np.zeros((h, w))
    bwd = np.zeros((h, w))
    f_ok = np.zeros((h, w), dtype=bool)
    b_ok = np.zeros((h, w), dtype=bool)
    if axis == 1:
        fwd[:, :-1], f_ok[:, :-1] = d, ok
        bwd[:, 1:], b_ok[:, 1:] = d, ok
    else:
        fwd[:-1], f_ok[:-1] = d, ok
        bwd[1:], b_ok[1:] = d, ok
    both = f_ok & b_ok
    slope = np.where(both, 0.5 * (fwd + bwd), np.where(f_ok, fwd, bwd))
    return slope, f_ok | b_ok


def view_cosine(depth_mm: np.ndarray, K: np.ndarray, jump_mm: float) -> np.ndarray:
    """|cos| of the angle between the surface normal and the viewing ray (H, W), from the depth's finite
    differences over 4-neighbours not across a jump > jump_mm; NaN where no normal can be formed (no depth, or no
    usable neighbour along a row or a column).

    With P = z r, r = (x, y, 1) the pixel's ray, and z_u, z_v the depth slopes per pixel, the normal dP/du x dP/dv
    is parallel to n = (-fx z_u, -fy z_v, fx z_u x + fy z_v y + z), and n . r = z, so |cos| = z / (|n| |r|)."""
    z = np.asarray(depth_mm, dtype=np.float64)
    h, w = z.shape
    K = np.asarray(K, dtype=np.float64)
    x = ((np.arange(w) + 0.5 - K[0, 2]) / K[0, 0])[None, :]
    y = ((np.arange(h) + 0.5 - K[1, 2]) / K[1, 1])[:, None]
    valid = z > 0
    ok_x = valid[:, 1:] & valid[:, :-1] & (np.abs(z[:, 1:] - z[:, :-1]) <= jump_mm)
    ok_y = valid[1:] & valid[:-1] & (np.abs(z[1:] - z[:-1]) <= jump_mm)
    zu, has_u = _slope(z, ok_x, 1)
    zv, has_v = _slope(z, ok_y, 0)
    gu, gv = K[0, 0] * zu, K[1, 1] * zv
    nz = gu * x + gv * y + z
    norm_n = np.sqrt(gu * gu + gv * gv + nz * nz)
    norm_r = np.sqrt(x * x + y * y + 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = z / (norm_n * norm_r)
    cos[~(valid & has_u & has_v)] = np.nan
    return cos


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma (H, W) in 0-255 of an RGB image (H, W, 3) uint8."""
    return np.asarray(rgb, dtype=np.float32) @ np.asarray(LUMA_WEIGHTS, dtype=np.float32)


def apply_sensor(depth_mm: np.ndarray, rgb: np.ndarray, K: np.ndarray, config: SensorConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """The depth (H, W) float64 mm a sensor would measure of a clean depth image (H, W) mm (0 = no surface).

    rgb: (H, W, 3) uint8, the colour image of the same view (for the dark-surface rule); K: (3, 3) intrinsics.
    Returns 0 where depth is missing. Every random choice comes from rng (see the module docstring)."""
    z = np.asarray(depth_mm, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {z.shape}")
    h, w = z.shape
    if np.shape(rgb) != (h, w, 3):
        raise ValueError(f"rgb must be ({h}, {w}, 3) like the depth, got shape {np.shape(rgb)}")
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    c = config
    # where depth goes missing: decided on the clean depth and colour
    edges = depth_edges(z, c.edge_jump_mm, c.edge_px)
    grazing = np.zeros((h, w), dtype=bool)
    if c.grazing_deg < 90:
        cos = view_cosine(z, K, c.edge_jump_mm)
        grazing = np.nan_to_num(cos, nan=1.0) < math.cos(math.radians(c.grazing_deg))
    dark = luminance(rgb) < c.dark_threshold
    # the measurement
    out = z
    if c.lateral_px > 0:
        dv, du = rng.normal(0.0, c.lateral_px, size=(2, h, w))
        vs, us = np.mgrid[0:h, 0:w]
        src_v = np.clip(vs + np.round(dv).astype(np.int64), 0, h - 1)
        src_u = np.clip(us + np.round(du).astype(np.int64), 0, w - 1)
        out = z[src_v, src_u]
    noise = rng.standard_normal((h, w))
    have = out > 0
    out = np.where(have, out + c.sigma(out) * noise, 0.0)
    out = c.quantise(np.where(out > 0, out, 0.0))
    edge_draw = rng.random((h, w))
    dark_draw = rng.random((h, w))
    drop = (edges & (edge_draw < c.edge_drop)) | grazing | (dark & (dark_draw < c.dark_drop))
    out[drop | ~(out > 0)] = 0.0
    return out
