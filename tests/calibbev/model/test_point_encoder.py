from __future__ import annotations

import numpy as np
import torch

from calibbev.model.config import PointEncoderConfig
from calibbev.model.point_encoder import (
    PointEncoder,
    PointTransformerLayer,
    _fps_torch,
    _knn_torch,
    farthest_point_sample,
    gather,
    knn,
)


def naive_fps(xyz: np.ndarray, m: int) -> list[int]:
    chosen = [0]
    d = np.full(len(xyz), np.inf)
    for _ in range(m - 1):
        d = np.minimum(d, ((xyz - xyz[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(d.argmax()))
    return chosen


def test_fps_matches_naive_and_spreads_points():
    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(2, 300, 3, generator=g, dtype=torch.float64)
    idx = farthest_point_sample(xyz, 40)
    for b in range(2):
        assert idx[b].tolist() == naive_fps(xyz[b].numpy(), 40)
        assert len(set(idx[b].tolist())) == 40
    # On two tight clusters, the second sample jumps to the other cluster.
    two = torch.cat([torch.zeros(1, 10, 3), torch.full((1, 10, 3), 5.0)], dim=1) + 0.01 * torch.rand(1, 20, 3)
    first_two = farthest_point_sample(two, 2)[0]
    assert (first_two < 10).sum() == 1


def test_compiled_fps_equals_the_torch_loop():
    # the CPU path (numba) and the device path (torch ops) pick the same points, in float32 and float64
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        xyz = 20 * torch.randn(3, 2000, 3, generator=g, dtype=dtype)
        assert torch.equal(farthest_point_sample(xyz, 256), _fps_torch(xyz, 256))
    grid = torch.stack(torch.meshgrid(*[torch.arange(6.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    assert torch.equal(farthest_point_sample(grid, 40), _fps_torch(grid, 40))  # many exact ties: first index wins


def test_knn_matches_bruteforce_and_is_chunk_independent():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(2, 70, 3, generator=g, dtype=torch.float64)
    r = torch.randn(2, 90, 3, generator=g, dtype=torch.float64)
    idx, d2 = knn(q, r, 5, chunk=1000)
    ref = torch.cdist(q, r) ** 2
    ref_d, ref_i = ref.topk(5, dim=-1, largest=False)
    torch.testing.assert_close(d2, ref_d)
    assert torch.equal(idx, ref_i)
    idx_c, d2_c = knn(q, r, 5, chunk=7)
    assert torch.equal(idx_c, idx)
    torch.testing.assert_close(d2_c, d2)


def test_compiled_knn_equals_the_torch_search():
    g = torch.Generator().manual_seed(4)
    q = 20 * torch.randn(2, 300, 3, generator=g, dtype=torch.float64)
    r = 20 * torch.randn(2, 700, 3, generator=g, dtype=torch.float64)
    for k in (1, 3, 16):
        i_c, d_c = knn(q, r, k)
        i_t, d_t = _knn_torch(q, r, k)
        assert torch.equal(i_c, i_t)
        torch.testing.assert_close(d_c, d_t)
    # float32: the compiled search computes |q - r|² directly, the torch one |q|² - 2 q·r + |r|², which differs in
    # round-off (the direct form is the more exact one); neighbour sets agree but for near-ties
    i_c, d_c = knn(q.float(), r.float(), 16)
    i_t, d_t = _knn_torch(q.float(), r.float(), 16)
    assert (i_c == i_t).float().mean() > 0.98
    torch.testing.assert_close(d_c, d_t, atol=2e-3, rtol=1e-4)
    ref = (torch.cdist(q, r) ** 2)[:, :, :].topk(16, dim=-1, largest=False).values.float()
    assert float((d_c - ref).abs().max()) <= float((d_t - ref).abs().max()) + 1e-6


def test_knn_with_gradients_takes_the_differentiable_path():
    q = torch.randn(1, 20, 3, requires_grad=True)
    r = torch.randn(1, 30, 3)
    _, d2 = knn(q, r, 4)
    d2.sum().backward()
    assert q.grad is not None and float(q.grad.abs().sum()) > 0


def test_knn_stays_float32_under_bf16_autocast():
    # LiDAR-like ranges (20-40 m) with neighbours ~0.1 m apart: a bf16 q·r would be off by far more than that.
    g = torch.Generator().manual_seed(2)
    centre = torch.tensor([25.0, -1.0, 30.0])
    r = centre + 0.5 * torch.randn(1, 400, 3, generator=g)
    q = r[:, :50] + 0.01 * torch.randn(1, 50, 3, generator=g)
    want_i, want_d = knn(q, r, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        idx, d2 = knn(q, r, 8)
    assert d2.dtype == torch.float32
    assert torch.equal(idx, want_i)
    torch.testing.assert_close(d2, want_d)
    ref_i = (torch.cdist(q.double(), r.double()) ** 2).topk(8, dim=-1, largest=False).indices
    assert (idx == ref_i).float().mean() > 0.99  # float32 round-off may swap a near-tie


def test_gather():
    x = torch.arange(12.0).view(1, 4, 3)
    idx = torch.tensor([[[3, 0], [1, 1]]])
    assert gather(x, idx).tolist() == [[[[9, 10, 11], [0, 1, 2]], [[3, 4, 5], [3, 4, 5]]]]


def test_attention_layer_is_permutation_equivariant():
    torch.manual_seed(0)
    layer = PointTransformerLayer(8).double()
    x = torch.randn(1, 50, 8, dtype=torch.float64)
    xyz = torch.randn(1, 50, 3, dtype=torch.float64)
    nbr, _ = knn(xyz, xyz, 6)
    y = layer(x, xyz, nbr)
    perm = torch.randperm(50)
    inv = torch.argsort(perm)
    nbr_p, _ = knn(xyz[:, perm], xyz[:, perm], 6)
    y_p = layer(x[:, perm], xyz[:, perm], nbr_p)
    torch.testing.assert_close(y_p[:, inv], y)


def test_encoder_is_translation_invariant_and_bounded_by_chunk():
    torch.manual_seed(0)
    cfg = PointEncoderConfig(num_points=512, centroids=(64, 16), k=8, widths=(8, 16, 32), global_width=32, c_pts=16,
                             chunk=50)
    enc = PointEncoder(cfg, c_out=12).double().eval()
    pts = torch.randn(2, 512, 4, dtype=torch.float64) * 5
    f, proj = enc(pts)
    assert f.shape == (2, 512, 16) and proj.shape == (2, 512, 12)
    shifted = pts.clone()
    shifted[..., :3] += torch.tensor([3.0, -2.0, 7.0], dtype=torch.float64)
    f2, _ = enc(shifted)
    torch.testing.assert_close(f2, f)
    enc.sa[0].chunk = enc.sa[1].chunk = 10_000
    for fp in enc.fp:
        fp.chunk = 10_000
    f3, _ = enc(pts)
    torch.testing.assert_close(f3, f)
