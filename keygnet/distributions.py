"""Distances between distributions of votes: exact 1-D W1, sliced W1, and KL / JS / CE between soft histograms.

All functions are torch, batched over leading dimensions and differentiable. Samples lie on the last axis
(1-D: (..., N)) or the last two axes (multi-dimensional: (..., N, D)).
"""

from __future__ import annotations

import torch

_EPS = 1e-10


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
    return w1_sorted(torch.sort(a, dim=-1).values, torch.sort(b, dim=-1).values)


def pairwise_w1(x: torch.Tensor) -> torch.Tensor:
    """Exact W1 between every pair of rows: x (..., K, N) -> (..., K, K), zero diagonal, symmetric."""
    s = torch.sort(x, dim=-1).values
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
    """Differentiable histogram (..., bins) of samples x (..., N) on [lo, hi], Gaussian kernel, sums to 1.

    lo and hi broadcast against x's leading dimensions (shape (...) or scalars); the kernel's standard deviation is
    `bandwidth` bin widths.
    """
    lo = torch.as_tensor(lo, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(hi, dtype=x.dtype, device=x.device)
    width = ((hi - lo) / bins).clamp_min(_EPS)
    steps = torch.arange(bins, device=x.device, dtype=x.dtype) + 0.5
    centres = lo.unsqueeze(-1) + width.unsqueeze(-1) * steps  # (..., bins)
    z = (x.unsqueeze(-1) - centres.unsqueeze(-2)) / (bandwidth * width).unsqueeze(-1).unsqueeze(-1)
    w = torch.exp(-0.5 * z * z)  # (..., N, bins)
    h = w.sum(-2)
    return h / h.sum(-1, keepdim=True).clamp_min(_EPS)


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
