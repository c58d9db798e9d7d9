"""DGCNN / EdgeConv: the fast form equals the naive per-edge form (values and gradients); kNN; shapes; determinism."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from keygnet.model.dgcnn import (DGCNN, DGCNNConfig, EdgeConv, gather_max_sum, global_index, knn)


def naive_edgeconv(layer: EdgeConv, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """EdgeConv as the paper writes it: per-edge feature (x_j - x_i, x_i), linear, norm, LeakyReLU, max over j."""
    b, n, c = x.shape
    k = idx.shape[-1]
    xj = x[torch.arange(b)[:, None, None], idx]  # (B, N, k, C)
    xi = x[:, :, None, :].expand(-1, -1, k, -1)
    e = torch.cat([xj - xi, xi], -1) @ layer.weight.t()  # (B, N, k, C_out)
    if layer.norm == "layer":
        mean = e.mean(dim=(1, 2, 3), keepdim=True)
        var = e.var(dim=(1, 2, 3), unbiased=False, keepdim=True)
        e = (e - mean) / torch.sqrt(var + layer.eps) * layer.gain + layer.bias
    elif layer.norm == "batch":
        mean = e.mean(dim=(0, 1, 2), keepdim=True)
        var = e.var(dim=(0, 1, 2), unbiased=False, keepdim=True)
        e = (e - mean) / torch.sqrt(var + layer.eps) * layer.gain + layer.bias
    else:
        e = e + layer.bias
    return F.leaky_relu(e, layer.slope).max(dim=2).values


def brute_knn(x: torch.Tensor, k: int) -> torch.Tensor:
    d = ((x[:, :, None, :] - x[:, None, :, :]) ** 2).sum(-1)
    return torch.argsort(d, dim=-1)[..., :k]


def test_knn_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 50, 5, generator=g, dtype=torch.float64)
    a = knn(x, 7)
    b = brute_knn(x, 7)
    assert torch.equal(torch.sort(a, -1).values, torch.sort(b, -1).values)
    assert torch.all(a[..., 0] == torch.arange(50))  # a point is its own nearest neighbour


@pytest.mark.parametrize("norm", ["layer", "batch", "none"])
def test_edgeconv_fast_equals_naive_values_and_gradients(norm):
    torch.manual_seed(0)
    layer = EdgeConv(4, 6, norm=norm).double()
    with torch.no_grad():
        if layer.gain is not None:
            layer.gain.copy_(torch.tensor([1.3, -0.7, 0.4, -2.0, 0.9, 0.05]))
        layer.bias.copy_(torch.linspace(-0.5, 0.5, 6))
    x = torch.randn(3, 30, 4, dtype=torch.float64, requires_grad=True)
    idx = knn(x.detach(), 5)
    fast = layer(x, global_index(idx))
    ref = naive_edgeconv(layer, x, idx)
    assert torch.allclose(fast, ref, atol=1e-10)
    w = torch.randn_like(ref)
    g_fast = torch.autograd.grad((fast * w).sum(), [x, *layer.parameters()])
    g_ref = torch.autograd.grad((ref * w).sum(), [x, *layer.parameters()])
    for a, b in zip(g_fast, g_ref):
        assert torch.allclose(a, b, atol=1e-9)


def test_edgeconv_batchnorm_running_stats_and_eval():
    torch.manual_seed(1)
    layer = EdgeConv(3, 5, norm="batch").double()
    x = torch.randn(4, 20, 3, dtype=torch.float64)
    idx = knn(x, 4)
    layer(x, global_index(idx))
    b, n, _ = x.shape
    xj = x[torch.arange(b)[:, None, None], idx]
    xi = x[:, :, None, :].expand(-1, -1, 4, -1)
    e = torch.cat([xj - xi, xi], -1) @ layer.weight.t()
    m = 0.1
    assert torch.allclose(layer.running_mean, m * e.mean(dim=(0, 1, 2)), atol=1e-10)
    assert torch.allclose(layer.running_var, (1 - m) + m * e.var(dim=(0, 1, 2), unbiased=True), atol=1e-10)
    layer.eval()
    y = layer(x, global_index(idx))
    ref = F.leaky_relu((e - layer.running_mean) / torch.sqrt(layer.running_var + layer.eps) * layer.gain
                       + layer.bias, 0.2).max(2).values
    assert torch.allclose(y, ref, atol=1e-10)


def test_gather_max_sum_gradcheck_and_double_backward():
    torch.manual_seed(2)
    a = torch.randn(2, 9, 3, dtype=torch.float64, requires_grad=True)
    gidx = global_index(torch.randint(0, 9, (2, 9, 4)))
    assert torch.autograd.gradcheck(lambda t: gather_max_sum(t, gidx), (a,))
    assert torch.autograd.gradgradcheck(lambda t: gather_max_sum(t, gidx), (a,))


def test_dgcnn_shapes_determinism_and_no_cross_sample_coupling_with_layernorm():
    torch.manual_seed(3)
    cfg = DGCNNConfig(k=5, widths=(8, 8), emb_dims=16, mlp=(16, 8), dropout=0.5, norm="layer", transform=True)
    net = DGCNN(cfg, out_dims=9)
    xyz, rgb = torch.randn(4, 32, 3), torch.rand(4, 32, 3)
    net.eval()
    out = net(xyz, rgb)
    assert out.shape == (4, 9)
    # LayerNorm: a sample's output does not depend on the other samples of the batch
    assert torch.allclose(net(xyz[:1], rgb[:1]), out[:1], atol=1e-5)
    net.train()
    noise = torch.rand(4, net.dropout_width, generator=torch.Generator().manual_seed(0))
    o1, o2 = net(xyz, rgb, noise), net(xyz, rgb, noise)
    assert torch.equal(o1, o2)
    assert torch.allclose(net(xyz[2:], rgb[2:], noise[2:]), o1[2:], atol=1e-5)


def test_dgcnn_official_variant_runs_and_has_the_official_widths():
    cfg = DGCNNConfig(k=4, widths=(32, 64, 128, 256), emb_dims=32, mlp=(16, 8), norm="batch", transform=False)
    net = DGCNN(cfg, out_dims=6)
    assert [e.c_out for e in net.edges] == [32, 64, 128, 256]
    assert net.transform is None
    out = net(torch.randn(3, 16, 3), torch.rand(3, 16, 3))
    assert out.shape == (3, 6)
    out.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def _loss_and_grads(net: DGCNN, x: torch.Tensor, rgb: torch.Tensor, double: bool):
    x = x.detach().clone().requires_grad_(True)
    y = net(x, rgb)
    if double:  # the input-gradient penalty's shape: a backward through a gradient
        (g,) = torch.autograd.grad(y.square().sum(), x, create_graph=True)
        loss = g.square().sum()
    else:
        loss = y.square().sum()
    return loss.detach(), torch.autograd.grad(loss, list(net.parameters()))


@pytest.mark.parametrize("double", [False, True])
def test_recompute_gives_the_same_numbers_and_keeps_fewer_activations(double):
    """DGCNNConfig.recompute: the same loss and gradients bit for bit (single and double backward), while the
    tensors autograd keeps outside the recomputed layers are a fraction of what the plain network keeps."""
    torch.manual_seed(0)
    cfg = DGCNNConfig(k=8, widths=(16, 16, 32), emb_dims=64, mlp=(32,), dropout=0.0)
    plain = DGCNN(cfg, 9).double()
    rc = DGCNN(DGCNNConfig(**{**cfg.__dict__, "recompute": True}), 9).double()
    rc.load_state_dict(plain.state_dict())
    x, rgb = torch.randn(2, 64, 3, dtype=torch.float64), torch.rand(2, 64, 3, dtype=torch.float64)
    (la, ga), (lb, gb) = _loss_and_grads(plain, x, rgb, double), _loss_and_grads(rc, x, rgb, double)
    assert torch.equal(la, lb) and all(torch.equal(a, b) for a, b in zip(ga, gb))

    def kept(net):  # bytes of the per-point (B, N, C) tensors kept for the backward (weights aside)
        seen: dict[int, int] = {}

        def pack(t):
            if t.dim() == 3 and t.shape[:2] == x.shape[:2]:
                seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            net(x.clone().requires_grad_(True), rgb).sum()
        return sum(seen.values())

    assert 0 < kept(rc) < 0.2 * kept(plain)
    rc.eval()  # not training: no recompute (nothing to save it for), same output
    plain.eval()
    assert torch.equal(rc(x, rgb), plain(x, rgb))


def test_recompute_refuses_batchnorm():
    from keygnet.errors import ConfigError

    with pytest.raises(ConfigError, match="recompute"):
        DGCNNConfig(norm="batch", recompute=True)
