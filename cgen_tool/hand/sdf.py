"""Piecewise signed distance of a posed hand: one SDF per part, in that part's rest frame.

Each of the 16 parts moves with its joint, so a query point is carried back into rest
coordinates by its part's inverse transform and looked up in a precomputed grid with
trilinear interpolation. This is fast, batched over hands and points, and
differentiable in both the points and the pose (through the joint transforms).

Per part ``b`` and rest-space point ``x``, with ``d`` the distance to the hand surface and
``d_b`` the distance to part b's surface, the grid stores
    d_b                      outside the closed hand,
    -d                       inside, where part b is the nearest part (or a neighbour's
                             point within ``seam`` of b),
    -d + claim * (d_b - d)   elsewhere inside,
so the minimum over parts is the hand's signed distance at rest, and each part's value is
continuous across the boundaries between parts deep inside the hand (a jump there would
open a positive gap once interpolated). Outside a part's grid the value grows with the
distance to the grid box, which keeps far points positive and their gradient pointing
back towards the part.

Near a joint the skin is not rigid: linear blend skinning (LBS) mixes the transforms of
the joints that weigh on it, so a bent joint pulls the skin in on its inner side and
stretches it on the outer side, where rigid parts would claim too much or too little.
There a part first moves its rest point by one fixed-point step of inverse skinning,
``x <- x - T_b^-1 (LBS(x) - T_b x)``, with the skin weights of the joints that blend into
the part stored in a second grid. Away from joints those weights are zero, the step is
the identity and costs nothing. Posed, the result agrees with the skinned mesh to about
a millimetre (see tests/test_hand_sdf.py).
"""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import torch
import torch.nn.functional as F

from cgen_tool.core.hand_layout import JOINT_PARENTS, NUM_JOINTS
from cgen_tool.hand.model import HandModel, HandPose


def _face_labels(faces: np.ndarray, vertex_labels: np.ndarray) -> np.ndarray:
    """Majority vertex label of each face (the first vertex's label on a three-way tie)."""
    lab = vertex_labels[faces]
    out = lab[:, 0].copy()
    out[lab[:, 1] == lab[:, 2]] = lab[lab[:, 1] == lab[:, 2], 1]
    return out


def _scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene


class PiecewiseHandSDF:
    """Per-part SDF grids of one hand at one shape.

    Each part's ``R^3`` grid is addressed in voxel coordinates ``v = (rest - low) / cell``.
    All grids share one 2-D image, row ``part * R + y`` and column ``z * R + x``, so a
    trilinear lookup is two bilinear ``grid_sample`` taps (z slices ``k`` and ``k + 1``)
    blended by the fraction of ``z``: one call for every point in every part, and on the
    CPU about twice as fast as the 3-D sampler.

    Args:
        hand: the hand model (right or left).
        shape: ``[1, S]`` shape parameters, or None for the default shape.
        resolution: grid points per axis and part.
        margin: metres of free space around each part's box covered by the grid.
        seam: inside the hand, a part also claims points this close to its own surface
            across the seam to its neighbour, so the wedge a bent joint opens on its
            outer side stays inside the hand.
        claim: slope of a part's value inside the hand where another part is nearer;
            the larger, the less a part claims beyond its own region.
        reach: metres from its own surface over which a part follows the skin weights
            (the inverse-skinning step fades out linearly up to this distance).
        blend_threshold: a joint blends into a part where it weighs more than this on
            one of the part's vertices.
    """

    def __init__(self, hand: HandModel, shape: torch.Tensor | None = None, resolution: int = 40,
                 margin: float = 0.02, seam: float = 0.004, claim: float = 8.0, reach: float = 0.012,
                 blend_threshold: float = 0.05):
        self.hand = hand
        self.resolution = r = resolution
        rest_vertices, rest_joints = hand.rest(shape, 1)
        verts = rest_vertices[0].detach().cpu().numpy().astype(np.float64)
        faces = hand.faces.cpu().numpy()
        labels = hand.part_labels.cpu().numpy()
        skin_weights = hand.weights.cpu().numpy()
        face_part = _face_labels(faces, labels)
        neighbours = _part_neighbours()
        # Joints that blend into each part, padded with the part itself (whose step is zero).
        blend = [[j for j in np.flatnonzero(skin_weights[labels == part].max(0) > blend_threshold) if j != part]
                 for part in range(NUM_JOINTS)]
        k = max(map(len, blend))
        blend_joints = np.array([b + [part] * (k - len(b)) for part, b in enumerate(blend)])

        whole = _scene(verts, faces)
        lows, cells, grids, weight_grids, centres, radii = [], [], [], [], [], []
        for part in range(NUM_JOINTS):
            part_faces = faces[face_part == part]
            pv = verts[np.unique(part_faces)]
            low, high = pv.min(0) - margin, pv.max(0) + margin
            cell = (high - low) / (r - 1)
            axes = [np.linspace(low[a], high[a], r) for a in range(3)]
            zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
            query = np.stack([xx, yy, zz], -1).reshape(-1, 3)
            query_o3d = o3d.core.Tensor(query.astype(np.float32))
            part_dist = _scene(verts, part_faces).compute_distance(query_o3d).numpy()
            signed = whole.compute_signed_distance(query_o3d).numpy()
            closest = whole.compute_closest_points(query_o3d)
            face = closest["primitive_ids"].numpy()
            nearest = face_part[face]
            owned = (nearest == part) | (np.isin(nearest, neighbours[part]) & (part_dist < seam))
            inner = np.where(owned, signed, signed + claim * (part_dist + signed))
            grids.append(np.where(signed < 0, inner, part_dist).reshape(r, r, r))

            # Skin weights at the closest surface point, fading out away from the part and
            # zero outside its bounding sphere, so the step never undoes the pruning bound.
            centre, radius = _bounding_sphere(pv)
            uv = closest["primitive_uvs"].numpy()
            bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], -1)
            weights = np.einsum("qc,qcj->qj", bary, skin_weights[faces[face]])[:, blend_joints[part]]
            weights *= (blend_joints[part] != part) * (np.clip(1 - part_dist / reach, 0, 1)
                                                       * (np.linalg.norm(query - centre, axis=1) < radius))[:, None]
            weight_grids.append(weights.T.reshape(k, r, r, r))
            centres.append(centre)
            radii.append(radius + np.linalg.norm(cell))   # one cell of slack: interpolation reaches that far
            lows.append(low)
            cells.append(cell)

        t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype, device=hand.device)  # noqa: E731
        weight_grids = np.stack(weight_grids, 1)                                # [K, 16, R, R, R]
        self.sdf_image = t(_image(np.stack(grids)[None]))[None]                # [1, 1, 16 R, R R]
        self.weight_image = t(_image(weight_grids))[None]                      # [1, K, 16 R, R R]
        # Voxel cells with step weight on any of their 8 corners: the pairs that need the step.
        node = np.pad(weight_grids.sum(0) > 0, ((0, 0), (0, 1), (0, 1), (0, 1)))
        active = np.zeros((NUM_JOINTS, r, r, r), dtype=bool)
        for dz, dy, dx in np.ndindex(2, 2, 2):
            active |= node[:, dz:dz + r, dy:dy + r, dx:dx + r]
        self.active_cells = torch.as_tensor(active.reshape(-1), device=hand.device)
        self.cell_strides = t([1, r, r * r])                                    # x, y, z in the flat cell index
        self.blend_joints = torch.as_tensor(blend_joints, device=hand.device)  # [16, K]
        self.rest_joints = rest_joints[0].detach()
        self.cell = t(np.stack(cells))                                          # [16, 3] metres per voxel
        self.low = t(np.stack(lows))                                            # [16, 3] grid corner, rest frame
        # Bounding sphere of each part at rest: |x - centre| - radius never exceeds its value.
        self.sphere_centres, self.sphere_radii = t(np.stack(centres)), t(np.array(radii))

    def part_distances(self, points: torch.Tensor, posed: HandPose,
                       cutoff: float | torch.Tensor | None = None) -> torch.Tensor:
        """``[B, N, 3]`` points and a posed batch of B hands -> ``[B, N, 16]`` per-part SDF (metres).

        With ``cutoff``, parts whose bounding sphere is further than ``cutoff`` from a point
        are not looked up: their entry is the sphere's distance, a lower bound that pulls
        towards the part. Close contact stays exact and most of the work is skipped. A
        cutoff of 0 keeps the hand's depth (the minimum over parts, where negative) exact:
        a point inside the hand lies in its nearest part's sphere. ``cutoff`` may also be a
        tensor broadcastable to ``[B, N, 16]``, one per (point, part) pair; ``-inf`` skips a pair.
        """
        b, n, _ = points.shape
        # voxel = (R^T (x - P) + J - low) / cell per part, as one affine map: x @ M + c.
        m = posed.joint_rotations / self.cell[None, :, None, :]                              # [B, 16, 3, 3]
        c = (self.rest_joints - self.low) / self.cell - (posed.joint_positions[..., None, :] @ m)[..., 0, :]
        voxel = torch.baddbmm(c.reshape(b, 1, -1), points, m.permute(0, 2, 1, 3).reshape(b, 3, -1)).reshape(-1, 3)
        if cutoff is None:
            hand = torch.arange(b, device=points.device).repeat_interleave(n * NUM_JOINTS)
            part = torch.arange(NUM_JOINTS, device=points.device).repeat(b * n)
            return self._values(voxel, hand, part, posed).reshape(b, n, NUM_JOINTS)

        centres = posed.joint_positions + ((self.sphere_centres - self.rest_joints)[None, :, None, :]
                                           @ posed.joint_rotations.transpose(-1, -2))[..., 0, :]  # [B, 16, 3]
        bound = torch.cdist(points, centres) - self.sphere_radii                            # [B, N, 16]
        pair = (bound < cutoff).flatten().nonzero()[:, 0]                                  # (hand * n + point) * 16 + part
        values = self._values(voxel.index_select(0, pair), pair // (n * NUM_JOINTS), pair % NUM_JOINTS, posed)
        return bound.flatten().index_copy(0, pair, values).reshape(b, n, NUM_JOINTS)

    def _values(self, voxel: torch.Tensor, hand: torch.Tensor, part: torch.Tensor, posed: HandPose) -> torch.Tensor:
        """Rigid voxel coordinates ``[P, 3]`` of (hand, part) pairs ``[P]``, ``[P]`` -> the parts' SDF ``[P]``."""
        r = self.resolution
        inside = voxel.clamp(0, r - 1)
        beyond = torch.linalg.vector_norm((voxel - inside) * self.cell.index_select(0, part), dim=-1)
        # Flat index of each pair's voxel cell (exact in floating point, far below 2^24).
        cell = (inside.detach().floor().clamp_(max=r - 2) @ self.cell_strides).add_(part, alpha=r ** 3)
        blended = self.active_cells.index_select(0, cell.long()).nonzero()[:, 0]
        if len(blended):
            v, p = inside.index_select(0, blended), part.index_select(0, blended)
            weights = self._sample(self.weight_image, v, p)                                   # [K, S]
            k, s = weights.shape
            # Only the (joint, pair) entries with weight, about two per pair.
            joint, entry = (weights.detach() > 0).nonzero(as_tuple=True)
            group = (hand.index_select(0, blended) * NUM_JOINTS + p) * k
            step = self._skinning_step(posed).reshape(-1, 12).index_select(0, group.index_select(0, entry) + joint)
            w = weights.flatten().index_select(0, joint * s + entry)
            shift = torch.zeros(s, 12, dtype=v.dtype, device=v.device).index_add(0, entry, w[:, None] * step)
            v = v - (shift[:, :9].unflatten(-1, (3, 3)) * v[:, None, :]).sum(-1) - shift[:, 9:]
            inside = inside.index_copy(0, blended, v.clamp(0, r - 1))
        return self._sample(self.sdf_image, inside, part)[0] + beyond

    def _skinning_step(self, posed: HandPose) -> torch.Tensor:
        """``[B, 16, K, 12]``: per part b and blending joint j, the affine map ``v -> T_b^-1 T_j v - v``
        in b's voxel coordinates (3x3 then offset); the step is ``v -= sum_j w_j (...)``."""
        rot, pos = posed.joint_rotations, posed.joint_positions
        b = len(rot)
        rows = rot.transpose(-1, -2).reshape(b, 3 * NUM_JOINTS, 3)                              # R_b^T, stacked
        shift = pos - (rot @ self.rest_joints[..., None])[..., 0]                             # T_j x = R_j x + shift_j
        # All 16 x 16 maps T_b^-1 T_j = (R_b^T R_j, R_b^T (shift_j - P_b) + J_b), in two products.
        lin = (rows @ rot.transpose(1, 2).reshape(b, 3, 3 * NUM_JOINTS)).reshape(b, NUM_JOINTS, 3, NUM_JOINTS, 3)
        off = (rows @ shift.transpose(1, 2)).reshape(b, NUM_JOINTS, 3, NUM_JOINTS)
        off = off - rows.reshape(b, NUM_JOINTS, 3, 3) @ pos[..., None] + self.rest_joints[..., None]
        part = torch.arange(NUM_JOINTS, device=rot.device)[:, None]
        lin = lin.permute(0, 1, 3, 2, 4)[:, part, self.blend_joints] - torch.eye(3, dtype=rot.dtype, device=rot.device)
        off = off.permute(0, 1, 3, 2)[:, part, self.blend_joints]                              # [B, 16, K, 3]
        # In voxels v = (x - low) / cell the map is  L' v + (off + L low) / cell,  L' = L scaled by cell.
        cell, low = self.cell[:, None, :], self.low[:, None, :]
        lin_v = lin * cell[..., None, :] / cell[..., :, None]
        off_v = (off + (lin * low[..., None, :]).sum(-1)) / cell
        return torch.cat([lin_v.flatten(-2), off_v], -1)

    def _sample(self, image: torch.Tensor, voxel: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
        """Trilinear lookup of ``[1, C, 16 R, R R]`` at voxel coordinates ``[P, 3]`` in ``[0, R - 1]`` -> ``[C, P]``."""
        r = self.resolution
        x, y, z = voxel.unbind(-1)
        slab = z.detach().floor().clamp_(max=r - 2)
        column = torch.add(x, slab, alpha=r)
        column = torch.stack([column, column + r]).mul_(2 / (r * r - 1)).sub_(1)          # [2, P], in [-1, 1]
        row = torch.add(y, part, alpha=r).mul_(2 / (NUM_JOINTS * r - 1)).sub_(1)
        taps = F.grid_sample(image, torch.stack([column, row.expand(2, -1)], -1)[None], mode="bilinear",
                             align_corners=True)
        return torch.lerp(taps[0, :, 0], taps[0, :, 1], z - slab)

    def __call__(self, points: torch.Tensor, posed: HandPose) -> torch.Tensor:
        """``[B, N]`` signed distance to the whole hand (the minimum over parts)."""
        return self.part_distances(points, posed).min(-1).values


def pair_cutoffs(look_up: torch.Tensor, cutoff: float = 0.0, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Per-pair cutoffs for :meth:`PiecewiseHandSDF.part_distances`: ``cutoff`` for the
    (point, part) pairs marked in ``look_up``, -inf (skipped) for the others. The default 0
    asks only how deep points are inside those parts."""
    return torch.full(look_up.shape, -math.inf, dtype=dtype, device=look_up.device).masked_fill(look_up, cutoff)


def _bounding_sphere(points: np.ndarray, steps: int = 1000) -> tuple[np.ndarray, float]:
    """Near-minimal sphere around ``[N, 3]`` points (Badoiu-Clarkson: step towards the farthest point)."""
    centre = points.mean(0)
    for i in range(steps):
        far = points[np.argmax(np.linalg.norm(points - centre, axis=1))]
        centre = centre + (far - centre) / (i + 2)
    return centre, float(np.linalg.norm(points - centre, axis=1).max())


def _image(grids: np.ndarray) -> np.ndarray:
    """``[C, 16, R(z), R(y), R(x)]`` -> ``[C, 16 R, R R]``: row ``part * R + y``, column ``z * R + x``."""
    c, parts, r = grids.shape[:3]
    return np.ascontiguousarray(grids.transpose(0, 1, 3, 2, 4)).reshape(c, parts * r, r * r)


def _part_neighbours() -> list[list[int]]:
    """Parts that share a joint with each part (parent and children)."""
    out = [[] for _ in range(NUM_JOINTS)]
    for child, parent in enumerate(JOINT_PARENTS):
        if parent >= 0:
            out[child].append(parent)
            out[parent].append(child)
    return out
