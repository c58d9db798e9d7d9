"""DGCNN / EdgeConv in pure PyTorch, channel-last: points (B, N, C) -> one global feature -> head outputs.

EdgeConv (Wang et al. 2019): y_i = max_j act(norm(W [x_j - x_i, x_i])) over the k nearest neighbours j of i.
This implementation computes exactly that (see tests/test_model_dgcnn.py, which checks it against the naive
per-edge form, values and gradients) while doing far less work:

- The linear layer on the edge feature splits: W [x_j - x_i, x_i] = W_d x_j + (W_c - W_d) x_i with W = [W_d, W_c],
  so both products are taken per point (N rows, not N·k) and only gathered and added per edge.
- The normalisation used here (LayerNorm as Ba et al. define it, one mean and variance per sample over all units of the
  layer, or BatchNorm, one per channel over the batch), followed by a per-channel affine map and LeakyReLU, is a
  monotone function of each channel of the edge feature: increasing where the channel's gain is >= 0, decreasing
  where it is negative. So the max over neighbours commutes with it: max_j f(e_ij) = f(max_j e_ij) (or f(min_j e_ij)),
  and the statistics need only sums of e and e^2 over the edges, which are per-point quantities
  (sum_j x_j and the in-degree of each point). No (B, N, k, C) tensor is made at all: the max and
  sum over neighbours are one fused gather (keygnet.model.edge_ops.gather_max_sum, numba on the CPU, a loop of
  (B, N, C) gathers in torch elsewhere) with a closed-form backward.
- kNN (edge_ops.knn): squared distances by batched matrix products, then an exact partial selection per row; the first
  graph is built on xyz (the spatial neighbourhood; colours would link points across the object), later graphs in
  feature space (dynamic graph).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .edge_ops import edge_impl, gather_max_sum, knn

__all__ = ["DGCNN", "DGCNNConfig", "EdgeConv", "NORMS", "PointLayer", "PointNorm", "TransformNet", "VectorNorm",
           "edge_impl", "gather_max_sum", "global_index", "knn", "recomputed"]

NORMS: tuple[str, ...] = ("layer", "batch", "none")


def global_index(idx: torch.Tensor) -> torch.Tensor:
    """Per-sample neighbour indices (B, N, k) -> rows of the flattened (B*N) point array (B, N, k)."""
    b, n, _ = idx.shape
    return idx + (torch.arange(b, device=idx.device) * n).view(b, 1, 1)


def recomputed(fn: Callable[..., torch.Tensor], *args: torch.Tensor, enabled: bool = True) -> torch.Tensor:
    """fn(*args), with its intermediates recomputed in the backward instead of kept, when enabled and autograd
    records (torch.utils.checkpoint, non-reentrant: a double backward through it works, as the input-gradient
    penalty needs). Only the inputs are kept; fn must be deterministic and free of side effects."""
    if enabled and torch.is_grad_enabled():
        from torch.utils.checkpoint import checkpoint

        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


def _kaiming_uniform(weight: torch.Tensor) -> None:
    nn.init.kaiming_uniform_(weight, a=math.sqrt(5))  # nn.Linear / Conv default


class EdgeConv(nn.Module):
    """y_i = max_j LeakyReLU(norm(W [x_j - x_i, x_i])): (B, N, C_in), neighbours (B, N, k) -> (B, N, C_out)."""

    def __init__(self, c_in: int, c_out: int, norm: str = "layer", slope: float = 0.2, eps: float = 1e-5,
                 momentum: float = 0.1):
        super().__init__()
        if norm not in NORMS:
            raise ValueError(f"unknown norm {norm!r}; expected one of {', '.join(NORMS)}")
        self.c_in, self.c_out, self.norm, self.slope, self.eps, self.momentum = c_in, c_out, norm, slope, eps, momentum
        self.weight = nn.Parameter(torch.empty(c_out, 2 * c_in))  # acts on the edge feature (x_j - x_i, x_i)
        _kaiming_uniform(self.weight)
        self.gain = nn.Parameter(torch.ones(c_out)) if norm != "none" else None
        self.bias = nn.Parameter(torch.zeros(c_out))
        if norm == "batch":
            self.register_buffer("running_mean", torch.zeros(c_out))
            self.register_buffer("running_var", torch.ones(c_out))

    def split_weights(self) -> torch.Tensor:
        """(2 C_out, C_in): rows [W_d; W_c - W_d], applied per point before gathering."""
        wd, wc = self.weight[:, : self.c_in], self.weight[:, self.c_in:]
        return torch.cat([wd, wc - wd], 0)

    def forward(self, x: torch.Tensor, gidx: torch.Tensor) -> torch.Tensor:
        w = self.split_weights()
        a, b = torch.matmul(x, w[: self.c_out].t()), torch.matmul(x, w[self.c_out:].t())  # contiguous (B, N, C_out)
        if self.norm == "none":
            mx, _ = gather_max_sum(a, gidx)
            return F.leaky_relu(mx + b + self.bias, self.slope, inplace=True)
        sign = torch.where(self.gain.detach() >= 0, 1.0, -1.0).to(a.dtype)
        k = gidx.shape[-1]
        if self.norm == "batch" and not self.training:
            mxs, _ = gather_max_sum(a * sign, gidx)
            sel = mxs * sign + b
            y = (sel - self.running_mean) * torch.rsqrt(self.running_var + self.eps)
            return F.leaky_relu(y * self.gain + self.bias, self.slope)
        dims = (1, 2) if self.norm == "layer" else (0, 1)
        # shift by detached means first (variance is shift-invariant; avoids cancellation in E[e^2] - E[e]^2)
        sa = a.detach().mean(dims, keepdim=True)
        sb = b.detach().mean(dims, keepdim=True)
        a0, b0 = a - sa, b - sb
        mxs, ss = gather_max_sum(a0 * sign, gidx)
        sel = mxs * sign + b0  # max (gain >= 0) or min (gain < 0) over neighbours of the edge feature e - shift
        s = ss * sign  # sum over neighbours of a0[idx]
        deg = torch.bincount(gidx.reshape(-1), minlength=a.shape[0] * a.shape[1]).view(a.shape[0], a.shape[1], 1)
        deg = deg.to(a.dtype)
        sum_e = s + k * b0
        sum_e2 = deg * a0 * a0 + 2.0 * b0 * s + k * b0 * b0
        count = (a.shape[1] * k * a.shape[2]) if self.norm == "layer" else (a.shape[0] * a.shape[1] * k)
        mean = sum_e.sum(dims, keepdim=True) / count
        var = (sum_e2.sum(dims, keepdim=True) / count - mean * mean).clamp_min(0.0)
        if self.norm == "batch":
            with torch.no_grad():
                m = self.momentum
                unbiased = var.reshape(-1) * (count / max(count - 1, 1))
                self.running_mean.mul_(1 - m).add_(m * (mean + sa + sb).reshape(-1))
                self.running_var.mul_(1 - m).add_(m * unbiased)
        y = (sel - mean) * torch.rsqrt(var + self.eps)
        # in place on a fresh sum (its backward needs no output): one (B, N, C) tensor fewer kept for the backward
        return F.leaky_relu(y * self.gain + self.bias, self.slope, inplace=True)


class PointNorm(nn.Module):
    """Normalisation of per-point features (B, N, C): LayerNorm per sample over (N, C), or BatchNorm per channel."""

    def __init__(self, c: int, norm: str = "layer", eps: float = 1e-5):
        super().__init__()
        self.norm, self.eps = norm, eps
        if norm == "batch":
            self.bn = nn.BatchNorm1d(c, eps=eps)
        elif norm == "layer":
            self.gain = nn.Parameter(torch.ones(c))
            self.bias = nn.Parameter(torch.zeros(c))
        elif norm == "none":
            self.bias = nn.Parameter(torch.zeros(c))
        else:
            raise ValueError(f"unknown norm {norm!r}; expected one of {', '.join(NORMS)}")

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if self.norm == "batch":
            return self.bn(h.reshape(-1, h.shape[-1])).view_as(h)
        if self.norm == "layer":
            n = h.shape[-2]  # the per-channel affine map inside the one layer_norm kernel
            return F.layer_norm(h, h.shape[-2:], self.gain.expand(n, -1), self.bias.expand(n, -1), self.eps)
        return h + self.bias


class VectorNorm(nn.Module):
    """Normalisation of global feature vectors (B, C): LayerNorm over C, or BatchNorm1d."""

    def __init__(self, c: int, norm: str = "layer", eps: float = 1e-5):
        super().__init__()
        if norm == "batch":
            self.f: nn.Module = nn.BatchNorm1d(c, eps=eps)
        elif norm == "layer":
            self.f = nn.LayerNorm(c, eps=eps)
        elif norm == "none":
            self.f = nn.Identity()
        else:
            raise ValueError(f"unknown norm {norm!r}; expected one of {', '.join(NORMS)}")

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.f(h)


class PointLayer(nn.Module):
    """Shared per-point linear layer + norm + LeakyReLU (a 1x1 convolution): (B, N, C_in) -> (B, N, C_out)."""

    def __init__(self, c_in: int, c_out: int, norm: str = "layer", slope: float = 0.2):
        super().__init__()
        self.lin = nn.Linear(c_in, c_out, bias=False)
        self.norm = PointNorm(c_out, norm)
        self.slope = slope

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(self.norm(self.lin(x)), self.slope, inplace=True)  # the norms' backward needs no output


class TransformNet(nn.Module):
    """DGCNN's spatial-transform block: a 3x3 matrix (B, 3, 3) from the xyz points, initialised to identity.

    EdgeConv(3 -> 64) on the xyz graph, per-point 128 and 1024, max-pool, FC 512 and 256, linear to 9. (The
    original applies its 128-wide layer per edge before the max; here it runs per point after the max, 20x less work.)
    """

    def __init__(self, norm: str = "layer", slope: float = 0.2, recompute: bool = False):
        super().__init__()
        self.recompute = recompute
        self.edge = EdgeConv(3, 64, norm, slope)
        self.conv2 = PointLayer(64, 128, norm, slope)
        self.conv3 = PointLayer(128, 1024, norm, slope)
        self.fc1 = nn.Linear(1024, 512, bias=False)
        self.n1 = VectorNorm(512, norm)
        self.fc2 = nn.Linear(512, 256, bias=False)
        self.n2 = VectorNorm(256, norm)
        self.out = nn.Linear(256, 9)
        nn.init.zeros_(self.out.weight)
        with torch.no_grad():
            self.out.bias.copy_(torch.eye(3).reshape(-1))
        self.slope = slope

    def forward(self, xyz: torch.Tensor, gidx: torch.Tensor) -> torch.Tensor:
        rc = self.recompute and self.training
        h = recomputed(self.edge, xyz, gidx, enabled=rc)
        h = recomputed(lambda e: self.conv3(self.conv2(e)), h, enabled=rc)
        h = h.max(dim=1).values  # max: its backward scatters (B, C)
        h = F.leaky_relu(self.n1(self.fc1(h)), self.slope)
        h = F.leaky_relu(self.n2(self.fc2(h)), self.slope)
        return self.out(h).view(-1, 3, 3)


@dataclass
class DGCNNConfig:
    """Architecture of the DGCNN backbone and head (the output has `out_dims` numbers per sample)."""

    k: int = 20
    widths: tuple[int, ...] = (64, 64, 128, 256)
    emb_dims: int = 1024
    mlp: tuple[int, ...] = (512, 256)
    dropout: float = 0.5
    norm: str = "layer"
    transform: bool = True
    use_color: bool = True
    knn_first: str = "xyz"  # "xyz": first graph on coordinates; "all": on every input channel (official code)
    slope: float = 0.2
    # recompute the EdgeConv and per-point layers in the backward (activation checkpointing) instead of keeping
    # their intermediates: the paper step's B 32 peak falls from 2.80 to 1.91 GB, for one more forward pass of those
    # layers, 1.40x the step (docs/performance.md); layer or no norm only (BatchNorm's running statistics would be
    # updated twice)
    recompute: bool = False

    def __post_init__(self) -> None:
        self.widths = tuple(int(w) for w in self.widths)
        self.mlp = tuple(int(w) for w in self.mlp)
        from ..errors import ConfigError
        from ..validation import check_number

        if self.norm not in NORMS:
            raise ConfigError(f"DGCNNConfig.norm = {self.norm!r}: must be one of {', '.join(NORMS)}")
        if self.recompute and self.norm == "batch":
            raise ConfigError("DGCNNConfig.recompute needs norm 'layer' or 'none': recomputing a BatchNorm layer in "
                              "the backward would update its running statistics twice")
        if self.knn_first not in ("xyz", "all"):
            raise ConfigError(f"DGCNNConfig.knn_first = {self.knn_first!r}: must be one of xyz, all")
        if not self.widths or min(self.widths + self.mlp, default=1) < 1:
            raise ConfigError(f"DGCNNConfig.widths = {self.widths}, mlp = {self.mlp}: need at least one EdgeConv "
                              f"layer, every width >= 1")
        check_number("DGCNNConfig", "k", self.k, 1, integer=True)
        check_number("DGCNNConfig", "emb_dims", self.emb_dims, 1, integer=True)
        check_number("DGCNNConfig", "dropout", self.dropout, 0, 1, hi_open=True)
        check_number("DGCNNConfig", "slope", self.slope, 0)


class DGCNN(nn.Module):
    """Points (B, N, 3) + colours (B, N, 3) -> (B, out_dims): EdgeConv stack, 1-D conv to emb_dims, max+avg pool, MLP."""

    def __init__(self, config: DGCNNConfig, out_dims: int):
        super().__init__()
        self.config = config
        c = config
        self.transform = TransformNet(c.norm, c.slope, c.recompute) if c.transform else None
        c_in = 6 if c.use_color else 3
        layers = []
        for w in c.widths:
            layers.append(EdgeConv(c_in, w, c.norm, c.slope))
            c_in = w
        self.edges = nn.ModuleList(layers)
        self.emb = PointLayer(sum(c.widths), c.emb_dims, c.norm, c.slope)
        dims = [2 * c.emb_dims, *c.mlp]
        self.fcs = nn.ModuleList(nn.Linear(dims[i], dims[i + 1], bias=(i > 0)) for i in range(len(c.mlp)))
        self.fc_norms = nn.ModuleList(VectorNorm(d, c.norm) for d in c.mlp)
        self.head = nn.Linear(dims[-1], out_dims)

    @property
    def dropout_width(self) -> int:
        """Numbers of dropout noise per sample (the MLP widths summed)."""
        return int(sum(self.config.mlp))

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor | None = None,
                dropout_noise: torch.Tensor | None = None) -> torch.Tensor:
        """xyz (B, N, 3) normalised, rgb (B, N, 3) in [0, 1]; dropout_noise (B, sum(mlp)) uniform [0, 1) or None."""
        c = self.config
        rc = c.recompute and self.training
        if self.transform is not None:
            xyz = torch.bmm(xyz, self.transform(xyz, global_index(knn(xyz, c.k))))
        x = torch.cat([xyz, rgb], -1) if c.use_color else xyz
        gidx0 = global_index(knn(xyz if c.knn_first == "xyz" else x, c.k))
        feats = []
        gidx = gidx0
        for i, layer in enumerate(self.edges):
            if i > 0:
                gidx = global_index(knn(x, c.k))
            x = recomputed(layer, x, gidx, enabled=rc)
            feats.append(x)
        h = recomputed(lambda *f: self.emb(torch.cat(f, -1)), *feats, enabled=rc)
        h = torch.cat([h.max(dim=1).values, h.mean(dim=1)], -1)  # amax's backward would compare all (B, N, C)
        offset = 0
        for fc, nrm in zip(self.fcs, self.fc_norms):
            h = F.leaky_relu(nrm(fc(h)), c.slope)
            width = h.shape[-1]
            if self.training and c.dropout > 0:
                if dropout_noise is not None:
                    keep = (dropout_noise[:, offset: offset + width] >= c.dropout).to(h.dtype)
                    h = h * keep / (1.0 - c.dropout)
                else:
                    h = F.dropout(h, c.dropout, training=True)
            offset += width
        return self.head(h)
