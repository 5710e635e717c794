"""Point Transformer encoder in pure PyTorch (as VP2P-Match uses it): set abstraction with vector self-attention down
to a global feature, feature propagation back up to every input point.

Every neighbour search goes through :func:`knn`, which processes the query points in blocks of ``chunk`` rows, so the
largest distance matrix held at once is ``B x chunk x N``: 40,960 points run at batch 8 on a GPU and at batch 1 on a
laptop CPU. Grouping uses k nearest neighbours rather than a ball query: every centroid gets exactly ``k`` neighbours
at any point density (LiDAR density falls with range), and it needs no radius per level.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from calibbev.errors import ShapeError
from calibbev.model.config import PointEncoderConfig


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """Indices ``(B, m)`` of ``m`` farthest-point-sampled points of ``xyz (B, N, 3)``, starting from point 0.

    Deterministic (the callers sample the cloud randomly beforehand). ``m >= N`` returns ``arange(N)`` padded by
    repeating the last index. On the CPU the loop runs compiled (:func:`_fps_kernel`, numba); elsewhere as torch
    ops. Both give the same indices (tested).
    """
    B, N, _ = xyz.shape
    if m >= N:
        idx = torch.arange(N, device=xyz.device).expand(B, N)
        return torch.cat([idx, idx[:, -1:].expand(B, m - N)], dim=1) if m > N else idx
    if xyz.device.type == "cpu":
        pts = xyz.detach()
        if pts.dtype not in (torch.float32, torch.float64):
            pts = pts.float()
        return torch.from_numpy(_fps_kernel()(pts.contiguous().numpy(), m))
    return _fps_torch(xyz, m)


def _fps_torch(xyz: torch.Tensor, m: int) -> torch.Tensor:
    B, N, _ = xyz.shape
    # The loop is sequential and each step is a handful of small ops, so per-op overhead dominates: the buffers are
    # reused (out=) and the centres gathered from a flat view, which is the same arithmetic in fewer ops.
    with torch.no_grad():
        pts = xyz.detach()
        flat = pts.reshape(B * N, 3)
        offsets = torch.arange(B, device=xyz.device) * N
        dist = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
        diff = torch.empty_like(pts)
        d2 = torch.empty_like(dist)
        far = torch.zeros(B, dtype=torch.long, device=xyz.device)
        picks = []
        for _ in range(m):
            picks.append(far)
            centre = flat.index_select(0, far + offsets).unsqueeze(1)  # B, 1, 3
            torch.sub(pts, centre, out=diff)
            diff.mul_(diff)
            torch.sum(diff, -1, out=d2)
            torch.minimum(dist, d2, out=dist)
            far = dist.argmax(dim=1)
    return torch.stack(picks, dim=1)


@functools.cache
def _fps_kernel() -> Callable[[np.ndarray, int], np.ndarray]:
    """The farthest point sampling loop compiled with numba (compiled on first use, about 1 s per dtype).

    On a CPU the torch loop costs ~20 µs of dispatch per op and step, 20 ms per 4096-point frame; the compiled loop
    does the same arithmetic (squared distance as ``dx² + dy² + dz²``, running minimum, first index of the maximum)
    in ~3 ms. ``parallel=False``: torch's own threads already use the cores, and a second thread pool would contend
    with them. No on-disk cache, which would need a writable package directory.
    """
    import numba

    @numba.njit(cache=False, parallel=False, fastmath=False)
    def fps(xyz: np.ndarray, m: int) -> np.ndarray:  # pragma: no cover - compiled
        B, N, _ = xyz.shape
        out = np.empty((B, m), np.int64)
        for b in range(B):
            dist = np.full(N, np.inf, xyz.dtype)
            far = 0
            for i in range(m):
                out[b, i] = far
                cx, cy, cz = xyz[b, far, 0], xyz[b, far, 1], xyz[b, far, 2]
                best = -1.0
                arg = 0
                for j in range(N):
                    dx = xyz[b, j, 0] - cx
                    dy = xyz[b, j, 1] - cy
                    dz = xyz[b, j, 2] - cz
                    d = dx * dx + dy * dy + dz * dz
                    if d < dist[j]:
                        dist[j] = d
                    if dist[j] > best:
                        best = dist[j]
                        arg = j
                far = arg
        return out

    return fps  # type: ignore[no-any-return]


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, chunk: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours of ``query (B, M, 3)`` among ``ref (B, N, 3)``.

    Returns ``(idx (B, M, k) long, dist2 (B, M, k))`` sorted by distance. Memory is bounded by ``B * chunk * N``.
    On the CPU, when no gradient is needed, a compiled brute-force search (:func:`_knn_kernel`) computes the squared
    distances directly as ``|q - r|²``; elsewhere they come from ``|q|² - 2 q·r + |r|²`` on the matrix units.
    """
    if query.dim() != 3 or ref.dim() != 3 or query.shape[-1] != 3 or ref.shape[-1] != 3:
        raise ShapeError(f"knn expects (B, M, 3) and (B, N, 3), got {tuple(query.shape)} and {tuple(ref.shape)}")
    k = min(k, ref.shape[1])
    if query.device.type == "cpu" and not (torch.is_grad_enabled() and (query.requires_grad or ref.requires_grad)):
        dt = torch.promote_types(torch.promote_types(query.dtype, ref.dtype), torch.float32)
        q = query.detach().to(dt).contiguous().numpy()
        r = ref.detach().to(dt).contiguous().numpy()
        idx, d2 = _knn_kernel()(q, r, k)
        return torch.from_numpy(idx), torch.from_numpy(d2)
    return _knn_torch(query, ref, k, chunk)


def _knn_torch(query: torch.Tensor, ref: torch.Tensor, k: int, chunk: int = 2048
               ) -> tuple[torch.Tensor, torch.Tensor]:
    k = min(k, ref.shape[1])
    idx_out, d_out = [], []
    # Float32 even under bf16 autocast: |q|² - 2 q·r + |r|² cancels, and a bf16 q·r (8 bits of mantissa) would be off
    # by about a square metre at 20 m range, which picks the wrong neighbours.
    with torch.autocast(device_type=query.device.type, enabled=False):
        dt = torch.promote_types(torch.promote_types(query.dtype, ref.dtype), torch.float32)
        query, ref = query.to(dt), ref.to(dt)
        ref_sq = (ref * ref).sum(-1).unsqueeze(1)  # B, 1, N
        for start in range(0, query.shape[1], chunk):
            q = query[:, start:start + chunk]
            # |q - r|² = |q|² - 2 q·r + |r|²; clamp the round-off below zero.
            d2 = ((q * q).sum(-1, keepdim=True) - 2 * q @ ref.transpose(1, 2) + ref_sq).clamp_min(0)
            d, i = d2.topk(k, dim=-1, largest=False)
            idx_out.append(i)
            d_out.append(d)
    return torch.cat(idx_out, 1), torch.cat(d_out, 1)


@functools.cache
def _knn_kernel() -> Callable[[np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]]:
    """Brute-force k nearest neighbours compiled with numba: each query keeps a sorted list of its ``k`` best.

    For the lite preset's searches (512 x 4096 and 4096 x 512 points per frame) the torch version spends most of its
    time in ``topk`` over the full distance rows; this one is about 3x faster on a CPU and needs no distance matrix.
    Ties keep the lower reference index first.
    """
    import numba

    @numba.njit(cache=False, parallel=False, fastmath=False)
    def search(q: np.ndarray, r: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        B, M, _ = q.shape
        N = r.shape[1]
        idx = np.zeros((B, M, k), np.int64)
        dist = np.full((B, M, k), np.inf, q.dtype)
        for b in range(B):
            for i in range(M):
                qx, qy, qz = q[b, i, 0], q[b, i, 1], q[b, i, 2]
                bd = dist[b, i]
                bi = idx[b, i]
                for j in range(N):
                    dx = qx - r[b, j, 0]
                    dy = qy - r[b, j, 1]
                    dz = qz - r[b, j, 2]
                    d = dx * dx + dy * dy + dz * dz
                    if d < bd[k - 1]:
                        p = k - 1
                        while p > 0 and bd[p - 1] > d:
                            bd[p] = bd[p - 1]
                            bi[p] = bi[p - 1]
                            p -= 1
                        bd[p] = d
                        bi[p] = j
        return idx, dist

    return search  # type: ignore[no-any-return]


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x (B, N, C)`` gathered by ``idx (B, ...)`` -> ``(B, ..., C)``."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(B, flat.shape[1], x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def _mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for cin, cout in itertools.pairwise(widths):
        layers += [nn.Linear(cin, cout), nn.LayerNorm(cout), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class PointTransformerLayer(nn.Module):
    """Vector self-attention over the k nearest neighbours (Zhao et al., Point Transformer), with a residual.

    ``y_i = Σ_j softmax_j(γ(φ(x_i) − ψ(x_j) + δ_ij)) ⊙ (α(x_j) + δ_ij)``, ``δ_ij = θ(p_i − p_j)``; the softmax is per
    channel over the neighbours.
    """

    def __init__(self, c: int) -> None:
        super().__init__()
        self.q, self.k, self.v = nn.Linear(c, c), nn.Linear(c, c), nn.Linear(c, c)
        self.pos = nn.Sequential(nn.Linear(3, c), nn.ReLU(inplace=True), nn.Linear(c, c))
        self.attn = nn.Sequential(nn.Linear(c, c), nn.ReLU(inplace=True), nn.Linear(c, c))
        self.out = nn.Linear(c, c)
        self.norm = nn.LayerNorm(c)

    def forward(self, x: torch.Tensor, xyz: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        # x: B, M, C; xyz: B, M, 3; nbr: B, M, k (indices into the same M points)
        q = self.q(x).unsqueeze(2)  # B, M, 1, C
        k = gather(self.k(x), nbr)  # B, M, k, C
        v = gather(self.v(x), nbr)  # B, M, k, C
        delta = self.pos(xyz.unsqueeze(2) - gather(xyz, nbr))  # B, M, k, C
        w = torch.softmax(self.attn(q - k + delta) / x.shape[-1] ** 0.5, dim=2)
        y = (w * (v + delta)).sum(2)  # B, M, C
        return self.norm(x + self.out(y))


class SetAbstraction(nn.Module):
    """FPS to ``m`` centroids, kNN grouping, shared MLP on (relative xyz, features), max-pool, then self-attention."""

    def __init__(self, m: int, k: int, cin: int, cout: int, chunk: int) -> None:
        super().__init__()
        self.m, self.k, self.chunk = m, k, chunk
        self.mlp = _mlp([cin + 3, cout, cout])
        self.attn = PointTransformerLayer(cout)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # xyz: B, N, 3; feat: B, N, Cin -> centroids B, m, 3 and features B, m, Cout
        cidx = farthest_point_sample(xyz, self.m)
        c_xyz = gather(xyz, cidx)
        nbr, _ = knn(c_xyz, xyz, self.k, self.chunk)  # B, m, k
        grouped = torch.cat([gather(xyz, nbr) - c_xyz.unsqueeze(2), gather(feat, nbr)], dim=-1)
        f = self.mlp(grouped).max(dim=2).values  # B, m, Cout
        self_nbr, _ = knn(c_xyz, c_xyz, self.k, self.chunk)
        return c_xyz, self.attn(f, c_xyz, self_nbr)


class FeaturePropagation(nn.Module):
    """Inverse-distance interpolation from the 3 nearest coarse points, concatenated with the fine skip features."""

    def __init__(self, c_coarse: int, c_fine: int, cout: int, chunk: int) -> None:
        super().__init__()
        self.chunk = chunk
        self.mlp = _mlp([c_coarse + c_fine, cout, cout])

    def forward(self, xyz_fine: torch.Tensor, feat_fine: torch.Tensor, xyz_coarse: torch.Tensor,
                feat_coarse: torch.Tensor) -> torch.Tensor:
        if xyz_coarse.shape[1] == 1:  # from the global feature: broadcast
            interp = feat_coarse.expand(-1, xyz_fine.shape[1], -1)
        else:
            idx, d2 = knn(xyz_fine, xyz_coarse, 3, self.chunk)
            w = 1.0 / (d2 + 1e-8)
            w = w / w.sum(-1, keepdim=True)
            interp = (gather(feat_coarse, idx) * w.unsqueeze(-1)).sum(2)
        return self.mlp(torch.cat([interp, feat_fine], dim=-1))


class PointEncoder(nn.Module):
    """``points (B, P, 4)`` (x, y, z in metres, intensity) -> ``F_pts (B, P, C_pts)`` and projection ``(B, P, C)``.

    Levels: per-point embedding of intensity -> SA(centroids[0]) -> SA(centroids[1]) -> ... -> global feature, then
    FP back through every level to all P points. Features are built from relative coordinates only, so a shifted
    cloud gets the same features (the misalignment is left for the BEV decoder to see).
    """

    def __init__(self, cfg: PointEncoderConfig, c_out: int) -> None:
        super().__init__()
        if len(cfg.widths) != len(cfg.centroids) + 1:
            raise ShapeError(f"points.widths needs {len(cfg.centroids) + 1} entries (embedding + one per SA level), "
                             f"got {len(cfg.widths)}")
        w = list(cfg.widths)
        self.embed = _mlp([1, w[0]])
        self.sa = nn.ModuleList(SetAbstraction(m, cfg.k, w[i], w[i + 1], cfg.chunk)
                                for i, m in enumerate(cfg.centroids))
        self.global_mlp = _mlp([w[-1] + 3, cfg.global_width])
        # FP: global -> last SA level -> ... -> first SA level -> every point.
        fp, c_prev = [], cfg.global_width
        for c_skip in reversed(w):
            fp.append(FeaturePropagation(c_prev, c_skip, max(c_skip, cfg.c_pts), cfg.chunk))
            c_prev = max(c_skip, cfg.c_pts)
        self.fp = nn.ModuleList(fp)
        self.head = nn.Linear(c_prev, cfg.c_pts)
        self.proj = nn.Linear(cfg.c_pts, c_out)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if points.dim() != 3 or points.shape[-1] != 4:
            raise ShapeError(f"points must be (B, P, 4), got {tuple(points.shape)}")
        xyz = points[..., :3].contiguous()
        levels = [(xyz, self.embed(points[..., 3:4]))]
        for sa in self.sa:
            levels.append(sa(*levels[-1]))
        l_xyz, l_feat = levels[-1]
        centre = l_xyz.mean(1, keepdim=True)
        g = self.global_mlp(torch.cat([l_xyz - centre, l_feat], -1)).max(dim=1, keepdim=True).values  # B, 1, G
        coarse_xyz, coarse = centre, g
        for fp, (fine_xyz, fine) in zip(self.fp, reversed(levels), strict=True):
            coarse = fp(fine_xyz, fine, coarse_xyz, coarse)
            coarse_xyz = fine_xyz
        f_pts = self.head(coarse)  # B, P, C_pts
        return f_pts, self.proj(F.relu(f_pts))  # B, P, C
