"""Signed distance to an object, precomputed on a grid: fast, batched and differentiable.

Grasp synthesis evaluates the object's SDF at every hand vertex of dozens of hands for
hundreds of optimisation steps, and needs its gradient. Exact queries (Embree, through
Open3D's ``RaycastingScene``) are too slow for that and not differentiable, so the
distance is sampled once on a regular grid over the object's bounding box plus a
margin, and looked up with trilinear interpolation (``torch.nn.functional.grid_sample``),
which is differentiable in the query points.

Sign convention as everywhere in the project: negative inside, zero on the surface,
positive outside. Beyond the grid, the value is the grid's border value plus the
distance to the grid box, so far points stay positive and their gradient points back
towards the object.

Watertight objects get a true signed distance (inside by ray parity, a majority vote of
three rays). Open or non-manifold objects (common in artists' assets) get the unsigned
distance with the sign of ``(q - nearest point) · normal of the nearest face``, which is
right wherever the winding is consistent and the nearest feature is a face.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch
import torch.nn.functional as F
import trimesh

DEFAULT_RESOLUTION = 64
DEFAULT_MARGIN = 0.03
# Rays per inside test in the exact queries: odd, so one grazing ray cannot flip a sign.
_INSIDE_RAYS = 3


def _scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


class ObjectSDF:
    """The signed distance of one object, on a grid with cubic cells.

    Args:
        vertices: ``[V, 3]`` metres. faces: ``[F, 3]`` triangle indices.
        resolution: grid points along the longest side of the box; the other sides get
            as many as cubic cells need (so at most ``resolution³`` points in all).
        margin: metres of free space around the object's bounding box covered by the grid.
        dtype, device: of the grid and of the values returned.

    Attributes:
        watertight: whether the true signed distance was used (else the face-normal sign).
        low, high: ``[3]`` corners of the grid box (metres, tensors).
        spacing: grid spacing in metres.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, resolution: int = DEFAULT_RESOLUTION,
                 margin: float = DEFAULT_MARGIN, dtype: torch.dtype = torch.float32,
                 device: str | torch.device = "cpu"):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"expected vertices [V, 3] and faces [F, 3], got {vertices.shape} and {faces.shape}")
        if not np.isfinite(vertices).all():
            raise ValueError("object vertices contain NaN or infinite values")
        if resolution < 4:
            raise ValueError("resolution must be at least 4")
        mesh = trimesh.Trimesh(vertices, faces, process=True)
        self.watertight = bool(mesh.is_watertight and mesh.is_winding_consistent)
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self._face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._scene = _scene(self.vertices, self.faces)

        lo = self.vertices.min(0) - margin
        hi = self.vertices.max(0) + margin
        self.spacing = float((hi - lo).max() / (resolution - 1))
        dims = np.minimum(np.ceil((hi - lo) / self.spacing - 1e-9).astype(int) + 1, resolution)
        centre = 0.5 * (lo + hi)
        lo = centre - 0.5 * (dims - 1) * self.spacing          # cubic cells, box centred on the object
        hi = lo + (dims - 1) * self.spacing
        axes = [lo[k] + self.spacing * np.arange(dims[k]) for k in range(3)]
        zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")   # grid_sample order: D, H, W
        grid = self.exact(np.stack([xx, yy, zz], -1).reshape(-1, 3)).reshape(dims[2], dims[1], dims[0])

        self.dtype, self.device = dtype, torch.device(device)
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype, device=self.device)  # noqa: E731
        self.grid = t(grid)[None, None]                        # [1, 1, D, H, W]
        self.low, self.high = t(lo), t(hi)
        self._to_unit = 2.0 / (self.high - self.low)

    # -- exact queries (numpy, not differentiable) ---------------------------------------
    def exact(self, points: np.ndarray) -> np.ndarray:
        """``[N, 3] -> [N]`` signed distance (metres) by exact queries on the mesh."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        query = o3d.core.Tensor(points.astype(np.float32))
        if self.watertight:
            return self._scene.compute_signed_distance(query, nsamples=_INSIDE_RAYS).numpy().astype(np.float64)
        closest = self._scene.compute_closest_points(query)
        nearest = closest["points"].numpy().astype(np.float64)
        normal = self._face_normals[closest["primitive_ids"].numpy().astype(np.int64)]
        distance = np.linalg.norm(points - nearest, axis=1)
        sign = np.where(np.einsum("nc,nc->n", points - nearest, normal) < 0.0, -1.0, 1.0)
        return sign * distance

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[N, 3]`` ray origins and unit directions -> (``[N]`` distance to the first hit, inf
        where none; ``[N, 3]`` outward unit normal of the face hit, zero where none)."""
        rays = np.concatenate([np.asarray(origins, np.float32).reshape(-1, 3),
                               np.asarray(directions, np.float32).reshape(-1, 3)], axis=1)
        hits = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hits["t_hit"].numpy().astype(np.float64)
        ids = hits["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        normals = np.zeros((len(t), 3))
        normals[hit] = self._face_normals[ids[hit]]
        return t, normals

    # -- grid lookups (torch, differentiable in the points) ------------------------------
    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., 3] -> [...]`` signed distance in metres, trilinear on the grid."""
        shape = points.shape[:-1]
        p = points.reshape(1, -1, 1, 1, 3).to(self.dtype)
        clamped = torch.maximum(torch.minimum(p, self.high), self.low)
        beyond = (p - clamped).square().sum(-1).add(1e-18).sqrt()[..., None]   # [1, N, 1, 1, 1]
        unit = (clamped - self.low) * self._to_unit - 1.0
        values = F.grid_sample(self.grid, unit, mode="bilinear", padding_mode="border", align_corners=True)
        inside_box = (p == clamped).all(-1, keepdim=True)
        values = values.reshape(-1) + torch.where(inside_box, torch.zeros_like(beyond), beyond).reshape(-1)
        return values.reshape(shape)

    def gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[..., 3] -> (sdf [...], unit gradient [..., 3])``, for pushing points out."""
        with torch.enable_grad():
            p = points.detach().to(self.dtype).requires_grad_(True)
            value = self(p)
            (grad,) = torch.autograd.grad(value.sum(), p)
        return value.detach(), grad / grad.norm(dim=-1, keepdim=True).clamp(min=1e-12)
