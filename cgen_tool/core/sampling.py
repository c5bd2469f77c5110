"""Farthest point sampling: an even spread of a point cloud's points, deterministic.

PointNet++ picks its set-abstraction centres with it, and the contact solver picks the
object points it watches."""

from __future__ import annotations

import numpy as np
import torch


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, npoint: int, start: int = 0) -> torch.Tensor:
    """Farthest point sampling: ``xyz [B, N, 3]`` -> indices ``[B, npoint]`` (int64).

    Every sequence starts at point ``start`` (deterministic); each next point is the one
    farthest from all points chosen so far. ``npoint`` must
    not exceed N. On the CPU the loop runs in numpy (about half the per-step overhead of
    torch's small kernels); elsewhere in torch. Both give the same indices.
    """
    bsz, n, _ = xyz.shape
    if not 0 <= start < n:
        raise ValueError(f"start index {start} outside 0..{n - 1}")
    if npoint > n:
        raise ValueError(f"cannot sample {npoint} of {n} points")
    if xyz.device.type == "cpu":
        return torch.from_numpy(_fps_numpy(xyz.detach().float().numpy(), npoint, start))
    return _fps_torch(xyz.detach(), npoint, start)


def _fps_torch(xyz: torch.Tensor, npoint: int, start: int) -> torch.Tensor:
    bsz, n, _ = xyz.shape
    coords = xyz.permute(2, 0, 1).contiguous()                    # [3, B, N]
    flat = xyz.reshape(bsz * n, 3)
    offset = torch.arange(bsz, device=xyz.device) * n
    nearest = torch.full((bsz, n), float("inf"), dtype=xyz.dtype, device=xyz.device)
    farthest = torch.full((bsz,), start, dtype=torch.long, device=xyz.device)
    chosen = []
    for _ in range(npoint):
        chosen.append(farthest)
        centre = flat.index_select(0, farthest + offset).t().unsqueeze(-1)   # [3, B, 1]
        torch.minimum(nearest, (coords - centre).square_().sum(0), out=nearest)
        farthest = nearest.argmax(-1)
    return torch.stack(chosen, 1)


def _fps_numpy(xyz: np.ndarray, npoint: int, start: int) -> np.ndarray:
    bsz, n, _ = xyz.shape
    x, y, z = (np.ascontiguousarray(xyz[..., i]) for i in range(3))   # [B, N] each
    rows = np.arange(bsz)
    nearest = np.full((bsz, n), np.inf, dtype=np.float32)
    chosen = np.empty((bsz, npoint), dtype=np.int64)
    farthest = np.full(bsz, start, dtype=np.int64)
    d = np.empty((bsz, n), dtype=np.float32)
    t = np.empty((bsz, n), dtype=np.float32)
    for i in range(npoint):
        chosen[:, i] = farthest
        np.subtract(x, x[rows, farthest][:, None], out=d)
        np.multiply(d, d, out=d)
        np.subtract(y, y[rows, farthest][:, None], out=t)
        np.multiply(t, t, out=t)
        d += t
        np.subtract(z, z[rows, farthest][:, None], out=t)
        np.multiply(t, t, out=t)
        d += t
        np.minimum(nearest, d, out=nearest)
        farthest = nearest.argmax(1)
    return chosen
