"""W1, sliced W1, soft histograms and KL / JS / CE, cross-checked against scipy and slow loops."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats as st
import torch
from scipy.spatial.distance import jensenshannon

from keygnet.distributions import (cross_entropy, js_divergence, kl_divergence, mean_offdiagonal,
                                   mean_pairwise_distance, pairwise_distance, pairwise_sliced_w1, pairwise_w1,
                                   random_directions, sliced_w1, soft_histogram, w1, w1_sorted)

RNG = np.random.default_rng(123)


@pytest.mark.parametrize("n,m", [(1, 1), (5, 5), (64, 64), (1, 4), (3, 1), (5, 7), (100, 37), (256, 1000)])
def test_w1_matches_scipy_equal_and_unequal_sizes(n, m):
    a, b = RNG.normal(size=n), RNG.normal(1.0, 2.0, size=m)
    assert float(w1(torch.tensor(a), torch.tensor(b))) == pytest.approx(st.wasserstein_distance(a, b), rel=1e-10,
                                                                        abs=1e-12)


def test_w1_batched_and_sorted_variant():
    a, b = RNG.normal(size=(3, 4, 20)), RNG.normal(size=(3, 4, 13))
    got = w1(torch.tensor(a), torch.tensor(b)).numpy()
    assert got.shape == (3, 4)
    ref = np.array([[st.wasserstein_distance(a[i, j], b[i, j]) for j in range(4)] for i in range(3)])
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    srt = w1_sorted(torch.sort(torch.tensor(a)).values, torch.sort(torch.tensor(b)).values).numpy()
    np.testing.assert_allclose(srt, ref, rtol=1e-10)


def test_w1_of_a_shift_is_the_shift_and_empty_raises():
    a = torch.tensor(RNG.normal(size=50))
    assert float(w1(a, a + 3.5)) == pytest.approx(3.5)
    with pytest.raises(ValueError):
        w1(a, a[:0])


def test_w1_gradient_is_the_sign_of_the_matched_differences():
    a = torch.tensor(RNG.normal(size=30), requires_grad=True)
    b = torch.tensor(RNG.normal(size=30))
    w1(a, b).backward()
    order_a, order_b = np.argsort(a.detach().numpy()), np.argsort(b.numpy())
    expect = np.zeros(30)
    expect[order_a] = np.sign(a.detach().numpy()[order_a] - b.numpy()[order_b]) / 30
    np.testing.assert_allclose(a.grad.numpy(), expect)


def test_pairwise_w1_matches_scipy_loop():
    x = RNG.normal(size=(2, 5, 40)) * RNG.uniform(0.5, 3, size=(2, 5, 1))
    got = pairwise_w1(torch.tensor(x)).numpy()
    assert got.shape == (2, 5, 5)
    for b in range(2):
        for i in range(5):
            for j in range(5):
                assert got[b, i, j] == pytest.approx(st.wasserstein_distance(x[b, i], x[b, j]), abs=1e-12)
    np.testing.assert_allclose(got, got.transpose(0, 2, 1))


def test_random_directions_unit_and_seeded():
    d1 = random_directions(32, 3, torch.Generator().manual_seed(5), dtype=torch.float64)
    d2 = random_directions(32, 3, torch.Generator().manual_seed(5), dtype=torch.float64)
    np.testing.assert_allclose(d1.norm(dim=1).numpy(), 1.0)
    assert torch.equal(d1, d2)
    assert not torch.equal(d1, random_directions(32, 3, torch.Generator().manual_seed(6), dtype=torch.float64))


def test_sliced_w1_matches_a_loop_over_projections():
    a, b = RNG.normal(size=(30, 3)), RNG.normal(0.5, 1.5, size=(45, 3))
    d = random_directions(16, 3, torch.Generator().manual_seed(0), dtype=torch.float64)
    got = float(sliced_w1(torch.tensor(a), torch.tensor(b), directions=d))
    loop = np.mean([st.wasserstein_distance(a @ v, b @ v) for v in d.numpy()])
    assert got == pytest.approx(loop, rel=1e-10)


def test_pairwise_sliced_w1_matches_sliced_w1_loop():
    x = torch.tensor(RNG.normal(size=(2, 4, 25, 3)))
    d = random_directions(8, 3, torch.Generator().manual_seed(1), dtype=torch.float64)
    got = pairwise_sliced_w1(x, directions=d).numpy()
    assert got.shape == (2, 4, 4)
    for b in range(2):
        for i in range(4):
            for j in range(4):
                assert got[b, i, j] == pytest.approx(float(sliced_w1(x[b, i], x[b, j], directions=d)), abs=1e-12)


def test_soft_histogram_sums_to_one_and_approaches_the_hard_histogram():
    x = RNG.uniform(0, 10, size=5000)
    h = soft_histogram(torch.tensor(x), 10, 0.0, 10.0, bandwidth=0.05).numpy()
    assert h.sum() == pytest.approx(1.0)
    hard, _ = np.histogram(x, bins=10, range=(0, 10))
    np.testing.assert_allclose(h, hard / hard.sum(), atol=0.01)


def test_soft_histogram_per_row_ranges_and_gradient():
    x = torch.tensor(RNG.normal(size=(3, 200)) + np.array([[0.0], [10.0], [100.0]]), requires_grad=True)
    lo = x.detach().amin(-1) - 0.1
    hi = x.detach().amax(-1) + 0.1
    h = soft_histogram(x, 16, lo, hi)
    assert h.shape == (3, 16)
    np.testing.assert_allclose(h.sum(-1).detach().numpy(), 1.0)
    # identical shapes on shifted ranges give identical histograms
    np.testing.assert_allclose(h[1].detach().numpy(), soft_histogram(x[1].detach() - 10.0, 16, lo[1] - 10.0,
                                                                     hi[1] - 10.0).numpy(), atol=1e-12)
    (h[:, :8].sum()).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_kl_js_ce_match_scipy():
    rng = np.random.default_rng(7)
    p, q = (lambda a: a / a.sum())(rng.uniform(0.01, 1, 12)), (lambda a: a / a.sum())(rng.uniform(0.01, 1, 12))
    tp, tq = torch.tensor(p), torch.tensor(q)
    # exact without the smoothing eps
    assert float(kl_divergence(tp, tq, eps=0.0)) == pytest.approx(st.entropy(p, q), rel=1e-12)
    assert float(js_divergence(tp, tq, eps=0.0)) == pytest.approx(jensenshannon(p, q) ** 2, rel=1e-9)
    assert float(cross_entropy(tp, tq, eps=0.0)) == pytest.approx(st.entropy(p) + st.entropy(p, q), rel=1e-12)
    # the default eps = 1e-8 per bin moves the values by far less than their size
    assert float(kl_divergence(tp, tq)) == pytest.approx(st.entropy(p, q), rel=1e-4)
    assert float(js_divergence(tp, tq)) == pytest.approx(jensenshannon(p, q) ** 2, rel=1e-4)
    assert float(cross_entropy(tp, tq)) == pytest.approx(st.entropy(p) + st.entropy(p, q), rel=1e-4)
    assert float(kl_divergence(tp, tp)) == pytest.approx(0.0, abs=1e-12)
    assert float(js_divergence(tp, torch.tensor(np.r_[np.zeros(6), np.ones(6) / 6])) <= np.log(2) + 1e-9)


def test_pairwise_distance_histogram_metrics_and_w1():
    x = torch.tensor(RNG.normal(size=(2, 3, 300)) * np.array([1.0, 2.0, 0.5])[None, :, None])
    for metric, fn in (("kl", kl_divergence), ("js", js_divergence), ("ce", cross_entropy)):
        d = pairwise_distance(x, metric, bins=20).numpy()
        assert d.shape == (2, 3, 3)
        lo = x.amin(dim=(-2, -1))
        hi = x.amax(dim=(-2, -1))
        pad = 0.05 * (hi - lo) + 1e-6
        h = soft_histogram(x, 20, (lo - pad).unsqueeze(-1), (hi + pad).unsqueeze(-1))
        assert d[1, 0, 2] == pytest.approx(float(fn(h[1, 0], h[1, 2])), rel=1e-9)
    np.testing.assert_allclose(pairwise_distance(x, "w1").numpy(), pairwise_w1(x).numpy())
    with pytest.raises(ValueError):
        pairwise_distance(x, "emd")


def test_mean_offdiagonal_and_mean_pairwise_distance():
    d = torch.tensor(RNG.uniform(size=(4, 5, 5)))
    loop = [np.mean([d[b, i, j].item() for i in range(5) for j in range(5) if i != j]) for b in range(4)]
    np.testing.assert_allclose(mean_offdiagonal(d).numpy(), loop)
    x = torch.tensor(RNG.normal(size=(6, 3, 50)))
    ref = [np.mean([st.wasserstein_distance(x[b, i].numpy(), x[b, j].numpy()) for i, j in ((0, 1), (0, 2), (1, 2))])
           for b in range(6)]
    np.testing.assert_allclose(mean_pairwise_distance(x).numpy(), ref, rtol=1e-10)
    with pytest.raises(ValueError):
        mean_offdiagonal(torch.zeros(3, 1, 1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sort_samples_matches_torch_sort_values_and_gradients(dtype):
    from keygnet.distributions import sort_samples

    base = RNG.normal(scale=50, size=(3, 4, 257))
    base[0, 0, :10] = 3.0  # ties
    base[1, 1, :5] = [-0.0, 0.0, -1e-30, 1e-30, -5.0]
    x1 = torch.tensor(base, dtype=dtype, requires_grad=True)
    x2 = torch.tensor(base, dtype=dtype, requires_grad=True)
    s1, s2 = sort_samples(x1), torch.sort(x2, dim=-1).values
    assert torch.equal(s1, s2)
    w = torch.tensor(RNG.normal(size=base.shape), dtype=dtype)
    (s1 * w).sum().backward()
    (s2 * w).sum().backward()
    # ties may be ordered differently, which permutes equal values' gradients: compare per-row sums of equal groups
    np.testing.assert_allclose(x1.grad.sum(-1).numpy(), x2.grad.sum(-1).numpy(), rtol=1e-5, atol=1e-6)
    untied = np.ones(base.shape, bool)
    untied[0, 0, :10] = False
    untied[1, 1, :2] = False  # -0.0 == 0.0
    np.testing.assert_allclose(x1.grad.numpy()[untied], x2.grad.numpy()[untied], rtol=1e-6)
    with torch.no_grad():
        assert torch.equal(sort_samples(x1), s2)
    assert torch.equal(sort_samples(x1[..., ::2].detach()), torch.sort(x1[..., ::2].detach(), -1).values)


def _mean_pair_w1_torch(x):
    s = torch.sort(x, dim=-1).values
    k = x.shape[-2]
    i, j = torch.triu_indices(k, k, offset=1)
    return (s[..., i, :] - s[..., j, :]).abs().mean(-1).mean(-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(4, 3, 129), (2, 3, 8, 64)])
def test_mean_pair_w1_cpu_kernel_matches_autograd_values_and_gradients(dtype, shape):
    from keygnet.distributions import mean_pair_w1

    base = RNG.normal(scale=5, size=shape)
    base[..., 0, :7] = 1.5  # ties inside a row
    base[..., 1, :3] = base[..., 0, :3]  # ties across rows (sign 0)
    x1 = torch.tensor(base, dtype=dtype, requires_grad=True)
    x2 = torch.tensor(base, dtype=dtype, requires_grad=True)
    v1, srt = mean_pair_w1(x1, return_sorted=True)
    v2 = _mean_pair_w1_torch(x2)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(v1, v2, rtol=tol, atol=tol)
    assert torch.equal(srt, torch.sort(x2.detach(), -1).values) and not srt.requires_grad
    w = torch.tensor(RNG.normal(size=shape[:-2]), dtype=dtype)
    (v1 * w).sum().backward()
    (v2 * w).sum().backward()
    # away from ties the gradient is unique; tied samples may split theirs differently, their sum is the same
    untied = np.ones(shape, bool)
    untied[..., 0, :7] = False
    untied[..., 1, :3] = False
    np.testing.assert_allclose(x1.grad.numpy()[untied], x2.grad.numpy()[untied], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(x1.grad.sum(-1).numpy(), x2.grad.sum(-1).numpy(), rtol=1e-4, atol=1e-7)


def test_mean_pair_w1_without_numba_gives_the_same(monkeypatch):
    from keygnet import jit
    from keygnet.distributions import _argsort_f32, mean_pair_w1

    x = torch.tensor(RNG.normal(size=(3, 5, 77)), dtype=torch.float32, requires_grad=True)
    v1 = mean_pair_w1(x)
    g1, = torch.autograd.grad(v1.sum(), x)
    a = x.detach().numpy().copy()
    a[0, 0, :9] = -2.0
    idx1 = _argsort_f32(a)
    monkeypatch.setattr(jit, "available", lambda: False)
    v2 = mean_pair_w1(x)
    g2, = torch.autograd.grad(v2.sum(), x)
    torch.testing.assert_close(v1, v2, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(g1, g2, rtol=0, atol=1e-9)
    assert np.array_equal(idx1, _argsort_f32(a)) and np.array_equal(idx1, np.argsort(a, axis=-1, kind="stable"))
    with pytest.raises(ValueError, match="K >= 2"):
        mean_pair_w1(x[:, :1])
