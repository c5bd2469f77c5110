"""PointNet++ (single-scale grouping) in plain torch, sized and written for the CPU.

ContactGen's shared object backbone (supplementary, "Network architecture") is the
PointNet++ SSG segmentation network: three set-abstraction (SA) layers, the last one
global, then three feature-propagation (FP) layers back to the input points:

    SA(512, r1, [64, 128]) -> SA(128, r2, [128, 256]) -> SA([256, 512])
    -> FP(512, 256) -> FP(256, 128) -> FP(128, 64)

Conventions (all tensors are batch-first and channels-last, float32 unless said):

    xyz       [B, N, 3]      point positions (metres, object centred)
    features  [B, N, C]      per-point features, or ``None``
    idx       [B, S] / [B, S, K]  int64 indices into the N points

The "shared MLP" of PointNet is a 1x1 convolution over points; here it is
:class:`SharedMLP`, an ``nn.Linear`` over the last (channel) axis of a channels-last
tensor, which is the same maths as a 1x1 convolution and runs as one GEMM per layer on
the CPU without layout permutes.

The neighbourhood searches are written for speed without custom kernels:

- :func:`farthest_point_sample` loops over the samples (inherently sequential) but is
  vectorised over batch and points and starts at a fixed index (deterministic); each
  step is a handful of contiguous array operations (numpy on the CPU, torch elsewhere).
- :func:`ball_query` takes, for each centroid, the ``nsample`` nearest points within the
  radius (the centroid itself first), padding with that first neighbour when the ball
  holds fewer points. Choosing the nearest ones rather than the first ones in storage
  order makes the result independent of how the points happen to be ordered. On the
  CPU it and the 3-NN search of feature propagation use scipy's KD-tree (several times
  faster than a dense distance matrix and top-k); on a GPU the dense form.

Two exact rewrites of the first MLP layer save most of the grouping cost: a set
abstraction applies the feature part of its first layer to the N input points before
grouping (``W [offset, f_j] = W_o offset + (W f)_j``), and a feature propagation applies
its first layer to the S sparse points before interpolating (interpolation is linear
with weights summing to one). Gathers use ``F.embedding``, whose backward is several
times faster on the CPU than that of advanced indexing.

FPS, ball query and 3-NN only compare distances, so their results do not change when
the object is rotated or translated; only the grouped coordinates and features do.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import nn

from cgen_tool.core.sampling import farthest_point_sample

# --------------------------------------------------------------------------- geometry


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared distances: ``a [B, S, 3]``, ``b [B, N, 3]`` -> ``[B, S, N]``.

    Computed as ``|a|² + |b|² - 2 a·b`` with one batched GEMM; tiny negative values from
    rounding are clamped to 0.
    """
    d = torch.baddbmm((b * b).sum(-1).unsqueeze(1), a, b.transpose(1, 2), alpha=-2.0)
    return d.add_((a * a).sum(-1).unsqueeze(-1)).clamp_(min=0.0)


def _knn_numpy(points: np.ndarray, queries: np.ndarray, k: int, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """Per batch element, the k nearest ``points [B, N, 3]`` to ``queries [B, S, 3]`` within
    ``bound`` (a KD-tree): distances ``[B, S, k]`` (inf where none) and indices."""
    bsz, s, _ = queries.shape
    dist = np.empty((bsz, s, k), dtype=np.float64)
    idx = np.empty((bsz, s, k), dtype=np.int64)
    for b in range(bsz):
        d, i = cKDTree(points[b]).query(queries[b], k=k, distance_upper_bound=bound)
        dist[b], idx[b] = d.reshape(s, k), i.reshape(s, k)
    return dist, idx


@torch.no_grad()
def knn(xyz: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest points: ``xyz [B, N, 3]``, ``queries [B, S, 3]`` ->
    ``(distance [B, S, k], idx [B, S, k])``, nearest first (``k <= N``)."""
    if xyz.device.type == "cpu":
        d, i = _knn_numpy(xyz.detach().double().numpy(), queries.detach().double().numpy(), k, np.inf)
        return torch.from_numpy(d).to(xyz.dtype), torch.from_numpy(i)
    d2, i = square_distance(queries, xyz).topk(k, dim=-1, largest=False, sorted=True)
    return d2.sqrt(), i


@torch.no_grad()
def ball_query(radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    """Neighbours within ``radius``: ``xyz [B, N, 3]``, centroids ``new_xyz [B, S, 3]`` -> ``[B, S, nsample]``.

    For each centroid, the (up to) ``nsample`` nearest points at distance <= ``radius``,
    nearest first. Balls with fewer points are padded with the first (nearest)
    neighbour, which for centroids taken from ``xyz`` is the centroid itself. A centroid
    with no point in its ball at all gets its nearest point regardless of distance.
    On the CPU a KD-tree (scipy) answers; elsewhere a brute-force distance matrix.
    """
    n = xyz.shape[1]
    k = min(nsample, n)
    if xyz.device.type == "cpu":
        d, i = _knn_numpy(xyz.detach().double().numpy(), new_xyz.detach().double().numpy(), k, radius * (1 + 1e-9))
        missing = np.isinf(d)
        if missing[..., 0].any():                                     # empty ball: take the nearest point
            _, nearest = _knn_numpy(xyz.detach().double().numpy(), new_xyz.detach().double().numpy(), 1, np.inf)
            i[..., 0] = np.where(missing[..., 0], nearest[..., 0], i[..., 0])
        idx = torch.from_numpy(np.where(missing, i[..., :1], i))
    else:
        idx = _ball_query_dense(radius, k, xyz, new_xyz)
    if k < nsample:                                                    # fewer points than nsample
        idx = torch.cat([idx, idx[..., :1].expand(*idx.shape[:-1], nsample - k)], dim=-1)
    return idx.to(xyz.device)


def _ball_query_dense(radius: float, k: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    near_d, near_i = square_distance(new_xyz, xyz).topk(k, dim=-1, largest=False, sorted=True)
    return torch.where(near_d <= radius * radius, near_i, near_i[..., :1])


def index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather rows: ``points [B, N, C]``, ``idx [B, ...]`` -> ``[B, ..., C]`` (differentiable)."""
    bsz, n, c = points.shape
    offset = (torch.arange(bsz, device=points.device) * n).view(bsz, *([1] * (idx.dim() - 1)))
    # an embedding lookup: same result as advanced indexing, with a much faster backward on the CPU
    return F.embedding(idx + offset, points.reshape(bsz * n, c))


def three_nn_interpolate(xyz_dense: torch.Tensor, xyz_sparse: torch.Tensor,
                         features_sparse: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation from the 3 nearest sparse points.

    ``xyz_dense [B, N, 3]``, ``xyz_sparse [B, S, 3]``, ``features_sparse [B, S, C]`` ->
    ``[B, N, C]``. Weights are ``1 / (d + 1e-8)`` normalised to sum 1 (``d`` Euclidean).
    With ``S == 1`` the single feature is broadcast; with ``S == 2`` two neighbours are used.
    """
    bsz, n, _ = xyz_dense.shape
    s = xyz_sparse.shape[1]
    if s == 1:
        return features_sparse.expand(bsz, n, features_sparse.shape[-1])
    with torch.no_grad():
        dist, idx = knn(xyz_sparse, xyz_dense, min(3, s))
        weight = 1.0 / (dist + 1e-8)
        weight = weight / weight.sum(-1, keepdim=True)                # [B, N, k]
    return (index_points(features_sparse, idx) * weight.unsqueeze(-1)).sum(-2)


# --------------------------------------------------------------------------- layers


class GroupNormLast(nn.Module):
    """GroupNorm for channels-last tensors ``[B, ..., C]``: statistics per sample and group
    over all points, so results do not depend on the rest of the batch."""

    def __init__(self, groups: int, channels: int, eps: float = 1e-5):
        super().__init__()
        if channels % groups:
            raise ValueError(f"{channels} channels do not split into {groups} groups")
        self.groups, self.eps = groups, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        g = x.reshape(shape[0], -1, self.groups, shape[-1] // self.groups)
        var, mean = torch.var_mean(g, dim=(1, 3), keepdim=True, unbiased=False)
        g = (g - mean) * torch.rsqrt(var + self.eps)
        return g.reshape(shape) * self.weight + self.bias


class _BatchNormLast(nn.BatchNorm1d):
    """BatchNorm over every leading axis of a channels-last tensor ``[..., C]``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return super().forward(x.reshape(-1, x.shape[-1])).reshape(x.shape)


def make_norm(kind: str, channels: int) -> nn.Module:
    """``"batch"`` (BatchNorm), ``"group"`` (GroupNorm, 8 groups or fewer) or ``"none"``."""
    if kind == "batch":
        return _BatchNormLast(channels)
    if kind == "group":
        groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
        return GroupNormLast(groups, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r} (batch, group or none)")


class SharedMLP(nn.Module):
    """PointNet's shared MLP (1x1 convolutions) on channels-last tensors ``[B, ..., C_in]``.

    Each layer is Linear -> norm -> activation (ReLU, or LeakyReLU(slope) with
    ``leaky=slope``). With ``last_act=False`` the final layer is a plain Linear with a bias
    (an output head). Output ``[B, ..., widths[-1]]``.
    """

    def __init__(self, in_channels: int, widths: Sequence[int], norm: str = "batch",
                 leaky: float | None = None, last_act: bool = True):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, w in enumerate(widths):
            last = i == len(widths) - 1
            if last and not last_act:
                layers.append(nn.Linear(c, w))
            else:
                layers.append(nn.Linear(c, w, bias=norm == "none"))
                layers.append(make_norm(norm, w))
                layers.append(nn.LeakyReLU(leaky) if leaky is not None else nn.ReLU())
            c = w
        self.net = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class _Head(nn.Module):
    """Norm + activation after a first layer computed piecewise, then the remaining layers."""

    def __init__(self, first: int, widths: Sequence[int], norm: str):
        super().__init__()
        self.norm = make_norm(norm, first)
        self.act = nn.ReLU()
        self.rest = SharedMLP(first, widths, norm) if widths else nn.Identity()
        self.out_channels = widths[-1] if widths else first

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.rest(self.act(self.norm(x)))


class SetAbstraction(nn.Module):
    """Set abstraction with single-scale grouping.

    ``npoint`` centroids by FPS, ``nsample`` neighbours within ``radius`` each, the
    neighbours' offsets to their centroid (divided by ``radius``) concatenated with their
    features, a shared MLP, and a max-pool over each group.

    The MLP's first layer is linear, so ``W [offset, f_j] = W_o offset + (W_f f)_j``: the
    feature part is applied once per input point before grouping instead of once per
    (centroid, neighbour) pair, the same numbers for about ``nsample * npoint / N`` times
    less work.

    forward: ``xyz [B, N, 3]``, ``features [B, N, C] | None`` ->
    ``(new_xyz [B, npoint, 3], new_features [B, npoint, widths[-1]], centroid_idx [B, npoint])``.
    """

    def __init__(self, npoint: int, radius: float, nsample: int, in_channels: int,
                 widths: Sequence[int], norm: str = "batch"):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        bias = norm == "none"
        self.offset_proj = nn.Linear(3, widths[0], bias=bias)
        self.feature_proj = nn.Linear(in_channels, widths[0], bias=False) if in_channels else None
        self.head = _Head(widths[0], widths[1:], norm)
        self.out_channels = self.head.out_channels

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None):
        centroids = farthest_point_sample(xyz, min(self.npoint, xyz.shape[1]))
        new_xyz = index_points(xyz, centroids)                          # [B, S, 3]
        group = ball_query(self.radius, self.nsample, xyz, new_xyz)    # [B, S, K]
        offsets = (index_points(xyz, group) - new_xyz.unsqueeze(2)) / self.radius
        x = self.offset_proj(offsets)                                   # [B, S, K, W0]
        if self.feature_proj is not None and features is not None:
            x = x + index_points(self.feature_proj(features), group)
        return new_xyz, self.head(x).max(dim=2).values, centroids


class GlobalSetAbstraction(nn.Module):
    """The last SA layer: one group of all points (coordinates + features), shared MLP, max-pool.

    forward: ``xyz [B, N, 3]``, ``features [B, N, C]`` -> ``[B, widths[-1]]``.
    """

    def __init__(self, in_channels: int, widths: Sequence[int], norm: str = "batch"):
        super().__init__()
        self.mlp = SharedMLP(in_channels + 3, widths, norm)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None) -> torch.Tensor:
        x = xyz if features is None else torch.cat([xyz, features], -1)
        return self.mlp(x).max(dim=1).values


class FeaturePropagation(nn.Module):
    """Feature propagation: 3-NN inverse-distance interpolation of the sparse level's
    features onto the dense points, concatenated with the dense level's own (skip)
    features, then a unit PointNet (shared MLP).

    Interpolation is linear with weights summing to one, so the unit PointNet's first
    layer is applied to the sparse features before interpolating them
    (``W interp(f) = interp(W f)``): the same result on S instead of N points.

    forward: ``xyz_dense [B, N, 3]``, ``xyz_sparse [B, S, 3]``, ``features_dense [B, N, C1] | None``,
    ``features_sparse [B, S, C2]`` -> ``[B, N, widths[-1]]``.
    """

    def __init__(self, dense_channels: int, sparse_channels: int, widths: Sequence[int], norm: str = "batch"):
        super().__init__()
        self.sparse_proj = nn.Linear(sparse_channels, widths[0], bias=norm == "none")
        self.dense_proj = nn.Linear(dense_channels, widths[0], bias=False) if dense_channels else None
        self.head = _Head(widths[0], widths[1:], norm)
        self.out_channels = self.head.out_channels

    def forward(self, xyz_dense, xyz_sparse, features_dense, features_sparse):
        x = three_nn_interpolate(xyz_dense, xyz_sparse, self.sparse_proj(features_sparse))
        if self.dense_proj is not None and features_dense is not None:
            x = x + self.dense_proj(features_dense)
        return self.head(x)


# --------------------------------------------------------------------------- backbone


class PointNet2SSG(nn.Module):
    """PointNet++ SSG segmentation backbone on object points with normals.

    ``sa``: one ``(npoint, radius, nsample, widths)`` per local SA layer (the paper has
    two); ``global_widths``: the global SA layer; ``fp``: one width tuple per FP layer,
    from the coarsest level back to the input points (one more than ``sa``).

    forward: ``obj [B, N, 6]`` (xyz + unit normal) ->
    ``(per_point [B, N, fp[-1][-1]], global [B, global_widths[-1]])``.
    The input level's features are the 6 input channels themselves.
    """

    def __init__(self, sa: Sequence[tuple[int, float, int, Sequence[int]]], global_widths: Sequence[int],
                 fp: Sequence[Sequence[int]], norm: str = "batch", in_features: int = 3):
        super().__init__()
        if len(fp) != len(sa) + 1:
            raise ValueError(f"need {len(sa) + 1} FP layers for {len(sa)} local SA layers, got {len(fp)}")
        self.in_features = in_features
        self.sa = nn.ModuleList()
        level_channels = [3 + in_features]          # channels stored at each level, input first
        c = in_features
        for npoint, radius, nsample, widths in sa:
            layer = SetAbstraction(npoint, radius, nsample, c, widths, norm)
            self.sa.append(layer)
            c = layer.out_channels
            level_channels.append(c)
        self.global_sa = GlobalSetAbstraction(c, global_widths, norm)
        self.global_channels = self.global_sa.out_channels
        self.fp = nn.ModuleList()
        c = self.global_channels
        for skip, widths in zip(reversed(level_channels), fp):
            layer = FeaturePropagation(skip, c, widths, norm)
            self.fp.append(layer)
            c = layer.out_channels
        self.point_channels = c

    def forward(self, obj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if obj.dim() != 3 or obj.shape[-1] != 3 + self.in_features:
            raise ValueError(f"expected obj [B, N, {3 + self.in_features}], got {list(obj.shape)}")
        xyz = obj[..., :3].contiguous()
        levels = [(xyz, obj)]                        # (xyz, features) per level; input level keeps xyz+normal
        features: torch.Tensor | None = obj[..., 3:]
        for layer in self.sa:
            xyz, features, _ = layer(xyz, features)
            levels.append((xyz, features))
        glob = self.global_sa(xyz, features)         # [B, G]
        sparse_xyz, sparse_features = xyz[:, :1], glob.unsqueeze(1)   # the global level: one "point"
        for layer, (dense_xyz, dense_features) in zip(self.fp, reversed(levels)):
            sparse_features = layer(dense_xyz, sparse_xyz, dense_features, sparse_features)
            sparse_xyz = dense_xyz
        return sparse_features, glob
