"""Distances between distributions of votes: exact 1-D W1, sliced W1, and KL / JS / CE between soft histograms.

All functions are torch, batched over leading dimensions and differentiable. Samples lie on the last axis
(1-D: (..., N)) or the last two axes (multi-dimensional: (..., N, D)).
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-10


def _argsort_f32(a: np.ndarray) -> np.ndarray:
    """argsort along the last axis of a float32 array via one uint64 sort of (order-preserving bits, index) keys
    (numpy's vectorised integer sort is much faster than torch's CPU sort; ties keep index order)."""
    u = np.ascontiguousarray(a).view(np.uint32).astype(np.uint64)
    key = np.where(u >> np.uint64(31), ~u & np.uint64(0xFFFFFFFF), u | np.uint64(0x80000000))
    key = (key << np.uint64(32)) | np.arange(a.shape[-1], dtype=np.uint64)
    return (np.sort(key, axis=-1) & np.uint64(0xFFFFFFFF)).astype(np.int64)


def sort_samples(x: torch.Tensor) -> torch.Tensor:
    """Sorted along the last axis, differentiable like torch.sort(x).values; on the CPU sorted by numpy (faster)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or x.shape[-1] < 2:
        return torch.sort(x, dim=-1).values
    a = x.detach().numpy()
    if not x.requires_grad:
        return torch.from_numpy(np.sort(a, axis=-1))
    idx = _argsort_f32(a) if x.dtype == torch.float32 else np.argsort(a, axis=-1, kind="stable")
    return torch.gather(x, -1, torch.from_numpy(idx))


def _quantile_grid(n: int, m: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Widths and sample indices of the common refinement of the quantile steps of n and m samples."""
    levels = torch.cat([torch.arange(1, n + 1, device=device, dtype=torch.float64) / n,
                        torch.arange(1, m + 1, device=device, dtype=torch.float64) / m])
    levels, _ = torch.sort(levels)
    lower = torch.cat([torch.zeros(1, device=device, dtype=torch.float64), levels[:-1]])
    widths = levels - lower
    mid = 0.5 * (levels + lower)
    ia = torch.clamp(torch.floor(mid * n).long(), max=n - 1)
    ib = torch.clamp(torch.floor(mid * m).long(), max=m - 1)
    return widths, ia, ib


def w1_sorted(a_sorted: torch.Tensor, b_sorted: torch.Tensor) -> torch.Tensor:
    """Exact W1 between empirical 1-D distributions given sorted samples (..., N) and (..., M) -> (...)."""
    n, m = a_sorted.shape[-1], b_sorted.shape[-1]
    if n == 0 or m == 0:
        raise ValueError("W1 needs at least one sample on each side")
    if n == m:
        return (a_sorted - b_sorted).abs().mean(-1)
    widths, ia, ib = _quantile_grid(n, m, a_sorted.device)
    diff = (a_sorted[..., ia] - b_sorted[..., ib]).abs()
    return (diff * widths.to(diff.dtype)).sum(-1)


def w1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact 1-D Wasserstein-1 distance between samples a (..., N) and b (..., M) -> (...), same units."""
    return w1_sorted(sort_samples(a), sort_samples(b))


def pairwise_w1(x: torch.Tensor) -> torch.Tensor:
    """Exact W1 between every pair of rows: x (..., K, N) -> (..., K, K), zero diagonal, symmetric."""
    s = sort_samples(x)
    return (s.unsqueeze(-2) - s.unsqueeze(-3)).abs().mean(-1)


def random_directions(num: int, dim: int, generator: torch.Generator | None = None,
                      device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """num unit vectors (num, dim) uniform on the sphere, from a seeded generator."""
    g = torch.randn(num, dim, generator=generator, dtype=torch.float64)
    g = g / g.norm(dim=1, keepdim=True).clamp_min(_EPS)
    return g.to(device=device, dtype=dtype)


def sliced_w1(a: torch.Tensor, b: torch.Tensor, num_projections: int = 64,
              generator: torch.Generator | None = None, directions: torch.Tensor | None = None) -> torch.Tensor:
    """Sliced W1 between point samples a (..., N, D) and b (..., M, D): mean exact W1 over projections -> (...)."""
    if directions is None:
        directions = random_directions(num_projections, a.shape[-1], generator, a.device, a.dtype)
    pa = torch.matmul(a, directions.T).transpose(-1, -2)  # (..., P, N)
    pb = torch.matmul(b, directions.T).transpose(-1, -2)
    return w1(pa, pb).mean(-1)


def pairwise_sliced_w1(x: torch.Tensor, num_projections: int = 64, generator: torch.Generator | None = None,
                       directions: torch.Tensor | None = None) -> torch.Tensor:
    """Sliced W1 between every pair of keypoints' vote clouds: x (..., K, N, D) -> (..., K, K)."""
    if directions is None:
        directions = random_directions(num_projections, x.shape[-1], generator, x.device, x.dtype)
    proj = torch.matmul(x, directions.T).movedim(-1, -3)  # (..., P, K, N)
    return pairwise_w1(proj).mean(-3)


def soft_histogram(x: torch.Tensor, bins: int, lo: torch.Tensor | float, hi: torch.Tensor | float,
                   bandwidth: float = 1.0) -> torch.Tensor:
    """Differentiable histogram (..., bins) of samples x (..., N) on [lo, hi], sums to 1.

    Each sample spreads a unit mass over the bins with weights softmax(-z^2 / 2), z its distance to the bin centres
    in units of `bandwidth` bin widths (a Gaussian soft assignment): as bandwidth -> 0 this is the hard histogram
    (samples outside [lo, hi] land in the end bins), larger bandwidths smooth it. lo and hi broadcast against x's
    leading dimensions (shape (...) or scalars).
    """
    lo = torch.as_tensor(lo, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(hi, dtype=x.dtype, device=x.device)
    width = ((hi - lo) / bins).clamp_min(_EPS)
    steps = torch.arange(bins, device=x.device, dtype=x.dtype) + 0.5
    centres = lo.unsqueeze(-1) + width.unsqueeze(-1) * steps  # (..., bins)
    z = (x.unsqueeze(-1) - centres.unsqueeze(-2)) / (bandwidth * width).unsqueeze(-1).unsqueeze(-1)
    w = torch.softmax(-0.5 * z * z, dim=-1)  # (..., N, bins), each sample sums to 1
    return w.mean(-2)


def kl_divergence(p: torch.Tensor, q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """KL(p || q) in nats between histograms (..., bins) -> (...)."""
    p = p + eps
    q = q + eps
    return (p * (torch.log(p) - torch.log(q))).sum(-1)


def js_divergence(p: torch.Tensor, q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Jensen-Shannon divergence in nats between histograms (..., bins) -> (...), in [0, ln 2]."""
    m = 0.5 * (p + q)
    return 0.5 * kl_divergence(p, m, eps) + 0.5 * kl_divergence(q, m, eps)


def cross_entropy(p: torch.Tensor, q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Cross-entropy H(p, q) = -sum p log q in nats between histograms (..., bins) -> (...)."""
    return -(p * torch.log(q + eps)).sum(-1)


DIVERGENCES = {"kl": kl_divergence, "js": js_divergence, "ce": cross_entropy}
METRICS: tuple[str, ...] = ("w1", "kl", "js", "ce")


def pairwise_distance(x: torch.Tensor, metric: str = "w1", bins: int = 32, bandwidth: float = 1.0) -> torch.Tensor:
    """Distance between the 1-D vote distributions of every pair of keypoints: x (..., K, N) -> (..., K, K).

    metric "w1" is the exact Wasserstein-1 (units of x); "kl", "js", "ce" compare soft histograms on the common
    range of the K rows (per leading index, range detached from the graph).
    """
    if metric == "w1":
        return pairwise_w1(x)
    if metric not in DIVERGENCES:
        raise ValueError(f"unknown metric {metric!r}; expected one of {', '.join(METRICS)}")
    lo = x.detach().amin(dim=(-2, -1))
    hi = x.detach().amax(dim=(-2, -1))
    pad = 0.05 * (hi - lo) + 1e-6
    h = soft_histogram(x, bins, (lo - pad).unsqueeze(-1), (hi + pad).unsqueeze(-1), bandwidth)  # (..., K, bins)
    return DIVERGENCES[metric](h.unsqueeze(-2), h.unsqueeze(-3))


def mean_offdiagonal(d: torch.Tensor) -> torch.Tensor:
    """Mean over the K(K-1) off-diagonal entries of pairwise matrices (..., K, K) -> (...); needs K >= 2."""
    k = d.shape[-1]
    if k < 2 or d.shape[-2] != k:
        raise ValueError(f"need square pairwise matrices with K >= 2, got {tuple(d.shape[-2:])}")
    eye = torch.eye(k, dtype=torch.bool, device=d.device)
    return d.masked_fill(eye, 0).sum((-2, -1)) / (k * (k - 1))


def mean_pairwise_distance(x: torch.Tensor, metric: str = "w1", bins: int = 32, bandwidth: float = 1.0) -> torch.Tensor:
    """Mean distance over all ordered pairs i != j of the K rows' distributions: x (..., K, N) -> (...).

    For the symmetric metrics (w1, js) this is the mean over the K(K-1)/2 unordered pairs; for kl and ce both
    directions are averaged.
    """
    return mean_offdiagonal(pairwise_distance(x, metric, bins, bandwidth))
