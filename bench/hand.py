"""Benchmark: hand forward + piecewise SDF + backward, 20 hands × 2048 points, on the CPU.

Prints milliseconds per call for the grid SDF beside the same computation by brute
force (exact signed point-to-triangle distances to every posed mesh, in torch), measured
in the same run, and the ratio to the 30 ms target.

    python bench/hand.py [--hands 20] [--points 2048] [--repeat 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from cgen_tool.hand.model import HandModel
from cgen_tool.hand.sdf import PiecewiseHandSDF

TARGET_MS = 30.0


def brute_force_sdf(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """``[B, N, 3]``, ``[B, V, 3]`` -> ``[B, N]`` exact signed distance (sign from the nearest face's normal)."""
    tri = vertices[:, faces]                                             # [B, F, 3, 3]
    a, b, c = tri.unbind(2)
    normal = torch.linalg.cross(b - a, c - a)
    out = []
    for start in range(0, points.shape[1], chunk):
        p = points[:, start:start + chunk, None]                          # [B, n, 1, 3]
        closest = _closest_on_triangles(p, a[:, None], b[:, None], c[:, None])
        diff = p - closest
        dist = diff.norm(dim=-1)                                          # [B, n, F]
        best = dist.argmin(-1)
        d = dist.gather(-1, best[..., None])[..., 0]
        n = normal[torch.arange(len(normal))[:, None], best]
        side = (diff.gather(2, best[..., None, None].expand(-1, -1, 1, 3))[:, :, 0] * n).sum(-1)
        out.append(torch.where(side < 0, -d, d))
    return torch.cat(out, 1)


def _closest_on_triangles(p, a, b, c):
    """Closest point on each triangle to each point (Ericson's region tests, vectorised)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp, cp = p - b, p - c
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = (va + vb + vc).clamp(min=1e-20)
    v, w = vb / denom, vc / denom
    result = a + ab * v[..., None] + ac * w[..., None]                   # interior
    t_ab = (d1 / (d1 - d3).clamp(min=1e-20)).clamp(0, 1)
    t_ac = (d2 / (d2 - d6).clamp(min=1e-20)).clamp(0, 1)
    t_bc = ((d4 - d3) / ((d4 - d3) + (d5 - d6)).clamp(min=1e-20)).clamp(0, 1)
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    edge_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    result = torch.where(edge_ab[..., None], a + ab * t_ab[..., None], result)
    result = torch.where(edge_ac[..., None], a + ac * t_ac[..., None], result)
    result = torch.where(edge_bc[..., None], b + (c - b) * t_bc[..., None], result)
    result = torch.where(((d1 <= 0) & (d2 <= 0))[..., None], a, result)
    result = torch.where(((d3 >= 0) & (d4 <= d3))[..., None], b, result)
    result = torch.where(((d6 >= 0) & (d5 <= d6))[..., None], c, result)
    return result


def time_ms(fn, repeat: int) -> float:
    fn()
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1000)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hands", type=int, default=20)
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--brute-hands", type=int, default=1, help="hands for the (slow) brute-force reference")
    args = parser.parse_args()

    hand = HandModel.builtin()
    sdf = PiecewiseHandSDF(hand)
    g = torch.Generator().manual_seed(0)
    pose = hand.project_to_limits(torch.randn(args.hands, 48, generator=g) * 0.3).requires_grad_(True)
    points = torch.randn(args.hands, args.points, 3, generator=g) * 0.04 + torch.tensor([0.09, -0.02, 0.0])

    def grid_call(cutoff=None):
        pose.grad = None
        posed = hand.skin(pose)
        loss = sdf.part_distances(points, posed, cutoff=cutoff).relu().sum()
        loss.backward()

    few = args.brute_hands

    def brute_call():
        pose.grad = None
        posed = hand.skin(pose[:few])
        loss = brute_force_sdf(points[:few], posed.vertices, hand.faces).relu().sum()
        loss.backward()

    grid = time_ms(grid_call, args.repeat)
    pruned = time_ms(lambda: grid_call(0.02), args.repeat)
    brute = time_ms(brute_call, 1) * args.hands / few
    print(f"threads {torch.get_num_threads()}, {args.hands} hands x {args.points} points, forward + SDF + backward")
    print(f"piecewise grid SDF : {grid:8.1f} ms/call (every point in all 16 parts)")
    print(f"  pruned at 2 cm   : {pruned:8.1f} ms/call (parts beyond 2 cm by bounding sphere, as the solver does)")
    print(f"brute force (exact): {brute:8.1f} ms/call (measured on {few} hand(s), scaled to {args.hands})")
    print(f"speed-up vs brute force: {brute / grid:.0f}x (pruned {brute / pruned:.0f}x); "
          f"pruned / {TARGET_MS:.0f} ms target = {pruned / TARGET_MS:.2f}")


if __name__ == "__main__":
    main()
