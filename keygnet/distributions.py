"""Distances between distributions of votes: exact 1-D W1, sliced W1, and KL / JS / CE between soft histograms.

All functions are torch, batched over leading dimensions and differentiable. Samples lie on the last axis
(1-D: (..., N)) or the last two axes (multi-dimensional: (..., N, D)).
"""

from __future__ import annotations

import numpy as np
import torch

from . import jit

_EPS = 1e-10
_prange = range  # numba.prange in the compiled kernels (keygnet.jit.compile_kernel)


def _argsort_f32(a: np.ndarray) -> np.ndarray:
    """argsort along the last axis of a float32 array via one uint64 sort of (order-preserving bits, index) keys
    (numpy's vectorised integer sort is much faster than torch's CPU sort; ties keep index order). The keys are built
    and decoded by numba when installed (one pass each instead of several numpy temporaries)."""
    a = np.ascontiguousarray(a)
    if a.shape[-1] >= 1 << 32:  # pragma: no cover - the index must fit the low 32 bits
        return np.argsort(a, axis=-1, kind="stable")
    if jit.available():
        flat = a.reshape(-1, a.shape[-1])
        keys = np.sort(jit.compile_kernel(_order_keys)(flat), axis=-1)
        return jit.compile_kernel(_key_index)(keys).reshape(a.shape)
    u = a.view(np.uint32).astype(np.uint64)
    key = np.where(u >> np.uint64(31), ~u & np.uint64(0xFFFFFFFF), u | np.uint64(0x80000000))
    key = (key << np.uint64(32)) | np.arange(a.shape[-1], dtype=np.uint64)
    return (np.sort(key, axis=-1) & np.uint64(0xFFFFFFFF)).astype(np.int64)


def _order_keys(a):  # pragma: no cover - compiled by numba (jit.compile_kernel)
    """uint64 keys (R, N) of float32 rows a (R, N): float bits mapped to unsigned order, << 32, | column index."""
    r, n = a.shape
    out = np.empty((r, n), np.uint64)
    bits = a.view(np.uint32)
    for i in _prange(r):
        for m in range(n):
            u = np.uint64(bits[i, m])
            if u >> np.uint64(31):
                u = ~u & np.uint64(0xFFFFFFFF)
            else:
                u = u | np.uint64(0x80000000)
            out[i, m] = (u << np.uint64(32)) | np.uint64(m)
    return out


def _key_index(keys):  # pragma: no cover - compiled by numba (jit.compile_kernel)
    """The column indices (R, N) int64 in the low 32 bits of keys (R, N)."""
    r, n = keys.shape
    out = np.empty((r, n), np.int64)
    for i in _prange(r):
        for m in range(n):
            out[i, m] = np.int64(keys[i, m] & np.uint64(0xFFFFFFFF))
    return out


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


def mean_pair_w1(x: torch.Tensor, return_sorted: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Mean exact W1 over the K(K-1)/2 pairs of rows, equal sample counts: x (..., K, N) -> (...), units of x.

    The same value and gradient as pairwise_w1 then the mean over pairs; on the CPU computed by numba with the
    gradient in closed form (d/dx of the mean of |s_i - s_j| over the sorted rows s is the sum over the other rows of
    sign(s_k - s_j) / (N P), carried back through the sorting permutation), several times faster than autograd.
    return_sorted: also return the rows sorted (..., K, N), detached, for callers that need them too.
    """
    k = x.shape[-2]
    if k < 2:
        raise ValueError(f"need K >= 2 rows to pair, got {k}")
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or x.shape[-1] < 2:
        s = torch.sort(x, dim=-1).values
        i, j = torch.triu_indices(k, k, offset=1, device=x.device)
        value = (s[..., i, :] - s[..., j, :]).abs().mean(-1).mean(-1)
        return (value, s.detach()) if return_sorted else value
    value, s = _MeanPairW1.apply(x)
    return (value, s) if return_sorted else value


class _MeanPairW1(torch.autograd.Function):
    """mean_pair_w1 on the CPU: numpy sort, then value and gradient in one numba pass (_pair_w1_sums)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        a = np.ascontiguousarray(x.detach().numpy())
        lead, (k, n) = a.shape[:-2], a.shape[-2:]
        a3 = a.reshape(-1, k, n)
        idx = _argsort_f32(a3) if a.dtype == np.float32 else np.argsort(a3, axis=-1, kind="stable")
        if jit.available():
            total, signs, srt = jit.compile_kernel(_pair_w1_sums)(a3, idx)
        else:  # pragma: no cover - numba is a dependency
            total, signs, srt = _pair_w1_sums_numpy(a3, idx)
        npairs = k * (k - 1) // 2
        ctx.save_for_backward(torch.from_numpy(signs), torch.from_numpy(idx))
        ctx.shape, ctx.scale = a.shape, 1.0 / (n * npairs)
        sorted_rows = torch.from_numpy(srt.reshape(a.shape))
        ctx.mark_non_differentiable(sorted_rows)
        return torch.from_numpy((total / (n * npairs)).astype(a.dtype).reshape(lead)), sorted_rows

    @staticmethod
    def backward(ctx, grad: torch.Tensor, _grad_sorted: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        signs, idx = (t.numpy() for t in ctx.saved_tensors)
        g = np.ascontiguousarray(grad.numpy(), dtype=signs.dtype).reshape(-1, 1, 1) * ctx.scale
        if jit.available():
            out = jit.compile_kernel(_unsort_scaled)(signs, idx, g.reshape(-1))
        else:  # pragma: no cover - numba is a dependency
            out = np.empty_like(signs)
            np.put_along_axis(out, idx, signs * g, axis=-1)
        return torch.from_numpy(out.reshape(ctx.shape))  # back through the sorting permutation


def _pair_w1_sums(a, idx):  # pragma: no cover - compiled by numba (jit.compile_kernel)
    """For rows a (B, K, N) sorted by idx, s = a sorted: the sum over pairs i < j and ranks m of |s_i[m] - s_j[m]|
    (B,) float64, for each row k and rank m the sum over j != k of sign(s_k[m] - s_j[m]) (B, K, N), and s."""
    b, k, n = a.shape
    total = np.zeros(b)
    signs = np.zeros(a.shape, a.dtype)
    srt = np.empty(a.shape, a.dtype)
    for bb in _prange(b):
        v = np.empty(k, np.float64)
        sg = np.empty(k, np.float64)
        acc = 0.0
        for m in range(n):
            for r in range(k):
                x = a[bb, r, idx[bb, r, m]]
                srt[bb, r, m] = x
                v[r] = x
                sg[r] = 0.0
            for r in range(k):
                for q in range(r + 1, k):
                    d = v[r] - v[q]
                    acc += abs(d)
                    e = np.sign(d)
                    sg[r] += e
                    sg[q] -= e
            for r in range(k):
                signs[bb, r, m] = sg[r]
        total[bb] = acc
    return total, signs, srt


def _unsort_scaled(v, idx, g):  # pragma: no cover - compiled by numba (jit.compile_kernel)
    """out[b, k, idx[b, k, m]] = v[b, k, m] * g[b]: values in sorted order (B, K, N) back to the original order."""
    b, k, n = v.shape
    out = np.empty_like(v)
    for bb in _prange(b):
        for r in range(k):
            for m in range(n):
                out[bb, r, idx[bb, r, m]] = v[bb, r, m] * g[bb]
    return out


def _pair_w1_sums_numpy(a: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """_pair_w1_sums without numba (the same sums)."""
    srt = np.take_along_axis(a, idx, axis=-1)
    s = srt.astype(np.float64)
    d = s[:, :, None, :] - s[:, None, :, :]  # (B, K, K, N)
    iu = np.triu_indices(a.shape[1], 1)
    total = np.abs(d[:, iu[0], iu[1]]).sum((-2, -1))
    return total, np.sign(d).sum(2).astype(a.dtype), srt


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
