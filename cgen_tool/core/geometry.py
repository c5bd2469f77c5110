"""Small NumPy geometry helpers that several modules share."""

from __future__ import annotations

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` normalised along its last axis; zero vectors stay zero."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[V, 3]`` unit normals, each the sum of the adjacent face normals weighted by face area.

    Area weighting keeps thin sliver triangles (common at the capped wrist and in scanned
    assets) from tilting the normal. Faces wind outward, so the normals point out of the
    surface. The result has the vertices' float type (at least float32).
    """
    tri = vertices[faces]                                                 # [F, 3, 3]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [F, 3], |n| = 2 area
    normals = np.zeros(vertices.shape, dtype=np.result_type(vertices.dtype, np.float32))
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    return unit(normals)


def joined_meshes(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One ``(vertices [V, 3], faces [F, 3])`` mesh from several, each part's face indices
    moved past the vertices before it: e.g. a pair's two hands as one static body.

    >>> v, f = joined_meshes([(np.zeros((3, 3)), np.array([[0, 1, 2]]))] * 2)
    >>> v.shape, f.tolist()
    ((6, 3), [[0, 1, 2], [3, 4, 5]])
    """
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return (np.concatenate([v for v, _ in parts]),
            np.concatenate([np.asarray(f).reshape(-1, 3) + o for (_, f), o in zip(parts, offsets)]))


def bounding_box_centre(points: np.ndarray) -> np.ndarray:
    """``[3]`` centre of the axis-aligned bounding box of ``points [N, 3]``.

    The CVAE sees object points about this centre, in training and in generation alike.
    """
    return 0.5 * (points.min(0) + points.max(0))
