"""Piecewise signed distance of a posed hand: one SDF per part, in that part's rest frame.

Each of the 16 parts moves rigidly with its joint, so a query point is carried back
into rest coordinates by its part's inverse transform and looked up in a precomputed
grid with trilinear interpolation. This is fast, batched over hands and points, and
differentiable in both the points and the pose (through the joint transforms).

Per part ``b`` and rest-space point ``x`` the grid stores
    -dist(x, hand surface)      if x is inside the closed hand and part b is the nearest part,
    +dist(x, part b's surface)  otherwise,
so the minimum over parts is the hand's signed distance at rest, and near a posed
hand it agrees with the skinned mesh to about a millimetre (see tests/test_hand_sdf.py).
Outside a part's grid the value grows with the distance to the grid box, which keeps
far points positive and their gradient pointing back towards the part.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch
import torch.nn.functional as F

from .hand_asset import JOINT_PARENTS, NUM_JOINTS
from .hand_model import HandModel, HandPose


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

    The 16 grids are stacked along depth into one atlas volume, so a single
    ``grid_sample`` call looks every point up in every part at once, and the whole
    chain world -> part rest frame -> atlas coordinates is one affine map per part.

    Args:
        hand: the hand model (right or left).
        shape: ``[1, S]`` shape parameters, or None for the default shape.
        resolution: grid points per axis and part.
        margin: metres of free space around each part's box covered by the grid.
        seam: inside the hand, a part also claims points this close to its own surface
            across the seam to its neighbour, so the wedge a bent joint opens on its
            outer side stays inside the hand.
    """

    def __init__(self, hand: HandModel, shape: torch.Tensor | None = None, resolution: int = 40,
                 margin: float = 0.02, seam: float = 0.006):
        self.hand = hand
        self.resolution = r = resolution
        rest_vertices, rest_joints = hand.rest(shape, 1)
        verts = rest_vertices[0].detach().cpu().numpy().astype(np.float64)
        faces = hand.faces.cpu().numpy()
        face_part = _face_labels(faces, hand.part_labels.cpu().numpy())
        neighbours = _part_neighbours()

        whole = _scene(verts, faces)
        lows, highs, grids, centres, radii = [], [], [], [], []
        for part in range(NUM_JOINTS):
            part_faces = faces[face_part == part]
            pv = verts[np.unique(part_faces)]
            low, high = pv.min(0) - margin, pv.max(0) + margin
            axes = [np.linspace(low[k], high[k], r) for k in range(3)]
            zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")  # grid_sample order D,H,W
            query = o3d.core.Tensor(np.stack([xx, yy, zz], -1).reshape(-1, 3).astype(np.float32))
            part_dist = _scene(verts, part_faces).compute_distance(query).numpy()
            signed = whole.compute_signed_distance(query).numpy()
            nearest = face_part[whole.compute_closest_points(query)["primitive_ids"].numpy()]
            owned = (nearest == part) | (np.isin(nearest, neighbours[part]) & (part_dist < seam))
            values = np.where((signed < 0) & owned, signed, part_dist)
            grids.append(values.reshape(r, r, r))
            centre = (pv.min(0) + pv.max(0)) / 2
            centres.append(centre)
            radii.append(np.linalg.norm(pv - centre, axis=1).max())
            lows.append(low)
            highs.append(high)
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=hand.dtype, device=hand.device)  # noqa: E731
        self.atlas = t(np.concatenate(grids))[None, None]        # [1, 1, 16 R, R, R]
        low, high = t(np.stack(lows)), t(np.stack(highs))        # [16, 3] part boxes, rest frame
        self.rest_joints = rest_joints[0].detach()

        # Rest coordinates -> atlas coordinates in [-1, 1]: x, y span each box; depth stacks parts.
        depth = NUM_JOINTS * r - 1
        part_index = torch.arange(NUM_JOINTS, dtype=hand.dtype, device=hand.device)
        scale = 2.0 / (high - low)
        scale[:, 2] *= (r - 1) / depth
        offset = -1.0 - low * scale
        offset[:, 2] += 2.0 * part_index * r / depth
        self.scale, self.offset = scale, offset                   # unit = rest * scale + offset
        self.unit_low = offset + low * scale                      # each part's slab in the atlas
        self.unit_high = offset + high * scale
        self.metres_per_unit = 1.0 / scale
        # Bounding sphere of each part at rest: |x - centre| - radius never exceeds its distance.
        self.sphere_centres, self.sphere_radii = t(np.stack(centres)), t(np.array(radii))

    def part_distances(self, points: torch.Tensor, posed: HandPose, cutoff: float | None = None) -> torch.Tensor:
        """``[B, N, 3]`` points and a posed batch of B hands -> ``[B, N, 16]`` per-part SDF (metres).

        With ``cutoff``, parts whose bounding sphere is further than ``cutoff`` from a point
        are not looked up: their entry is the sphere's distance, a lower bound that is
        positive and pulls towards the part. Penetration and close contact stay exact, and
        most of the work is skipped.
        """
        b, n, _ = points.shape
        # rest = R^T (x - P) + J per part; fold in the atlas scale: unit = x @ M + c.
        m = posed.joint_rotations * self.scale[None, :, None, :]                           # [B, 16, 3, 3]
        c = self.offset + (self.rest_joints[None] * self.scale
                           - (posed.joint_positions[..., None, :] @ m)[..., 0, :])          # [B, 16, 3]
        unit = (points @ m.permute(0, 2, 1, 3).reshape(b, 3, NUM_JOINTS * 3)).reshape(b, n, NUM_JOINTS, 3) + c[:, None]
        if cutoff is None:
            return self._lookup(unit, slice(None))

        centres = posed.joint_positions + ((self.sphere_centres - self.rest_joints)[None, :, None, :]
                                           @ posed.joint_rotations.transpose(-1, -2))[..., 0, :]  # [B, 16, 3]
        bound = torch.cdist(points, centres) - self.sphere_radii                         # [B, N, 16]
        near = bound < cutoff
        part = torch.arange(NUM_JOINTS, device=points.device).expand_as(near)[near]
        return bound.masked_scatter(near, self._lookup(unit[near], part))

    def _lookup(self, unit: torch.Tensor, part) -> torch.Tensor:
        """Atlas coordinates ``[..., 3]`` of the given parts -> SDF values ``[...]``."""
        low, high = self.unit_low[part], self.unit_high[part]
        inside = torch.maximum(torch.minimum(unit, high), low)
        beyond = ((unit - inside) * self.metres_per_unit[part]).square().sum(-1).add(1e-12).sqrt()
        grid = inside.reshape(1, 1, 1, -1, 3)
        values = F.grid_sample(self.atlas, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return values.reshape(beyond.shape) + beyond

    def __call__(self, points: torch.Tensor, posed: HandPose) -> torch.Tensor:
        """``[B, N]`` signed distance to the whole hand (the minimum over parts)."""
        return self.part_distances(points, posed).min(-1).values


def _part_neighbours() -> list[list[int]]:
    """Parts that share a joint with each part (parent and children)."""
    out = [[] for _ in range(NUM_JOINTS)]
    for child, parent in enumerate(JOINT_PARENTS):
        if parent >= 0:
            out[child].append(parent)
            out[parent].append(child)
    return out
